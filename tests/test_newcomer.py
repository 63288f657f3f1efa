"""What a newcomer sees (issue 22): a short log without a TTY that ends with the headline, progress
lines that are throttled and never repeated, CLI flags that refuse what they cannot do, help for every
option, ``sdo-report`` on an empty store, no Ray for a plan with nothing to do, MLflow parent runs with
summaries / timings / tags / the report, and reports that a worse build never replaces."""
from __future__ import annotations

import argparse
import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from analysis.report import StudyTables, build_report
from sdo.orchestrate.progress import PlainReporter
from test_analysis_synth import synth_tables

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "experiments" / "_test"
STAGES = str(REPO / "tests" / "_orchestrate_stages.py")


def _env(**extra):
    e = {**os.environ, "SDO_STAGE_MODULES": STAGES, "SDO_CODE_VERSION": "test-cv", "SDO_FAKE_STEP_S": "0.01",
         "SDO_NO_REPORT": "1"}
    e.update(extra)
    return e


def _workdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for f in SPECS.glob("*.yaml"):
        shutil.copy(f, path / f.name)
    return path


def _cli(cwd, *args, module="sdo.orchestrate.cli", **envx):
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, capture_output=True, text=True,
                          env=_env(**envx), timeout=300)


# ------------------------------------------------------------------------------------ progress lines
class _Run:
    def __init__(self, key, stage="formal"):
        self.key, self.stage, self.condition, self.seed, self.params = key, stage, "sdo", 0, {}


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_plain_reporter_throttles_finished_runs_and_names_phases(tmp_path):
    """The driver polls a running task's progress once a second; a run at done == total (evaluating)
    used to print a line on every poll. Now: one line per phase change, at most one per interval,
    never the same line twice, rates in env-steps/s and an ETA from them."""
    out = (tmp_path / "log.txt").open("w+")
    clock = _Clock()
    rep = PlainReporter(out, every=10.0, clock=clock)
    runs = [_Run(f"k{i}") for i in range(6)]
    for r in runs:
        rep.run_started(r)
    for r in runs:
        rep.run_progress(r, 0, 4096, {"phase": "compiling", "unit": "env-steps"})
    clock.t = 60.0
    for u in (1024, 2048, 3072, 4096):
        clock.t += 4.0  # chunks 4 s apart: only some intervals print
        for r in runs:
            rep.run_progress(r, u, 4096, {"phase": "training", "unit": "env-steps", "sps": 256.0})
    for _ in range(600):  # ten minutes of polling while the runs evaluate
        clock.t += 1.0
        for r in runs:
            rep.run_progress(r, 4096, 4096, {"phase": "evaluating", "unit": "env-steps"})
    out.seek(0)
    lines = [ln for ln in out.read().splitlines() if not ln.endswith(" start: sdo seed=0")]
    assert lines[0] == "[formal] compiling 6 runs"
    training = [ln for ln in lines if "training" in ln]
    assert 1 <= len(training) <= 3, lines
    assert training[0] == "[formal] training 6 runs: 1,024/4,096 env-steps each, 256 env-steps/s a run, ETA 12s"
    assert lines[-1] == "[formal] evaluating 6 runs" and sum("evaluating" in ln for ln in lines) == 1
    assert len(lines) == len(set(lines)), lines  # nothing repeated
    assert len(lines) <= 5


def test_plain_reporter_eta_from_measured_progress_without_rate(tmp_path):
    out = (tmp_path / "log.txt").open("w+")
    clock = _Clock()
    rep = PlainReporter(out, every=5.0, clock=clock)
    r = _Run("a", stage="predictor")
    rep.run_started(r)
    rep.run_progress(r, 0, 100, {})
    clock.t = 30.0  # a slow start (compiling) is not counted in the rate of the next phase
    rep.run_progress(r, 10, 100, {"phase": "training"})
    clock.t = 40.0
    rep.run_progress(r, 30, 100, {"phase": "training"})
    out.seek(0)
    last = out.read().splitlines()[-1]
    assert last == "[predictor] training: 30/100 steps, 2 steps/s, ETA 35s", last


# -------------------------------------------------------------------------------- the CLI, no TTY
def test_cli_without_tty_is_short_and_ends_with_the_headline(tmp_path):
    """The whole toy pipeline (20 runs, the quickstart's shape) through `sdo-run` into a pipe, with
    progress allowed every 0.2 s: the log stays short and its last lines are the headline."""
    d = _workdir(tmp_path)
    r = _cli(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow",
             SDO_FAKE_STEP_S="0.03", SDO_PROGRESS_EVERY="0.2")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr
    lines = r.stdout.splitlines()
    n_runs = int(lines[0].split(": ")[1].split(" runs")[0])
    assert n_runs >= 18
    assert len(lines) < 200, f"{len(lines)} lines:\n" + "\n".join(lines[:80])
    progress = [ln for ln in lines if ln.startswith("[") and " start: " not in ln and " done" not in ln
                and " locked " not in ln]
    assert all(a != b for a, b in zip(progress, progress[1:])), "a progress line printed twice in a row"
    # the headline closes the log
    i = max(k for k, ln in enumerate(lines) if ln == "sdo-test: what this run found")
    head = lines[i:]
    assert head[1].startswith("stages: data done (1/1 runs") and "formal done" in head[1]
    assert head[2].startswith("paired result (formal, sdo - baseline, eval return, 2 seeds): mean diff ")
    assert "95 % CI [" in head[2] and "seeds up " in head[2]
    assert head[-1].startswith("warning: budget below what the paper's effect needs (2 of its 5 paired seeds")
    assert "Traceback" not in r.stdout + r.stderr


def test_run_flags_that_need_another_flag_refuse(tmp_path):
    d = _workdir(tmp_path)
    for args, msg in [(["--json"], "--json needs --dry-run"),
                      (["--no-report", "--report-dir", "x"], "--report-dir contradicts --no-report"),
                      (["--no-mlflow", "--tracking-uri", "sqlite:///x.db"], "--tracking-uri contradicts --no-mlflow"),
                      (["--executor", "inprocess", "--ray-address", "auto"], "--ray-address needs --executor ray")]:
        r = _cli(d, "pipeline.yaml", *args)
        assert r.returncode == 2 and r.stdout == "", (args, r.stdout)
        assert r.stderr.count("\n") == 1 and msg in r.stderr, (args, r.stderr)
    assert not (d / "runs").exists() and not (d / "mlflow.db").exists()
    ok = _cli(d, "pipeline.yaml", "--dry-run", "--json")
    assert ok.returncode == 0 and json.loads(ok.stdout)["runs"]


def test_help_lists_subcommands_and_every_option_has_help():
    r = subprocess.run([sys.executable, "-m", "sdo.orchestrate.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    sub = r.stdout.split("subcommands:")[1]
    for name in ("run", "sync", "status"):
        assert any(ln.strip().startswith(name + " ") and len(ln.split()) > 3 for ln in sub.splitlines()), name
    from analysis import cli as acli
    from sdo.data.cli import build_parser
    from sdo.orchestrate.cli import _parser

    parsers = [_parser(c) for c in ("run", "sync", "status")] + [build_parser()]
    for a in build_parser()._actions:
        if isinstance(a, argparse._SubParsersAction):
            parsers += list(a.choices.values())
    # sdo-report's two parsers are built inside their mains: capture them through --help
    for argv in (["--help"], ["paired", "--help"]):
        out = subprocess.run([sys.executable, "-m", "analysis.cli", *argv], capture_output=True, text=True).stdout
        assert "--" in out
    captured = []
    orig = acli._Parser.parse_args

    def grab(self, *a, **k):
        captured.append(self)
        raise SystemExit(0)

    acli._Parser.parse_args = grab
    try:
        for argv in (["x.yaml"], ["paired", "x.csv"]):
            with pytest.raises(SystemExit):
                acli.main(argv)
    finally:
        acli._Parser.parse_args = orig
    parsers += captured
    bare = [(p.prog, a.dest) for p in parsers for a in p._actions
            if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)) and not a.help]
    assert not bare, f"options without help: {bare}"


def test_sdo_report_on_a_store_without_the_study_exits_1(tmp_path):
    d = _workdir(tmp_path)
    r = _cli(d, "pipeline.yaml", module="sdo.orchestrate.report_cli")
    assert r.returncode == 1, r.stdout + r.stderr
    assert r.stderr.count("\n") == 1 and "holds no run of study 'sdo-test'" in r.stderr
    assert "run `sdo-run pipeline.yaml` first" in r.stderr
    assert not (d / "reports").exists()


# ----------------------------------------------------------------------------- MLflow + no Ray
@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    d = _workdir(tmp_path_factory.mktemp("tracked"))
    r = _cli(d, "pipeline.yaml", "--executor", "inprocess", SDO_NO_REPORT="0", SDO_FAKE_STEP_S="0.02")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr
    return d, r.stdout


def test_mlflow_parents_carry_summaries_timings_headline_and_report(tracked):
    from mlflow.tracking import MlflowClient

    d, out = tracked
    client = MlflowClient(tracking_uri=f"sqlite:///{d / 'mlflow.db'}")
    exp = client.get_experiment_by_name("sdo-test")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    parents = {r.data.tags["sdo.stage"]: r for r in runs if r.data.tags.get("sdo.role") == "stage"}
    children = [r for r in runs if r.data.tags.get("sdo.role") == "run"]
    formal = parents["formal"]
    m = formal.data.metrics
    assert m["summary.runs_done"] == 4 and m["summary.paired.n"] == 2
    assert {"summary.eval_return.baseline", "summary.eval_return.sdo", "summary.paired.mean_diff",
            "summary.wall_s"} <= set(m)
    note = formal.data.tags["mlflow.note.content"]
    assert note.splitlines()[0] == "sdo-test: what this run found" and "paired result" in note
    assert "paired result" not in parents["data"].data.tags.get("mlflow.note.content", "")
    names = {a.path for a in client.list_artifacts(formal.info.run_id)}
    assert {"headline.txt", "report"} <= names
    rep = {a.path for a in client.list_artifacts(formal.info.run_id, "report")}
    assert {"report/index.html", "report/headline.txt", "report/paired.json"} <= rep
    # a stage parent spans its own runs, not the whole study
    study_span = max(r.info.end_time for r in runs) - min(r.info.start_time for r in runs)
    data = parents["data"]
    assert data.info.end_time - data.info.start_time < 0.5 * study_span
    for c in children:
        t = c.data.tags
        assert t["stage"] == t["sdo.stage"] and t["seed"] == t["sdo.seed"] and t["condition"] == (t["sdo.condition"] or "-")
        assert c.info.run_name.endswith("/" + t["sdo.run_key"])  # the full key, not a prefix
        if t["sdo.kind"] in ("validation", "diagnostic", "formal"):
            assert t["backend"] == "jax"
    flt = client.search_runs([exp.experiment_id], filter_string="tags.stage = 'formal' and tags.condition = 'sdo'")
    assert len(flt) == 2


def test_nothing_to_do_starts_no_ray(tracked, monkeypatch):
    from sdo.orchestrate import runner

    d, _ = tracked

    class NoRay:
        def __init__(self, *a, **k):
            raise AssertionError("Ray started for a plan with nothing to do")

    monkeypatch.setattr(runner, "RayExecutor", NoRay)
    monkeypatch.chdir(d)
    for k, v in _env().items():
        monkeypatch.setenv(k, v)
    import io

    buf = io.StringIO()
    res = runner.run_study("pipeline.yaml", executor="ray", tracking_uri=None, stages_modules=[STAGES], stream=buf)
    assert res.exit_code == 0 and " start: " not in buf.getvalue()
    assert buf.getvalue().rstrip().splitlines()[-1].startswith("warning: budget below")


# --------------------------------------------------------------------------- report replacement
def test_a_worse_build_never_replaces_a_good_report_and_files_are_readable(tmp_path):
    out = tmp_path / "reports" / "demo"
    good = build_report(synth_tables(0), out, study="demo", provenance={}, n_boot=200)
    assert good.kept_previous is None and good.paired["available"]
    page = (out / "index.html").read_text()
    assert page.index("what this run found") < page.index("<table")  # the headline opens the page
    assert (out / "headline.txt").read_text().startswith("demo: what this run found\n")
    umask = os.umask(0)
    os.umask(umask)
    for f in [out / "index.html", out / "paired.json", *(out / "figures").iterdir()]:
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask, f
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    # a variant whose formal stage did not finish: put aside, the good report stays as it was
    st = synth_tables(0)
    runs = st.runs[st.runs["kind"] != "formal"]
    worse = build_report(StudyTables(runs=runs, curves=st.curves, spearman=st.spearman, lock=st.lock,
                                     roles=st.roles, settings=st.settings), out, study="demo", provenance={}, n_boot=200)
    assert worse.kept_previous == out and worse.out_dir == tmp_path / "reports" / "demo.incomplete"
    assert not json.loads((worse.out_dir / "paired.json").read_text())["available"]
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    # a build that fails half-way leaves the report as it was and no staging folder behind
    import analysis.report as R

    orig = R._render_index

    def boom(*a, **k):
        raise RuntimeError("disk full")

    R._render_index = boom
    try:
        with pytest.raises(RuntimeError):
            build_report(synth_tables(1), out, study="demo", provenance={}, n_boot=200)
    finally:
        R._render_index = orig
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["demo", "demo.incomplete"]
    # a complete build does replace it
    again = build_report(synth_tables(1), out, study="demo", provenance={}, n_boot=200)
    assert again.kept_previous is None and again.out_dir == out
    assert pd.read_csv(out / "runs.csv").equals(pd.read_csv(again.out_dir / "runs.csv"))
