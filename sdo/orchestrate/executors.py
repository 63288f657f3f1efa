"""Executors: run tasks (groups of runs of one stage) in this process or as Ray tasks.

Every executor has the same small interface (:class:`Executor`), over which ``runner.run_study``
has one schedule loop: ``submit`` a task (its payloads, see :func:`payload`) and get a handle, ``wait``
for finished tasks (``[(keys, outcomes or the exception that lost the task)]``), ``pending`` tasks,
``capacity`` (how many tasks may be in flight at once; None: no limit), ``request_stop`` /
``cancel_all`` / ``shutdown``. ``hooks`` are callbacks an executor that runs tasks in the driver
calls (``on_start(keys)``, ``on_progress(ctx, done, total, info)``); a remote one ignores them and the
driver reads progress from the store instead.

A task is executed by :func:`run_group`, a plain function that only needs the store directory:
it checks every upstream run it reads (artifacts against their sha256, JSON files against their
records), opens each run (resuming from its newest readable checkpoint, truncating metrics past it;
a corrupt or stale run directory is set aside first), calls the stage function, and records done /
failed / partial in the store. The store is the source of truth, so
a Ray task that is retried after its worker died simply resumes.
"""
from __future__ import annotations

import os
import socket
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Protocol

from .context import Interrupted, RunContext, RunFailed
from .registry import get_stage
from .spec import typed_run_config
from .store import RunStore, StoreError, atomic_write_bytes, atomic_write_json


class ExecutorError(Exception):
    """Refused before anything ran (e.g. GPUs asked where the cluster has none): exit 2."""


Finished = list[tuple[list[str], "list[dict] | BaseException"]]


class Executor(Protocol):
    """What ``runner.run_study`` needs of an executor (see the module doc)."""

    name: str
    capacity: int | None

    def start(self) -> None: ...
    def check_resources(self, tasks_resources: list[dict]) -> None: ...
    def hooks(self, on_start: Callable | None = None, on_progress: Callable | None = None) -> None: ...
    def submit(self, store: RunStore, payloads: list[dict]) -> Any: ...
    def wait(self, timeout: float) -> Finished: ...
    def pending(self) -> int: ...
    def request_stop(self) -> None: ...
    def cancel_all(self) -> None: ...
    def shutdown(self) -> None: ...


def payload(run, study_name: str, store: RunStore) -> dict:
    """What a worker needs to execute one planned run (JSON-able)."""
    inputs = {}
    for name, ref in run.inputs.items():
        if "path" in ref:
            inputs[name] = ref["path"]
        else:
            paths = [str(store.root / k) for k in ref["runs"]]
            inputs[name] = paths[0] if len(paths) == 1 else paths
    return {
        "key": run.key, "stage": run.stage, "kind": run.kind, "condition": run.condition, "seed": run.seed,
        "params": run.params, "config": run.config, "identity": run.identity, "inputs": inputs,
        "round": run.round, "study": study_name, "resources": run.resources,
        "deps": sorted(set(run.deps)), "redo": bool(getattr(run, "redo", False)),
    }


def _stop_checker(store: RunStore, flag: threading.Event | None) -> Callable[[], bool]:
    last = [0.0, False]

    def stop() -> bool:
        if flag is not None and flag.is_set():
            return True
        t = time.monotonic()
        if t - last[0] > 0.2:
            last[0] = t
            last[1] = store.stop_file.exists()
        return last[1]

    return stop


def run_group(store_root: str, runs: list[dict], modules: list[str], sys_path: list[str] | None = None,
              stop_flag: threading.Event | None = None, on_progress: Callable | None = None,
              on_start: Callable | None = None) -> list[dict]:
    """Execute one task; returns ``[{key, status, reason}]`` (status: done | failed | partial)."""
    for p in sys_path or []:
        if p not in sys.path:
            sys.path.insert(0, p)
    store = RunStore(store_root)
    stop = _stop_checker(store, stop_flag)
    outcomes: dict[str, dict] = {}
    ctxs: list[RunContext] = []
    sf = get_stage(runs[0]["kind"], modules)
    consumed: dict[str, str] = {}
    for k in sorted({d for r in runs for d in r.get("deps", [])}):
        up = store.run(k)
        bad = up.problems(deep=True, cached=False)  # what this task reads is checked before use
        if not bad and up.state(deep=False) != "done":
            bad = [f"{up.path}: not finished"]
        if bad:
            why = f"input run {k} failed its check: {bad[0]}"
            return [{"key": r["key"], "status": "waiting", "reason": why} for r in runs]
        consumed[k] = up.results_hash()
    for r in runs:
        rd = store.run(r["key"])
        state = rd.state(deep=True)
        if state == "corrupt" or (r.get("redo") and state == "done"):
            rd.quarantine(store.root)  # set aside (kept in <store>/.quarantine/), redone from scratch
        elif state == "done":
            outcomes[r["key"]] = {"key": r["key"], "status": "done", "reason": None}
            continue
        rd.init({**r["identity"], "stage": r["stage"], "study": r["study"], "round": r["round"],
                 "resources": r["resources"]})
        atomic_write_json(rd.path / "inputs.json", {k: consumed[k] for k in r.get("deps", []) if k in consumed})
        step, set_aside = rd.ckpt.usable_step()
        rd.truncate_metrics(step)
        (rd.path / "results.json").unlink(missing_ok=True)
        rd.set_status("running", resumed_from=step, **({"checkpoints_set_aside": set_aside} if set_aside else {}))
        ctxs.append(RunContext(
            key=r["key"], stage=r["stage"], kind=r["kind"], condition=r["condition"], seed=r["seed"],
            params=r["params"], config=r["config"], cfg=typed_run_config(r["kind"], r["config"]),
            run_dir=rd.path,
            inputs={k: ([Path(x) for x in v] if isinstance(v, list) else Path(v)) for k, v in r["inputs"].items()},
            rundir=rd, stop_check=stop, on_progress=on_progress, resumed_from=step,
        ))
    if on_start is not None:
        on_start([c.key for c in ctxs])

    def finish(ctx: RunContext, res: Any) -> None:
        rd = ctx.rundir
        if isinstance(res, RunFailed):
            rd.set_status("failed", reason=res.reason)
            outcomes[ctx.key] = {"key": ctx.key, "status": "failed", "reason": res.reason}
            return
        if not isinstance(res, dict):
            reason = f"stage function returned {type(res).__name__}, expected a results dict"
            rd.set_status("failed", reason=reason)
            outcomes[ctx.key] = {"key": ctx.key, "status": "failed", "reason": reason}
            return
        rd.write_results(res)
        rd.set_status("done")
        outcomes[ctx.key] = {"key": ctx.key, "status": "done", "reason": None}

    def abort(pending: list[RunContext], exc: BaseException) -> None:
        for ctx in pending:
            rd = ctx.rundir
            if isinstance(exc, (Interrupted, KeyboardInterrupt)):
                outcomes[ctx.key] = {"key": ctx.key, "status": "partial", "reason": "interrupted"}
                try:
                    rd.set_status("partial", reason="interrupted")
                except OSError as e2:  # e.g. disk full: the run stays 'running', which plans as partial/todo
                    outcomes[ctx.key]["reason"] = f"interrupted; status not written ({e2})"
            else:
                reason = exc.reason if isinstance(exc, RunFailed) else " ".join(f"{type(exc).__name__}: {exc}".split())
                outcomes[ctx.key] = {"key": ctx.key, "status": "failed", "reason": reason}
                try:
                    if not isinstance(exc, RunFailed):
                        atomic_write_bytes(rd.path / "error.txt", "".join(traceback.format_exception(exc)).encode())
                    rd.set_status("failed", reason=reason)
                except OSError as e2:  # disk full / read-only: the reason still reaches the driver
                    outcomes[ctx.key]["reason"] = f"{reason}; status not written ({e2})"

    if ctxs and sf.grouped:
        try:
            results = sf.fn(ctxs)
            if not isinstance(results, (list, tuple)) or len(results) != len(ctxs):
                raise TypeError(f"grouped stage '{sf.kind}' must return one result per run ({len(ctxs)})")
            for ctx, res in zip(ctxs, results):
                finish(ctx, res)
        except BaseException as e:  # noqa: BLE001 - recorded in the store, then re-raised if fatal
            abort([c for c in ctxs if c.key not in outcomes], e)
            if isinstance(e, KeyboardInterrupt) or not isinstance(e, Exception):
                raise
    else:
        for i, ctx in enumerate(ctxs):
            try:
                finish(ctx, sf.fn(ctx))
            except BaseException as e:  # noqa: BLE001
                pending = [ctx] + (ctxs[i + 1:] if isinstance(e, (Interrupted, KeyboardInterrupt)) or not isinstance(e, Exception) else [])
                abort(pending, e)
                if isinstance(e, KeyboardInterrupt) or not isinstance(e, Exception):
                    raise
                if isinstance(e, Interrupted):
                    break
    return [outcomes[r["key"]] for r in runs if r["key"] in outcomes]


# ---------------------------------------------------------------------------------- in-process
class InProcessExecutor:
    """Runs each task in the driver process, one at a time (the GPU machine's executor): ``submit``
    queues it, ``wait`` runs it (so the driver replans between tasks)."""

    name = "inprocess"
    capacity = 1

    def __init__(self, modules: list[str]):
        self.modules = modules
        self.stop_flag = threading.Event()
        self.queue: list[tuple[RunStore, list[dict]]] = []
        self.on_start: Callable | None = None
        self.on_progress: Callable | None = None

    def start(self) -> None:
        pass

    def check_resources(self, tasks_resources: list[dict]) -> None:
        pass  # the stage itself sees the local devices

    def hooks(self, on_start: Callable | None = None, on_progress: Callable | None = None) -> None:
        self.on_start, self.on_progress = on_start, on_progress

    def run(self, store: RunStore, payloads: list[dict], on_progress=None, on_start=None) -> list[dict]:
        return run_group(str(store.root), payloads, self.modules, None, self.stop_flag, on_progress, on_start)

    def submit(self, store: RunStore, payloads: list[dict]) -> int:
        self.queue.append((store, payloads))
        return len(self.queue)

    def wait(self, timeout: float) -> Finished:
        """Run the oldest queued task to its end (``timeout`` does not apply: it runs here). An error
        outside the runs (a stage that cannot be loaded) propagates, as in a plain call."""
        if not self.queue:
            return []
        store, payloads = self.queue.pop(0)
        keys = [p["key"] for p in payloads]
        if self.on_start is not None:
            self.on_start(keys)  # before anything runs (MLflow shows the runs as they are now)
        return [(keys, self.run(store, payloads, on_progress=self.on_progress, on_start=self.on_start))]

    def pending(self) -> int:
        return len(self.queue)

    def request_stop(self) -> None:
        self.stop_flag.set()

    def cancel_all(self) -> None:
        self.queue.clear()

    def shutdown(self) -> None:
        pass


# ----------------------------------------------------------------------------------------- Ray
def _ray_task(store_root: str, runs: list[dict], modules: list[str], sys_path: list[str]) -> list[dict]:
    return run_group(store_root, runs, modules, sys_path)


def gpu_env(num_gpus: float) -> dict[str, str]:
    """Env vars of a task: JAX's memory fraction from the GPU share asked (0.9 of it, so 0.5 GPU ->
    0.45), or JAX_PLATFORMS=cpu for CPU tasks (they would otherwise see every GPU). GPU tasks get
    JAX_PLATFORMS="" (auto-detect), so a driver started with JAX_PLATFORMS=cpu does not leak it."""
    env: dict[str, str] = {}
    if num_gpus <= 0:
        env["JAX_PLATFORMS"] = "cpu"
    else:
        env["JAX_PLATFORMS"] = ""
        env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{0.9 * min(num_gpus, 1.0):.3g}"
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        if os.environ.get(k):
            env[k] = os.environ[k]
    return env


class RayExecutor:
    """Ray tasks: local ``ray.init()`` by default, ``address`` for a cluster."""

    name = "ray"
    capacity = None

    def __init__(self, modules: list[str], address: str | None = None, init_kwargs: dict | None = None,
                 max_retries: int = 3):
        self.modules = modules
        self.address = address
        self.init_kwargs = init_kwargs or {}
        self.max_retries = max_retries
        self.inflight: dict[Any, list[str]] = {}
        self._started_here = False

    def start(self) -> None:
        import ray  # local: ray is slow to import; only the Ray executor needs it

        if not ray.is_initialized():
            kw = {"include_dashboard": False, "log_to_driver": True, **self.init_kwargs}
            ray.init(address=self.address, **kw)
            self._started_here = True
        self._remote = ray.remote(_ray_task)

    def check_resources(self, tasks_resources: list[dict]) -> None:
        """Fail at once where a task asks more GPU (or CPU) than any node has: Ray would wait forever."""
        import ray  # local: ray is slow to import; only the Ray executor needs it

        total = ray.cluster_resources()
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        max_gpu = max((n["Resources"].get("GPU", 0.0) for n in nodes), default=0.0)
        max_cpu = max((n["Resources"].get("CPU", 0.0) for n in nodes), default=0.0)
        for tr in tasks_resources:
            g, c = tr["num_gpus"], tr["num_cpus"]
            if g > 0 and max_gpu <= 0:
                raise ExecutorError(
                    f"stage '{tr['stage']}' asks for {g:g} GPU per task but the Ray cluster has no GPU "
                    f"(cluster resources: CPU={total.get('CPU', 0):g}); use --executor inprocess or a GPU cluster")
            if g > max_gpu:
                raise ExecutorError(
                    f"stage '{tr['stage']}' asks for {g:g} GPU per task but the largest Ray node has {max_gpu:g}")
            if c > max_cpu:
                raise ExecutorError(
                    f"stage '{tr['stage']}' asks for {c:g} CPU per task but the largest Ray node has {max_cpu:g}")

    def hooks(self, on_start: Callable | None = None, on_progress: Callable | None = None) -> None:
        pass  # the tasks run elsewhere: the driver reads their progress from the store

    def submit(self, store: RunStore, payloads: list[dict]) -> Any:
        res = payloads[0]["resources"]
        ref = self._remote.options(
            num_gpus=res["num_gpus"], num_cpus=res["num_cpus"], max_retries=self.max_retries,
            retry_exceptions=False, runtime_env={"env_vars": gpu_env(res["num_gpus"])},
            name=f"sdo:{payloads[0]['stage']}:{payloads[0]['key']}",
        ).remote(str(store.root), payloads, self.modules, [os.getcwd()] + [p for p in sys.path if p])
        self.inflight[ref] = [p["key"] for p in payloads]
        return ref

    def wait(self, timeout: float) -> Finished:
        import ray  # local: ray is slow to import; only the Ray executor needs it

        if not self.inflight:
            return []
        ready, _ = ray.wait(list(self.inflight), num_returns=1, timeout=timeout)
        done = []
        for ref in ready:
            keys = self.inflight.pop(ref)
            try:
                done.append((keys, ray.get(ref)))
            except Exception as e:  # noqa: BLE001 - a task lost for good (retries exhausted)
                done.append((keys, e))
        return done

    def pending(self) -> int:
        return len(self.inflight)

    def request_stop(self) -> None:
        pass  # the driver's stop file reaches the workers

    def cancel_all(self) -> None:
        import ray  # local: ray is slow to import; only the Ray executor needs it

        for ref in list(self.inflight):
            ray.cancel(ref)

    def shutdown(self) -> None:
        import ray  # local: ray is slow to import; only the Ray executor needs it

        if self._started_here and ray.is_initialized():
            ray.shutdown()


def host() -> str:
    return socket.gethostname()
