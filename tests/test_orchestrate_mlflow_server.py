"""MLflow through a real `mlflow server` process on loopback: runs made offline (e.g. on the GPU
machine) are synced later, a re-sync adds nothing, a run killed mid-way and resumed keeps its MLflow
run id and its metrics are not duplicated, and a server that dies mid-study does not stop it."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from sdo.orchestrate import RunStore, load_study, make_plan

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "experiments" / "_test"
STAGES = str(REPO / "tests" / "_orchestrate_stages.py")
pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(d: Path):
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", f"sqlite:///{d / 'server.db'}",
         "--artifacts-destination", str(d / "artifacts"), "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    t = time.monotonic()
    while time.monotonic() - t < 90:
        try:
            if urllib.request.urlopen(url + "/health", timeout=2).status == 200:
                return proc, url
        except OSError:
            time.sleep(0.3)
        if proc.poll() is not None:
            break
    stop_server(proc)
    raise AssertionError("mlflow server did not come up")


def stop_server(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def env(**x):
    return {**os.environ, "SDO_STAGE_MODULES": STAGES, "SDO_CODE_VERSION": "srv-test", "SDO_FAKE_STEP_S": "0.01",
            "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "5", "SDO_NO_REPORT": "1", **x}


def sdo(cwd, *args, **x):
    return subprocess.run([sys.executable, "-m", "sdo.orchestrate.cli", *args], cwd=cwd, env=env(**x),
                          capture_output=True, text=True, timeout=300)


def test_mlflow_server_sync_resume_and_outage(tmp_path):
    for f in SPECS.glob("*.yaml"):
        shutil.copy(f, tmp_path / f.name)
    # 1. made offline (no MLflow at all)
    r = sdo(tmp_path, "formal.yaml", "--only", "calibration", "--executor", "inprocess", "--no-mlflow")
    assert r.returncode == 0, r.stdout + r.stderr
    proc, url = start_server(tmp_path)
    try:
        from mlflow.tracking import MlflowClient

        c = MlflowClient(url)
        r = sdo(tmp_path, "sync", "formal.yaml", "--only", "calibration", "--tracking-uri", url)
        assert r.returncode == 0 and "synced 3 runs" in r.stdout, r.stdout + r.stderr
        exp = c.get_experiment_by_name("sdo-test-multi")

        def runs():
            return c.search_runs([exp.experiment_id], max_results=500)

        first = {x.info.run_id for x in runs()}
        assert len(first) == 6  # 3 stage parents + 3 runs
        kids = [x for x in runs() if x.data.tags.get("sdo.role") == "run"]
        parents = {x.info.run_id: x.data.tags["sdo.stage"] for x in runs() if x.data.tags.get("sdo.role") == "stage"}
        assert {parents[k.data.tags["mlflow.parentRunId"]] for k in kids} == {"data", "predictor", "calibration"}
        pre = [k for k in kids if k.data.tags["sdo.kind"] == "pretrain"][0]
        assert sorted(h.step for h in c.get_metric_history(pre.info.run_id, "loss")) == [1, 2, 3, 4, 5]
        assert "curve.csv" in [a.path for a in c.list_artifacts(pre.info.run_id)]
        # 2. re-sync: nothing new
        r = sdo(tmp_path, "sync", "formal.yaml", "--only", "calibration", "--tracking-uri", url)
        assert r.returncode == 0
        assert {x.info.run_id for x in runs()} == first
        assert len(c.get_metric_history(pre.info.run_id, "loss")) == 5

        # 3. a run killed after some metrics were synced, then resumed: same run id, no duplicates
        over = ["--set", "predictor.train.coarse_steps=40"]
        p = subprocess.Popen([sys.executable, "-m", "sdo.orchestrate.cli", "formal.yaml", "--only", "predictor",
                              "--executor", "inprocess", "--tracking-uri", url, "--sync-every", "0.3", *over],
                             cwd=tmp_path, env=env(SDO_FAKE_STEP_S="0.05"), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        os.chdir(tmp_path)
        os.environ["SDO_CODE_VERSION"] = "srv-test"
        try:
            key = [x.key for x in make_plan(load_study("formal.yaml", ["predictor.train.coarse_steps=40"]),
                                            RunStore("runs")).runs if x.stage == "predictor"][0]
        finally:
            os.environ.pop("SDO_CODE_VERSION")
            os.chdir(REPO)
        meta = tmp_path / "runs" / key / "mlflow.json"
        t = time.monotonic()
        while time.monotonic() - t < 60:
            m = json.loads(meta.read_text()).get(url, {}) if meta.exists() else {}
            if m.get("synced", {}).get("loss", 0) >= 5:
                break
            time.sleep(0.05)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        run_id = json.loads(meta.read_text())[url]["run_id"]
        assert c.get_run(run_id).info.status == "RUNNING"
        r = sdo(tmp_path, "formal.yaml", "--only", "predictor", "--executor", "inprocess", "--tracking-uri", url, *over)
        assert r.returncode == 0, r.stdout + r.stderr
        same = [x for x in runs() if x.data.tags.get("sdo.run_key") == key]
        assert [x.info.run_id for x in same] == [run_id] and same[0].info.status == "FINISHED"
        assert sorted(h.step for h in c.get_metric_history(run_id, "loss")) == list(range(1, 43))
        assert same[0].data.tags["sdo.attempts"] == "2"
    finally:
        stop_server(proc)
    # 4. the server is gone: the study still runs (store is the truth) and says how to sync later
    r = sdo(tmp_path, "formal.yaml", "--only", "calibration", "--executor", "inprocess", "--tracking-uri", url,
            "--set", "calibration.calibration.bootstrap_seed=3")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stdout + r.stderr
