"""The Ray executor on a real local Ray: simulated GPUs (fractions, memory fraction env, CPU tasks
forced to CPU JAX), grouping, a worker killed mid-task retried from its checkpoint, and the immediate
refusal of GPU tasks on a cluster without GPUs."""
import json
import os
import shutil
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from sdo.orchestrate import RunStore, load_study, make_plan  # noqa: E402
from sdo.orchestrate.executors import ExecutorError, gpu_env  # noqa: E402
from sdo.orchestrate.runner import run_study  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "experiments" / "_test"
STAGES = str(REPO / "tests" / "_orchestrate_stages.py")
pytestmark = pytest.mark.slow


def test_gpu_env():
    assert gpu_env(0.5)["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.45"
    assert gpu_env(2)["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.9"
    assert gpu_env(0)["JAX_PLATFORMS"] == "cpu" and "XLA_PYTHON_CLIENT_MEM_FRACTION" not in gpu_env(0)


@pytest.fixture()
def work(tmp_path, monkeypatch):
    for f in SPECS.glob("*.yaml"):
        shutil.copy(f, tmp_path / f.name)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SDO_CODE_VERSION", "ray-test")
    monkeypatch.setenv("SDO_FAKE_STEP_S", "0.01")
    return tmp_path


def test_no_gpu_cluster_refused_at_once(work):
    try:
        with pytest.raises(ExecutorError, match=r"^stage 'formal' asks for 0.5 GPU per task but the Ray cluster has no GPU"):
            run_study("formal.yaml", overrides=["formal.resources.num_gpus=0.5"], executor="ray",
                      ray_init={"num_cpus": 1, "num_gpus": 0}, stages_modules=[STAGES])
    finally:
        ray.shutdown()
    assert not (work / "runs").exists() and not (work / "mlflow.db").exists()


def test_ray_gpu_fractions_grouping_and_worker_loss(work, monkeypatch):
    # inherited by the Ray workers: the first attempt of the pretrain run kills its worker at step 3
    monkeypatch.setenv("SDO_FAKE_CRASH_KIND", "pretrain")
    monkeypatch.setenv("SDO_FAKE_CRASH_STEP", "3")
    over = ["formal.resources.num_gpus=0.5", "predictor.resources.num_gpus=1"]
    try:
        res = run_study("formal.yaml", overrides=over, executor="ray", store="runs",
                        ray_init={"num_cpus": 2, "num_gpus": 2}, stages_modules=[STAGES], tracking_uri="sqlite:///mlflow.db")
    finally:
        ray.shutdown()
    assert res.exit_code == 0
    plan = make_plan(load_study("formal.yaml", over), RunStore("runs"))
    assert plan.counts() == {"done": 1 + 1 + 1 + 2 + 4}
    store = RunStore("runs")
    by_stage = {}
    for r in plan.runs:
        by_stage.setdefault(r.stage, []).append(store.run(r.key))
    # worker loss: Ray retried the task, which resumed from the step-2 checkpoint
    (pre,) = by_stage["predictor"]
    st = pre.status()
    assert (pre.path / "crashed-once").exists() and st["attempts"] == 2 and st["resumed_from"] == 2
    assert [m["step"] for m in pre.read_metrics()] == [1, 2, 3, 4, 5]
    seen = {r.stage: json.loads((store.run(r.key).path / "env-seen.json").read_text()) for r in plan.runs}
    assert seen["predictor"]["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.9" and seen["predictor"]["JAX_PLATFORMS"] == ""
    assert seen["formal"]["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.45"
    assert seen["data"]["JAX_PLATFORMS"] == "cpu" and seen["data"]["CUDA_VISIBLE_DEVICES"] in (None, "")
    # formal: 4 runs grouped 2 per task -> 2 worker tasks, each seeing its runs together
    groups = {tuple(json.loads((d.path / "env-seen.json").read_text())["group"]) for d in by_stage["formal"]}
    assert sorted(len(g) for g in groups) == [2, 2]
    # same results as the in-process executor (no crash) on the same specs
    ref = work / "ref"
    monkeypatch.delenv("SDO_FAKE_CRASH_KIND")
    lock = json.loads((work / "locks" / "sweep.json").read_text())
    (work / "locks" / "sweep.json").unlink()  # a lock freezes its sweep for every store: re-run it
    r2 = run_study("formal.yaml", overrides=over, executor="inprocess", store=str(ref), tracking_uri=None,
                   stages_modules=[STAGES])
    assert r2.exit_code == 0
    assert json.loads((work / "locks" / "sweep.json").read_text())["locked"] == lock["locked"]
    for r in plan.runs:
        assert RunStore(ref).run(r.key).results() == store.run(r.key).results(), r.stage
    # MLflow: one run per key even though the pretrain task ran twice
    from mlflow.tracking import MlflowClient

    c = MlflowClient("sqlite:///mlflow.db")
    exp = c.get_experiment_by_name("sdo-test-multi")
    runs = c.search_runs([exp.experiment_id], filter_string="tags.`sdo.role` = 'run'", max_results=100)
    assert len(runs) == 9 and len({x.data.tags["sdo.run_key"] for x in runs}) == 9
