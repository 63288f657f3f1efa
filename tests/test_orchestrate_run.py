"""End to end with real `sdo-run` subprocesses (in-process executor, MLflow on sqlite):
dry-run JSON, SIGKILL mid-run then resume, Ctrl-C, failed runs, locks, grouping."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sdo.orchestrate import RunStore, load_study, make_plan

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "experiments" / "_test"
STAGES = str(REPO / "tests" / "_orchestrate_stages.py")


def env(**extra):
    e = {**os.environ, "SDO_STAGE_MODULES": STAGES, "SDO_CODE_VERSION": "test-cv", "SDO_FAKE_STEP_S": "0.01",
         "SDO_NO_REPORT": "1"}  # the study report is tested in test_quickstart_e2e.py
    e.update(extra)
    return e


def workdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for f in SPECS.glob("*.yaml"):
        shutil.copy(f, path / f.name)
    return path


def sdo_run(cwd, *args, **envx):
    return subprocess.run([sys.executable, "-m", "sdo.orchestrate.cli", *args], cwd=cwd, capture_output=True,
                          text=True, env=env(**envx), timeout=300)


def popen(cwd, *args, **envx):
    return subprocess.Popen([sys.executable, "-m", "sdo.orchestrate.cli", *args], cwd=cwd, env=env(**envx),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for(pred, timeout=60.0):
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError("timed out waiting")


def plan_of(cwd, spec="pipeline.yaml", overrides=()):
    old = os.getcwd()
    os.chdir(cwd)
    try:
        os.environ["SDO_CODE_VERSION"] = "test-cv"
        return make_plan(load_study(spec, list(overrides)), RunStore("runs"))
    finally:
        os.environ.pop("SDO_CODE_VERSION", None)
        os.chdir(old)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted run of the whole pipeline (no MLflow)."""
    d = workdir(tmp_path_factory.mktemp("ref"))
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow")
    assert r.returncode == 0, r.stdout + r.stderr
    return d


def run_files(d: Path) -> dict:
    out = {}
    for k in RunStore(d / "runs").keys():
        rd = RunStore(d / "runs").run(k)
        out[k] = (rd.results(), rd.metrics_path.read_text(), {n: a["sha256"] for n, a in rd.artifacts().items()})
    return out


def test_dry_run_json(tmp_path, reference):
    d = workdir(tmp_path)
    r = sdo_run(d, "--dry-run", "--json", "pipeline.yaml")
    assert r.returncode == 0, r.stderr
    p = json.loads(r.stdout)
    assert p["study"] == "sdo-test" and [s["name"] for s in p["stages"]] == [
        "data", "predictor", "calibration", "sweep", "diagnostic", "formal"]
    rows = p["runs"]
    assert len(rows) == 1 + 1 + 1 + (4 + 6) + 3 + 4
    assert rows[0]["status"] == "todo" and all(x["status"] == "waiting" for x in rows[1:])
    assert sum(x["key"] is None for x in rows) == 6 + 3 + 4  # refine round + lock-dependent runs
    assert {x["condition"] for x in rows if x["stage"] == "diagnostic"} == {"baseline", "ungated", "sdo"}
    assert rows[3]["resources"] == {"num_gpus": 0.0, "num_cpus": 1.0, "group_size": 4}
    assert not (d / "runs").exists()
    # the finished reference study: everything done, the sweep frozen by its lock, no writes by dry-run
    r = sdo_run(reference, "--dry-run", "--json", "pipeline.yaml")
    p = json.loads(r.stdout)
    assert p["counts"] == {"done": 1 + 1 + 1 + 8 + 3 + 4}
    assert {s["name"]: s["status"] for s in p["stages"]}["sweep"] == "frozen"
    lock = json.loads((reference / "locks" / "sweep.json").read_text())
    assert lock["locked"] == {"beta": 0.05, "lambda_ref": 2.0, "tau_energy": 1.0, "tau_distance": 0.5}
    assert len(lock["candidates"]) == 4 and lock["selection"] == "max_mean_eval_return"
    best = max(c["mean_eval_return"] for c in lock["candidates"])
    assert lock["best"]["mean_eval_return"] == best
    # the human table
    r = sdo_run(reference, "status", "pipeline.yaml")
    assert r.returncode == 0 and "stage sweep (validation): frozen, 8 runs" in r.stdout


def test_grouping_into_tasks(tmp_path, reference):
    plan = plan_of(reference)
    assert plan.tasks() == []  # everything done
    d = workdir(tmp_path)
    shutil.copytree(reference / "runs", d / "runs")
    shutil.rmtree(d / "runs" / [r.key for r in plan_of(d).runs if r.stage == "data"][0])
    # the dataset run is gone: only it is runnable, everything that reads it waits
    p = plan_of(d)
    assert [len(t) for t in p.tasks()] == [1]
    assert [r.status for r in p.runs if r.stage == "predictor"] == ["done"]


def test_paired_arms_share_a_task(tmp_path, reference):
    # formal: conditions baseline and sdo x seeds 0, 1 with group_size 2 -> one task per seed holding
    # both arms (one program, one machine), not one task per condition
    d = workdir(tmp_path)
    shutil.copytree(reference / "runs", d / "runs")
    shutil.copytree(reference / "locks", d / "locks")
    for r in plan_of(d).runs:
        if r.stage == "formal":
            shutil.rmtree(d / "runs" / r.key)
    tasks = plan_of(d).tasks()
    assert [[(r.stage, r.seed, r.condition) for r in t] for t in tasks] == [
        [("formal", 0, "baseline"), ("formal", 0, "sdo")], [("formal", 1, "baseline"), ("formal", 1, "sdo")]]


def test_sigkill_then_resume(tmp_path, reference):
    d = workdir(tmp_path)
    proc = popen(d, "pipeline.yaml", "--executor", "inprocess", SDO_FAKE_STEP_S="0.05")
    store = RunStore(d / "runs")
    keys = {r.stage: r.key for r in plan_of(d).runs if r.key}

    def mid_run():  # the dataset is done and the predictor has checkpointed but not finished
        rd = store.run(keys["predictor"])
        return store.run(keys["data"]).state() == "done" and rd.status().get("status") == "running" \
            and (rd.ckpt.latest_step() or 0) >= 4 and rd.results() is None
    try:
        wait_for(mid_run)
    except AssertionError:
        proc.kill()
        raise AssertionError(proc.communicate()[0])
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    pre = store.run(keys["predictor"])
    ck_step = pre.ckpt.latest_step()
    assert plan_of(d).stages["predictor"].runs[0].status == "partial"
    data_status = (store.run(keys["data"]).path / "status.json").stat().st_mtime_ns
    mlflow_id = json.loads((pre.path / "mlflow.json").read_text())["sqlite:///mlflow.db"]["run_id"]

    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess")
    assert r.returncode == 0, r.stdout + r.stderr
    # done runs untouched, the partial one resumed from its checkpoint (second attempt)
    assert (store.run(keys["data"]).path / "status.json").stat().st_mtime_ns == data_status
    assert store.run(keys["data"]).status()["attempts"] == 1
    st = pre.status()
    assert st["attempts"] == 2 and st["resumed_from"] == ck_step and st["status"] == "done"
    assert f"[predictor] {keys['predictor']} start" in r.stdout and f"[data] {keys['data']} start" not in r.stdout
    # identical to the uninterrupted study: same keys, results, metrics files and artifacts
    assert run_files(d) == run_files(reference)
    # MLflow: one run per run key, the resumed run kept its id, metrics not duplicated
    from mlflow.tracking import MlflowClient

    c = MlflowClient(f"sqlite:///{d / 'mlflow.db'}")
    exp = c.get_experiment_by_name("sdo-test")
    runs = c.search_runs([exp.experiment_id], max_results=1000)
    children = [x for x in runs if x.data.tags.get("sdo.role") == "run"]
    parents = {x.info.run_id: x for x in runs if x.data.tags.get("sdo.role") == "stage"}
    assert len(parents) == 6 and len(children) == 18
    assert len({x.data.tags["sdo.run_key"] for x in children}) == 18
    assert all(x.data.tags["mlflow.parentRunId"] in parents for x in children)
    assert all(x.info.status == "FINISHED" for x in runs)
    pr = [x for x in children if x.data.tags["sdo.run_key"] == keys["predictor"]][0]
    assert pr.info.run_id == mlflow_id
    assert {k: pr.data.tags[k] for k in ("sdo.stage", "sdo.kind", "sdo.seed", "sdo.attempts")} == {
        "sdo.stage": "predictor", "sdo.kind": "pretrain", "sdo.seed": "0", "sdo.attempts": "2"}
    assert pr.data.params["train.coarse_steps"] == "6" and pr.data.params["model.d_model"] == "16"
    hist = c.get_metric_history(pr.info.run_id, "loss")
    assert [h.step for h in sorted(hist, key=lambda h: h.step)] == list(range(1, 11))
    assert "curve.csv" in [a.path for a in c.list_artifacts(pr.info.run_id)]
    sweep_parent = [x for x in parents.values() if x.data.tags["sdo.stage"] == "sweep"][0]
    assert sweep_parent.data.tags["sdo.locked.beta"] == "0.05"
    assert "resolved_spec.json" in [a.path for a in c.list_artifacts(sweep_parent.info.run_id)]
    # a full re-sync adds nothing
    r = sdo_run(d, "sync", "pipeline.yaml")
    assert r.returncode == 0 and "synced 18 runs" in r.stdout
    assert len(c.search_runs([exp.experiment_id], max_results=1000)) == 24
    assert len(c.get_metric_history(pr.info.run_id, "loss")) == 10


def test_ctrl_c_leaves_resumable_state(tmp_path, reference):
    d = workdir(tmp_path)
    proc = popen(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor",
                 SDO_FAKE_STEP_S="0.05")
    store = RunStore(d / "runs")
    key = [r.key for r in plan_of(d).runs if r.stage == "predictor"][0]
    wait_for(lambda: (store.run(key).ckpt.latest_step() or 0) >= 2)
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 130, out
    assert "Traceback" not in out
    st = store.run(key).status()
    assert st["status"] == "partial" and st["reason"] == "interrupted"
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--only", "predictor")
    assert r.returncode == 0
    assert store.run(key).status()["resumed_from"] is not None
    assert run_files(d)[key] == run_files(reference)[key]


def test_failed_runs_reported_and_study_continues(tmp_path):
    d = workdir(tmp_path)
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--set", "sweep.grid.beta=[0.0,1.0]",
                "--set", "sweep.refine.rounds=0")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "failed: sweep" in r.stderr and "NaN in physics state at update 1 (beta=1)" in r.stderr
    assert "failed: sweep" not in r.stdout  # stdout keeps the table; why a run failed goes to stderr
    lock = json.loads((d / "locks" / "sweep.json").read_text())
    assert lock["locked"]["beta"] == 0.0  # the only eligible cell
    assert [c["eligible"] for c in lock["candidates"]] == [True, False]
    old = os.getcwd()
    os.chdir(d)
    try:
        os.environ["SDO_CODE_VERSION"] = "test-cv"
        p = make_plan(load_study("pipeline.yaml", ["sweep.grid.beta=[0.0,1.0]", "sweep.refine.rounds=0"]), RunStore("runs"))
    finally:
        os.environ.pop("SDO_CODE_VERSION")
        os.chdir(old)
    assert p.stages["formal"].status == "done" and p.stages["sweep"].status == "frozen"
    assert sorted(r.status for r in p.stages["sweep"].runs) == ["done", "done", "failed", "failed"]
    # failed runs are not rerun by default...
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--set", "sweep.grid.beta=[0.0,1.0]",
                "--set", "sweep.refine.rounds=0")
    assert r.returncode == 1 and " start" not in r.stdout


def test_mlflow_artifacts_beside_a_sqlite_db_elsewhere(tmp_path):
    """--tracking-uri sqlite:///elsewhere/mlflow.db keeps the artifacts in elsewhere/mlruns, not in
    the working directory (MLflow's own default for a sqlite store is ./mlruns wherever the db is)."""
    d = workdir(tmp_path / "work")
    db = tmp_path / "elsewhere" / "mlflow.db"
    db.parent.mkdir()
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--only", "predictor", "--tracking-uri", f"sqlite:///{db}")
    assert r.returncode == 0, r.stdout + r.stderr
    assert not (d / "mlruns").exists() and not (d / "mlflow.db").exists()
    from mlflow.tracking import MlflowClient

    c = MlflowClient(f"sqlite:///{db}")
    exp = c.get_experiment_by_name("sdo-test")
    assert exp.artifact_location == (db.parent / "mlruns").as_uri()
    logged = [p for p in (db.parent / "mlruns").rglob("*") if p.is_file()]
    assert any(p.name == "curve.csv" for p in logged), logged


def test_missing_stage_function_refused(tmp_path):
    # a stage module loaded after sdo.stages takes the diagnostic kind's function away again: the run
    # is refused before anything is written, with the one-line message and exit code 2
    d = workdir(tmp_path)
    drop = tmp_path / "drop_diagnostic.py"
    drop.write_text("from sdo.orchestrate import registry\nregistry._REGISTRY.pop('diagnostic', None)\n")
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", SDO_STAGE_MODULES=f"{STAGES},{drop}")
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.startswith("no stage function registered for kind 'diagnostic'"), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    assert not (d / "runs").exists() and not (d / "mlflow.db").exists()


def test_report_built_for_runs_made_with_overrides(tmp_path):
    import pandas as pd

    d = workdir(tmp_path)
    over = ["sweep.grid.beta=[0.0,0.2]"]
    r = sdo_run(d, "pipeline.yaml", "--executor", "inprocess", "--no-mlflow", "--set", over[0],
                "--report-dir", "rep", SDO_NO_REPORT="0")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "not built" not in r.stdout and (d / "rep" / "runs.csv").exists(), r.stdout
    rows = pd.read_csv(d / "rep" / "runs.csv")
    keys = {x.key for x in plan_of(d, overrides=over).runs if x.key}
    assert len(rows) > 0 and set(rows["run_key"]) <= keys
    assert {0.2} <= set(rows["beta"].dropna())  # the overridden sweep's runs, not the spec as written
    t4 = pd.read_csv(d / "rep" / "tables" / "table4_settings.csv")
    refs = t4[(t4["section"] == "ENV") & (t4["parameter"] == "references")]["value"].tolist()
    assert refs and "fake_reference" in str(refs[0])  # Table 4 names the reference the runs tracked

