"""The experiment engine: specs -> plan (runs, DAG) -> store -> executors -> MLflow.

Import-light: nothing here imports jax, mujoco, ray or mlflow at import time.

Python API::

    from sdo.orchestrate import load_study, make_plan, run_study, RunStore
    study = load_study("experiments/formal.yaml")
    plan = make_plan(study, RunStore("runs"))          # runs, keys, statuses
    result = run_study("experiments/formal.yaml", executor="inprocess")
"""
from .context import Interrupted, RunContext, RunFailed
from .plan import Plan, PlannedRun, StagePlan, code_version, make_plan, refine_axis, run_key
from .registry import register_stage
from .spec import SpecError, Study, load_study
from .runner import run_study, sync_study
from .store import RunDir, RunStore, atomic_write_bytes, atomic_write_json


__all__ = [
    "Interrupted", "Plan", "PlannedRun", "RunContext", "RunDir", "RunFailed", "RunStore", "SpecError",
    "StagePlan", "Study", "atomic_write_bytes", "atomic_write_json", "code_version", "load_study",
    "make_plan", "refine_axis", "register_stage", "run_key", "run_study", "sync_study",
]
