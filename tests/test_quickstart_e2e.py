"""The quickstart end to end, through the real ``sdo-run`` CLI (issue 7, points 2 and 3).

One uninterrupted run of ``experiments/quickstart.yaml`` (the whole real pipeline at toy scale) is the
reference: run as a newcomer runs it — ``sdo-run experiments/quickstart.yaml`` from the root of a
checkout (a git copy of this working tree), default store, MLflow and report paths, output to a pipe —
it exits 0, leaves ``git status --porcelain`` empty, writes one MLflow experiment with a parent run per
stage and one child run per run key, the report under ``reports/quickstart/``, a short log whose closing
lines name the report and the MLflow UI command and end with the headline.

A second store is SIGKILLed while a diagnostic run is half-way (a checkpoint on disk, validation done)
and the same command is run again: finished runs are not run again, the interrupted runs resume from
their checkpoints, MLflow holds no duplicated or orphaned runs, and ``runs.csv``'s eval columns equal
the reference run's exactly. To save CI time the second store starts with the reference run's finished
dataset / predictor / calibration run dirs (the store is content-addressed: same keys, same inputs), so
only the control stages are trained twice; their compiled programs come from the JAX cache.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from sdo.orchestrate import RunStore, code_version, load_study, make_plan

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SPEC = REPO / "experiments" / "quickstart.yaml"
STUDY = "quickstart"
UPSTREAM = ("data", "predictor", "calibration")   # copied into the kill test's store
CONTROL = ("validation", "diagnostic", "formal")
SWEPT = ["beta", "lambda_ref", "tau_energy", "tau_distance"]
# a hang (see the report: XLA CPU deadlock) fails instead of blocking CI; a busy shared machine may need more
RUN_TIMEOUT = int(os.environ.get("SDO_E2E_TIMEOUT", "1800"))
# Pin the code version for the whole module: both stores must agree on run keys even if someone edits
# sdo/ while this runs (it is the hash the engine would compute itself at this moment).
CODE_VERSION = code_version()


def _env() -> dict:
    e = {k: v for k, v in os.environ.items()
         if k not in ("SDO_STAGE_MODULES", "SDO_NO_REPORT", "SDO_FAKE_STEP_S")}
    e.update(JAX_PLATFORMS="cpu", SDO_CODE_VERSION=CODE_VERSION, PYTHONUNBUFFERED="1",
             JAX_COMPILATION_CACHE_DIR=os.environ.get("JAX_COMPILATION_CACHE_DIR", str(REPO / ".jax_cache")),
             JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5"))
    return e


def _cmd(d: Path) -> list[str]:
    return [sys.executable, "-m", "sdo.orchestrate.cli", str(SPEC), "--executor", "inprocess",
            "--store", str(d / "runs"), "--tracking-uri", _uri(d)]


def _uri(d: Path) -> str:
    return f"sqlite:///{d / 'mlflow.db'}"


def _run_to_end(d: Path, log_name: str | Path, cmd: list[str] | None = None) -> tuple[subprocess.CompletedProcess, float]:
    t = time.monotonic()
    log_path = d / log_name
    with open(log_path, "w") as log:
        r = subprocess.run(cmd or _cmd(d), cwd=d, env=_env(), stdout=log, stderr=subprocess.STDOUT, text=True,
                           timeout=RUN_TIMEOUT)
    r.stdout = log_path.read_text()
    return r, time.monotonic() - t


def _git(d: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(d), *args], capture_output=True, text=True, check=True).stdout


def _checkout_copy(d: Path) -> Path:
    """A git repository holding this working tree's files (tracked and untracked-but-not-ignored, with
    its .gitignore), committed: what a user's fresh clone looks like."""
    files = _git(REPO, "ls-files", "-z", "--cached", "--others", "--exclude-standard").split("\0")
    for f in files:
        src = REPO / f
        if f and src.is_file():
            (d / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, d / f)
    _git(d, "init", "-q")
    _git(d, "add", "-A")
    _git(d, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "checkout")
    assert _git(d, "status", "--porcelain") == ""
    return d


def _tail(text: str, n: int = 40) -> str:
    return "\n".join(text.splitlines()[-n:])


def _plan(d: Path):
    old = os.environ.get("SDO_CODE_VERSION")
    os.environ["SDO_CODE_VERSION"] = CODE_VERSION
    try:
        return make_plan(load_study(SPEC), RunStore(d / "runs"))
    finally:
        if old is None:
            os.environ.pop("SDO_CODE_VERSION", None)
        else:
            os.environ["SDO_CODE_VERSION"] = old


def _status(run_dir: Path) -> dict:
    return json.loads((run_dir / "status.json").read_text())


def _stage_of(run_dir: Path) -> str | None:
    try:
        return json.loads((run_dir / "config.json").read_text()).get("stage")
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _ckpt_steps(run_dir: Path) -> list[int]:
    return sorted(int(p.stem.split("-")[1]) for p in (run_dir / "checkpoints").glob("ckpt-*")
                  if p.suffix in (".npz", ".bin"))


def _check_mlflow(d: Path, plan) -> dict[str, object]:
    """One experiment, one parent per stage, one finished child per planned run key, nothing else."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=_uri(d))
    names = {e.name for e in client.search_experiments()} - {"Default"}
    assert names == {STUDY}, f"MLflow experiments: {names}"
    exp = client.get_experiment_by_name(STUDY)
    runs = client.search_runs([exp.experiment_id], max_results=10_000)
    parents = [r for r in runs if r.data.tags.get("sdo.role") == "stage"]
    children = [r for r in runs if r.data.tags.get("sdo.role") == "run"]
    assert len(parents) + len(children) == len(runs), "runs without an sdo.role tag"
    parent_stage = {r.info.run_id: r.data.tags["sdo.stage"] for r in parents}
    assert sorted(parent_stage.values()) == sorted(plan.stages), f"stage parents: {sorted(parent_stage.values())}"
    keys = [r.data.tags["sdo.run_key"] for r in children]
    assert len(keys) == len(set(keys)), "duplicated MLflow child runs"
    planned = {r.key: r for r in plan.runs if r.key}
    assert set(keys) == set(planned), (f"MLflow child runs vs plan: extra {set(keys) - set(planned)}, "
                                       f"missing {set(planned) - set(keys)}")
    by_key = {}
    for c in children:
        t = c.data.tags
        pid = t.get("mlflow.parentRunId")
        assert pid in parent_stage, f"orphaned MLflow run {t['sdo.run_key']} (parent {pid})"
        assert parent_stage[pid] == t["sdo.stage"] == planned[t["sdo.run_key"]].stage
        assert c.info.status == "FINISHED" and t.get("sdo.status") == "done", (t["sdo.run_key"], c.info.status)
        by_key[t["sdo.run_key"]] = c
    for p in parents:
        assert p.info.status == "FINISHED", (p.data.tags["sdo.stage"], p.info.status)
    return by_key


def _check_closing_lines(out: str, d: Path, uri: str | None = None) -> list[str]:
    """report line, MLflow line, then the headline (returned)."""
    lines = out.splitlines()
    i = max(k for k, ln in enumerate(lines) if ln == f"{STUDY}: what this run found")
    assert lines[i - 1] == "", _tail(out)
    assert lines[i - 3].startswith("report: reports/quickstart/index.html"), _tail(out)
    assert f"mlflow ui --backend-store-uri {uri or _uri(d)}" in lines[i - 2], _tail(out)
    head = lines[i:]
    assert head[1].startswith("stages: data done (1/1 runs") and "formal done (6/6 runs" in head[1], head
    assert any(ln.startswith("paired result (formal, sdo - baseline, eval return, 3 seeds): mean diff ") for ln in head)
    assert any(ln.startswith("policies vs zero torque (eval return ratio): ") for ln in head), head
    return head


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = _checkout_copy(tmp_path_factory.mktemp("quickstart_ref"))
    log = tmp_path_factory.mktemp("quickstart_log")
    r, wall = _run_to_end(d, log / "run.log", [sys.executable, "-m", "sdo.orchestrate.cli", "experiments/quickstart.yaml",
                                          "--executor", "inprocess"])
    print(f"\nquickstart (uninterrupted): {wall:.0f} s, {len(r.stdout.splitlines())} log lines")
    assert r.returncode == 0, _tail(r.stdout)
    return d, r.stdout, wall


# -------------------------------------------------------------------------------------------- tests
def test_checkout_stays_clean_and_the_log_is_short(reference):
    """The newcomer's run wrote its store, MLflow database, artifacts and report into the checkout's
    git-ignored places only; a report of a variant that did not run (formal runs of another budget) is put
    aside instead of replacing the good report, and leaves the checkout clean too."""
    d, out, _ = reference
    assert (d / "runs").is_dir() and (d / "mlflow.db").is_file() and (d / "reports" / STUDY / "index.html").is_file()
    assert _git(d, "status", "--porcelain", "--untracked-files=all") == ""
    lines = out.splitlines()
    assert len(lines) < 200, f"{len(lines)} lines"
    assert "Failed to import warp" not in out and "Traceback" not in out
    for phase in ("compiling", "training", "evaluating", "writing"):
        assert any(f"] {phase}" in ln or ln.startswith(f"{phase}:") for ln in lines), phase
    assert any("env-steps/s" in ln and "ETA" in ln for ln in lines)
    good = (d / "reports" / STUDY / "paired.json").read_bytes()
    r = subprocess.run([sys.executable, "-m", "sdo.orchestrate.report_cli", "experiments/quickstart.yaml", "--set",
                        "formal.ppo.total_timesteps=8192"], cwd=d, env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "kept" in r.stdout.splitlines()[0] and (d / "reports" / f"{STUDY}.incomplete" / "index.html").is_file()
    assert (d / "reports" / STUDY / "paired.json").read_bytes() == good
    mode = stat.S_IMODE((d / "reports" / STUDY / "index.html").stat().st_mode)
    assert mode & 0o044 == 0o044 & ~_umask(), oct(mode)
    assert _git(d, "status", "--porcelain", "--untracked-files=all") == ""


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_uninterrupted_run(reference):
    d, out, _ = reference
    _check_closing_lines(out, d, uri="sqlite:///mlflow.db")
    plan = _plan(d)
    assert all(r.status == "done" for r in plan.runs if r.key), [(r.stage, r.status) for r in plan.runs]
    assert all(sp.status in ("done", "frozen") for sp in plan.stages.values())
    assert (d / "runs" / "locks" / "validation.json").is_file()  # store-relative lock
    children = _check_mlflow(d, plan)
    # a control run's child carries its eval result and training curve
    r0 = next(r for r in plan.runs if r.stage == "formal")
    m = children[r0.key].data.metrics
    assert math.isfinite(m["result.eval_return"]) and "train/mimic_return" in m
    # and what it was paid for, per term (sdo.control.ppo: train/reward/<term>)
    assert {f"train/reward/{t}" for t in ("qpos", "qvel", "rpos", "rquat", "rvel_ang", "rvel_lin", "action_penalty",
                                          "sdo_bonus", "c", "a")} <= set(m)

    rep = d / "reports" / STUDY
    runs = pd.read_csv(rep / "runs.csv")
    need = ["stage", "condition", "seed", "run_key", "total_timesteps", "eval_return", "eval_episode_length",
            "status", *SWEPT]
    assert not set(need) - set(runs.columns), f"runs.csv lacks {set(need) - set(runs.columns)}"
    n_control = sum(len(plan.stages[s].runs) for s in CONTROL)
    assert len(runs) == n_control == 6 + 6 + 6
    assert set(runs["status"]) == {"done"}
    assert runs["eval_return"].notna().all() and runs["eval_episode_length"].gt(0).all()
    assert set(runs["run_key"]) == {r.key for s in CONTROL for r in plan.stages[s].runs}
    assert (runs["total_timesteps"] == 4096).all()
    # the provenance names, per control stage, the backend, its solver iterations and where the runs ran
    prov = json.loads((rep / "provenance.json").read_text())["stages"]
    assert set(prov) == set(CONTROL), prov
    for s in CONTROL:
        r1 = plan.stages[s].runs[0]
        cfg_env = json.loads((d / "runs" / r1.key / "config.json").read_text())["config"]["env"]
        assert prov[s]["backend"] == cfg_env.get("backend", "jax") and prov[s]["runs_done"] == len(plan.stages[s].runs)
        assert prov[s]["solver_iterations"] == cfg_env["solver_iterations"], (s, prov[s], cfg_env)
        assert prov[s]["total_timesteps"] == [4096] and prov[s]["devices"] and all(":" in x for x in prov[s]["devices"])
    paired = json.loads((rep / "paired.json").read_text())
    assert paired["available"] is True and paired["comparisons"]["return"]["seeds"] == [0, 1, 2]
    for fig in ("fig3_validation", "fig4_spearman", "fig5_diagnostic", "fig6_paired"):
        png = rep / "figures" / f"{fig}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
    tables = {p.stem for p in (rep / "tables").iterdir()}
    assert {"table3_roles", "table4_settings", "table5_return", "table5_episode_length"} <= tables, tables
    index = (rep / "index.html").read_text()
    assert "figures/fig6_paired.png" in index and "runs.csv" in index


def test_sigkill_then_resume(reference, tmp_path):
    ref, _, ref_wall = reference
    d = tmp_path
    store = d / "runs"
    ref_plan = _plan(ref)
    for sp in ref_plan.stages.values():
        if sp.name in UPSTREAM:
            for r in sp.runs:
                shutil.copytree(ref / "runs" / r.key, store / r.key)

    t0 = time.monotonic()
    log = open(d / "killed.log", "w")
    p = subprocess.Popen(_cmd(d), cwd=d, env=_env(), stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True)
    partial: dict[str, int] = {}
    try:
        deadline = time.monotonic() + RUN_TIMEOUT
        while not partial:
            assert p.poll() is None, f"exited ({p.returncode}) before it could be killed:\n" + \
                _tail((d / "killed.log").read_text())
            assert time.monotonic() < deadline, "no diagnostic checkpoint in time"
            dirs = [x for x in store.iterdir() if (x / "status.json").is_file()] if store.is_dir() else []
            val_done = [x for x in dirs if _stage_of(x) == "validation" and _status(x)["status"] == "done"]
            for x in dirs:
                if _stage_of(x) == "diagnostic" and _ckpt_steps(x) and _status(x)["status"] == "running" and val_done:
                    partial[x.name] = 1
            if not partial:
                time.sleep(0.2)
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        log.close()
    t_kill = time.monotonic() - t0

    before = {}
    for x in store.iterdir():
        if (x / "status.json").is_file():
            st = _status(x)
            before[x.name] = dict(st, _mtime=(x / "status.json").stat().st_mtime_ns, _stage=_stage_of(x),
                                  _ckpt=(_ckpt_steps(x) or [None])[-1])
    done_before = {k for k, v in before.items() if v["status"] == "done"}
    cut = {k: v["_ckpt"] for k, v in before.items() if v["status"] == "running" and v["_ckpt"]}
    assert {before[k]["_stage"] for k in done_before} >= {*UPSTREAM, "validation"}
    assert cut and {before[k]["_stage"] for k in cut} == {"diagnostic"}
    assert all(before[k]["attempts"] == 1 for k in cut)

    r, t_resume = _run_to_end(d, "resumed.log")
    print(f"\nkilled after {t_kill:.0f} s, resumed run {t_resume:.0f} s (reference {ref_wall:.0f} s)")
    assert r.returncode == 0, _tail(r.stdout)
    _check_closing_lines(r.stdout, d)

    plan = _plan(d)
    assert {r.key for r in plan.runs} == {r.key for r in ref_plan.runs}  # same study, same keys
    for k in done_before:  # finished runs were not run again
        x = store / k
        st = _status(x)
        assert (x / "status.json").stat().st_mtime_ns == before[k]["_mtime"], k
        assert st["attempts"] == before[k]["attempts"] and st["finished"] == before[k]["finished"], k
    for k, step in cut.items():  # the interrupted ones resumed from their checkpoints
        st = _status(store / k)
        assert st["status"] == "done" and st["attempts"] == 2 and st["resumed_from"] == step, (k, st)
        # both processes are on record: the killed one closed at its last progress report, each with its device
        h = st["history"]
        assert [e["status"] for e in h] == ["killed", "done"] and [e["resumed_from"] for e in h] == [None, step], h
        assert h[0]["started"] <= h[0]["ended"] <= h[1]["started"] and all(":" in e["device"] for e in h), h
        res = json.loads((store / k / "results.json").read_text())
        assert res["attempts"] == 2 and res["devices"] == [h[1]["device"]], res
        assert res["wall_s_total"] > res["wall_s"], res
        # the killed attempt's progress is on record, and the rate of each attempt beside the last's
        assert h[0]["reached"] > 0 and len(res["sps_by_attempt"]) == 2 and res["sps_by_attempt"][1] > 0, (h, res)
    for rr in plan.runs:
        assert rr.status == "done", (rr.stage, rr.key, rr.status)
        if rr.key not in before:  # not started before the kill: one attempt
            assert _status(store / rr.key)["attempts"] == 1
    _check_mlflow(d, plan)

    a = pd.read_csv(ref / "reports" / STUDY / "runs.csv")
    b = pd.read_csv(d / "reports" / STUDY / "runs.csv")
    on = ["stage", "condition", "seed", *SWEPT]
    m = a.merge(b, on=on, suffixes=("_ref", "_kill"), how="outer", validate="one_to_one", indicator=True)
    assert (m["_merge"] == "both").all() and len(m) == len(a) == len(b)
    assert (m["run_key_ref"] == m["run_key_kill"]).all()
    for col in ("eval_return", "eval_episode_length"):
        diff = m[m[f"{col}_ref"] != m[f"{col}_kill"]]
        assert diff.empty, f"{col} differs after kill + resume:\n{diff[on + [f'{col}_ref', f'{col}_kill']]}"


def test_within_clip_script_reproduces_the_stage_table(reference):
    """scripts/energy_within_clip.py rebuilds horizon 1 of the calibration stage's Spearman table from
    the stored priors alone (pooled over the validation clips, same windows and bootstrap), and splits
    it by clip."""
    d, _, _ = reference
    plan = _plan(d)
    cal = next(r for r in plan.runs if r.stage == "calibration")
    out = d / "within.csv"
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "energy_within_clip.py"), "--store", str(d / "runs"),
                        "--windows", "--out", str(out)], capture_output=True, text=True, env=_env(), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    got = pd.read_csv(out)
    stage = pd.read_csv(d / "runs" / cal.key / "artifacts" / "spearman.csv")
    want = stage[stage["horizon"] == 1].set_index("energy")
    pooled = got[got["clip"] == "pooled"].set_index("energy")
    for e in ("E_SDO", "E_lat", "E_ref"):
        for col in ("rho", "ci_low", "ci_high", "n"):
            assert pooled.loc[e, col] == pytest.approx(want.loc[e, col], rel=1e-9, abs=1e-12), (e, col)
    clips = set(got["clip"]) - {"pooled"}
    from sdo.data.dataset import MotionDataset
    ds = MotionDataset.load(d / "runs" / json.loads((d / "runs" / cal.key / "config.json").read_text())["inputs"]["data"][0]
                            / "artifacts" / "dataset.npz")
    assert clips == set(ds.roles["validation"]) and clips
    assert got[got["clip"].isin(clips)].groupby("energy")["n"].sum().eq(pooled["n"]).all()


def test_reevaluate_script_reproduces_the_stage_evaluator(reference):
    """scripts/reevaluate.py re-runs Sec. 4.4's evaluator on the stored policies: with the stage's own
    settings (--check) it gives the stored eval numbers exactly (same machine, same seed), and it pairs
    the re-evaluated runs by seed."""
    d, _, _ = reference
    plan = _plan(d)
    formal = [r for r in plan.runs if r.stage == "formal"]
    out = d / "reeval.json"
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "reevaluate.py"), "--store", str(d / "runs"),
                        "--stage", "formal", "--envs", "4", "--steps", "40", "--check", "--zero", "--out", str(out)],
                       capture_output=True, text=True, env=_env(), timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    got = json.loads(out.read_text())
    assert sorted(row["key"] for row in got["runs"]) == sorted(x.key for x in formal)
    for row in got["runs"]:
        res = json.loads((d / "runs" / row["key"] / "results.json").read_text())
        assert row["check_eval_return"] == res["eval_return"], row
        assert row["check_eval_episode_length"] == res["eval_episode_length"], row
        assert row["eval_episodes"] >= 4 and math.isfinite(row["eval_return"])
        assert math.isfinite(row["zero_action_return"])
        assert row["key"] in res["group_keys"] and len(res["group_keys"]) == res["group_size"]
    assert got["paired"]["seeds"] == sorted({x.seed for x in formal})
    assert set(got["paired"]["comparisons"]) == {"return", "episode_length"}
    # a store without the stage's policies is refused with one line and exit 2
    bad = subprocess.run([sys.executable, str(REPO / "scripts" / "reevaluate.py"), "--store", str(d / "runs"),
                          "--stage", "no_such_stage", "--out", str(d / "never.json")],
                         capture_output=True, text=True, env=_env(), timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --store:") and "Traceback" not in bad.stderr
    assert not (d / "never.json").exists()
