"""The driver: plan, execute what is not done (topologically, replanning after every task), lock
validation stages, sync MLflow, report. Exit codes: 0 all done, 1 some run failed, 2 refused input,
130 interrupted (Ctrl-C), 143 terminated (SIGTERM); both leave the state resumable.

One driver per store: the driver holds ``<store>/.lock`` (``fcntl.flock``) for its lifetime; a
second one is refused at once (or waits, ``wait=True``)."""
from __future__ import annotations

import errno
import importlib.util
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from .executors import Executor, ExecutorError, InProcessExecutor, RayExecutor, payload
from .headline import study_outcome
from .plan import Plan, make_plan, write_lock
from .progress import make_reporter, print_summary
from .registry import RegistryError, get_stage, stage_modules
from .spec import SpecError, Study, load_study
from .store import RunStore, StoreBusy, StoreError
from .tracking import Tracker

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 1, 2, 130, 143


class EngineError(Exception):
    """Refused before anything was written (exit 2)."""


@dataclass
class StudyResult:
    plan: Plan
    exit_code: int
    interrupted: bool = False
    failed: list[str] = field(default_factory=list)
    tracking_uri: str | None = None
    headline: object | None = None  # analysis.headline.Headline, printed last


def ray_available() -> bool:
    return importlib.util.find_spec("ray") is not None


def _check_registry(plan: Plan, modules: list[str]) -> None:
    for sp in plan.stages.values():
        if any(r.status not in ("done", "frozen") for r in sp.runs) or (sp.kind == "validation" and sp.lock is None):
            get_stage(sp.kind, modules)


def _check_backends(plan: Plan, spec_path, ray_address: str | None) -> None:
    """Refuse, before anything runs, a stage with work left whose ``env.backend`` cannot run here
    (Warp without warp-lang or a CUDA GPU). On a Ray cluster the workers decide (they may have GPUs)."""
    if ray_address:
        return
    from sdo.control.physics import backend_problem  # noqa: PLC0415 (imports JAX only when a stage asks for Warp)

    for sp in plan.stages.values():
        env = getattr(sp.spec.model, "env", None)
        backend = getattr(env, "backend", None)
        if backend in (None, "jax") or all(r.status in ("done", "frozen") for r in sp.runs):
            continue
        problem = backend_problem(backend)
        if problem:
            raise SpecError(spec_path, f"{sp.name}.env.backend", problem)


def _has_work(plan: Plan, retry_failed: bool) -> bool:
    return any(r.status not in ("done", "frozen") and (retry_failed or r.status != "failed") for r in plan.runs) \
        or any(sp.ready_to_lock and sp.lock is None for sp in plan.stages.values())


def run_study(spec_path: str | os.PathLike, *, overrides: list[str] | tuple[str, ...] = (), store: str | os.PathLike = "runs",
              executor: str = "auto", ray_address: str | None = None, ray_init: dict | None = None,
              tracking_uri: str | None = "sqlite:///mlflow.db", only: str | None = None,
              stages_modules: list[str] | tuple[str, ...] = (), retry_failed: bool = False,
              stream: TextIO | None = None, handle_sigint: bool = False, sync_every: float = 10.0,
              report: bool = False, report_dir: str | os.PathLike | None = None, wait: bool = False,
              redo: bool = True, reuse_lock: bool = False) -> StudyResult:
    """Run a study to completion (or until Ctrl-C / SIGTERM). ``tracking_uri=None`` skips MLflow.

    ``wait``: wait for another driver of the same store instead of refusing. ``redo=False``: refuse
    (one line naming the file) instead of redoing a corrupt run. ``reuse_lock``: keep a validation
    lock file although it was chosen from other runs than the spec sweeps now.

    ``report=True`` builds the study report (``analysis``) once the runs are over (not after Ctrl-C),
    into ``report_dir`` (default ``reports/<study>/``); a report error is printed, never raised.

    Raises SpecError / RegistryError / ExecutorError before anything is written."""
    stream = stream or sys.stdout
    study = load_study(spec_path, overrides)
    st = RunStore(store)
    if only and only not in study.stages:
        raise SpecError(spec_path, "--only", f"unknown stage '{only}'")
    plan = make_plan(study, st, only=only)
    modules = stage_modules(stages_modules)
    _check_registry(plan, modules)
    _check_backends(plan, spec_path, ray_address)
    fresh_store = not st.root.exists()
    store_lock = _lock_store(st, plan, wait, stream)
    try:
        return _run_locked(study, st, spec_path, overrides, plan, modules, store_lock, executor=executor,
                           ray_address=ray_address, ray_init=ray_init, tracking_uri=tracking_uri, only=only,
                           retry_failed=retry_failed, stream=stream, handle_sigint=handle_sigint,
                           sync_every=sync_every, report=report, report_dir=report_dir, redo=redo,
                           reuse_lock=reuse_lock)
    except (SpecError, RegistryError, ExecutorError, EngineError):
        # refused before anything ran: a store this call created holds only its lock file; leave
        # nothing behind ("nothing half-written")
        if fresh_store and store_lock is not None and [p.name for p in st.root.iterdir()] == [".lock"]:
            (st.root / ".lock").unlink(missing_ok=True)
            st.root.rmdir()
        raise
    finally:
        if store_lock is not None:
            store_lock.release()


def _lock_store(st: RunStore, plan: Plan, wait: bool, stream: TextIO):
    """Take the store's lock (None: a read-only store with nothing to write)."""
    try:
        return st.lock(wait=wait, on_wait=lambda msg: stream.write(msg + "\n"))
    except StoreBusy as e:
        raise EngineError(str(e)) from None
    except OSError as e:
        if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM) and not plan.runnable() and not any(
                sp.ready_to_lock and sp.lock is None for sp in plan.stages.values()):
            return None  # nothing will be written: a read-only store is fine
        raise EngineError(f"store {st.root} is not writable ({e.strerror or e})") from None


def check_plan(plan: Plan, redo: bool = True, reuse_lock: bool = False, stream: TextIO | None = None) -> None:
    """Refuse a plan whose validation lock is stale (unless ``reuse_lock``) or, with ``redo=False``,
    one with corrupt runs. Raises EngineError (one line)."""
    for sp in plan.stages.values():
        if sp.lock_stale:
            if not reuse_lock:
                raise EngineError(sp.lock_stale)
            if stream is not None:
                stream.write(f"[{sp.name}] --reuse-lock: keeping {sp.lock_path} although it was chosen from other runs\n")
    if not redo:
        for r in plan.runs:
            if r.redo:
                raise EngineError(f"{r.note.split(': ', 1)[1].removesuffix(' (redone)')} (run {r.key} of stage "
                                  f"'{r.stage}'; --no-redo given, so it is not redone)")


def _run_locked(study, st, spec_path, overrides, plan, modules, store_lock, *, executor, ray_address, ray_init,
                tracking_uri, only, retry_failed, stream, handle_sigint, sync_every, report, report_dir, redo,
                reuse_lock) -> StudyResult:
    plan = make_plan(study, st, only=only)  # again: the store may have moved on while we waited
    check_plan(plan, redo, reuse_lock, stream)
    if executor == "auto":
        executor = "ray" if (ray_address or ray_available()) else "inprocess"
    if executor == "ray" and not _has_work(plan, retry_failed):
        executor = "inprocess"  # nothing left to run: no Ray instance to start or join
    ex = _make_executor(executor, modules, ray_address, ray_init)
    try:  # refuse impossible resource requests before anything is written
        ex.start()
        ex.check_resources([{"stage": sp.name, **sp.spec.model.resources.model_dump()} for sp in plan.stages.values()
                            if any(r.status not in ("done", "frozen") for r in sp.runs)])
    except ExecutorError:
        ex.shutdown()
        raise
    tracker = None
    if tracking_uri:
        try:
            tracker = Tracker(tracking_uri, plan).start()  # DB + experiment exist before any task is submitted
        except Exception as e:  # noqa: BLE001
            ex.shutdown()
            first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
            raise EngineError(f"MLflow at {tracking_uri} is not usable ({first}); start it, or run with --no-mlflow "
                              f"and `sdo-run sync {spec_path}` later") from None
        except BaseException:
            ex.shutdown()
            raise
    if store_lock is not None:
        st.root.mkdir(parents=True, exist_ok=True)
        st.clear_stop()
    if retry_failed:
        for r in plan.runs:
            if r.status == "failed":
                st.run(r.key).set_status("partial", reason="retry requested")

    stop = threading.Event()
    old_handlers: dict = {}
    got_signal: list[int] = []

    def on_sigint(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        got_signal.append(signum)
        stop.set()
        st.request_stop()
        ex.request_stop()
        what = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        reporter.message(f"{what}: stopping after a checkpoint (again to abort at once)")

    reporter = make_reporter(stream)
    if handle_sigint and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):  # SIGTERM: what a scheduler or `docker stop` sends
            old_handlers[sig] = signal.signal(sig, on_sigint)

    sync_error: list[str] = []
    last_sync = [time.monotonic()]
    by_key: dict = {}

    def sync(keys) -> None:
        if tracker is None or sync_error:
            return
        try:
            for k in keys:
                if k in by_key and not by_key[k].redo:  # a corrupt run is synced once it is redone
                    try:
                        tracker.sync_run(by_key[k])
                    except StoreError:  # an unreadable run file: this run waits for `sdo-run sync`
                        continue
        except Exception as e:  # noqa: BLE001 - MLflow down: keep running, the store has everything
            sync_error.append(f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
            reporter.message(f"MLflow sync failed ({sync_error[0]}); continuing without it. "
                             f"Later: sdo-run sync {spec_path}")

    def on_progress(ctx, done, total, info):
        r = by_key.get(ctx.key)
        if r is not None:
            reporter.run_progress(r, done, total, info)
        if tracker is not None and time.monotonic() - last_sync[0] > sync_every:
            last_sync[0] = time.monotonic()
            sync([ctx.key])

    def replan() -> Plan:
        nonlocal plan
        while True:
            plan = make_plan(study, st, only=only)
            locked = False
            for sp in plan.stages.values():
                if sp.ready_to_lock and sp.lock is None:
                    lock = write_lock(sp, study)
                    reporter.message(f"[{sp.name}] locked {lock['locked']} -> {sp.lock_path}")
                    locked = True
            if not locked:
                break
        by_key.update({r.key: r for r in plan.runs if r.key})
        reporter.stages(plan)
        return plan

    reporter.begin(plan)
    if tracker is not None:
        try:
            tracker.sync_plan(plan)  # catch up on anything produced elsewhere (e.g. a GPU machine)
        except Exception as e:  # noqa: BLE001
            sync_error.append(f"{type(e).__name__}: {e}")
    ex.hooks(on_start=sync, on_progress=on_progress)
    try:
        _schedule(ex, st, study.name, replan, stop, reporter, sync, tracker, sync_every, last_sync, by_key)
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        reporter.close()
        ex.shutdown()
        if store_lock is not None:
            st.clear_stop()
    plan = make_plan(study, st, only=only)
    if tracker is not None and not sync_error:
        try:
            tracker.sync_plan(plan)
        except Exception as e:  # noqa: BLE001
            sync_error.append(f"{type(e).__name__}: {e}")
    err = sys.stderr if stream is sys.stdout else stream  # the CLI: what went wrong goes to stderr
    print_summary(plan, stream, err)
    if sync_error:
        err.write(f"MLflow was not fully synced ({sync_error[0]}): run `sdo-run sync {spec_path}`\n")
    failed = [r.key for r in plan.runs if r.status in ("failed", "blocked") and r.key]
    stuck = [sp.name for sp in plan.stages.values() if sp.status not in ("done", "frozen")]
    interrupted = stop.is_set()
    outcome = None
    if not interrupted:  # the report (when asked) and the headline, printed last, logged on the parents
        outcome = study_outcome(spec_path, overrides, st, report=report, report_dir=report_dir,
                                tracker=None if sync_error else tracker, stream=stream)
    stream.write(f"results: {st.root}\n")
    if outcome is not None and outcome.report_line:
        stream.write(outcome.report_line + "\n")
    if tracking_uri:
        stream.write(f"MLflow: experiment '{study.name}' at {tracking_uri}; open it with "
                     f"`mlflow ui --backend-store-uri {tracking_uri}`\n")
    if outcome is not None and outcome.headline is not None:
        stream.write("\n" + outcome.headline.text())
    code = EXIT_FAILED if failed or stuck else EXIT_OK
    if interrupted:
        code = EXIT_TERMINATED if got_signal and got_signal[0] == signal.SIGTERM else EXIT_INTERRUPTED
    return StudyResult(plan, code, interrupted, failed, tracking_uri,
                       headline=outcome.headline if outcome is not None else None)


def _make_executor(executor: str, modules: list[str], ray_address: str | None, ray_init: dict | None) -> Executor:
    if executor == "ray":
        return RayExecutor(modules, address=ray_address, init_kwargs=ray_init)
    if executor == "inprocess":
        return InProcessExecutor(modules)
    raise EngineError(f"--executor: unknown executor '{executor}' (inprocess or ray)")


def _schedule(ex: Executor, st: RunStore, study_name: str, replan, stop: threading.Event, reporter, sync,
              tracker, sync_every: float, last_sync: list[float], by_key: dict) -> None:
    """The schedule loop, one for every executor: replan (locking finished validation stages), submit
    the ready tasks while the executor has room (each run tried twice at most), wait for finished
    ones, report; after a stop nothing more is submitted, and tasks still running after 120 s are
    cancelled. A task that returns a partial run (it saw the stop) stops the study."""
    attempted: dict[str, int] = {}
    inflight: set[str] = set()
    stop_since = None
    while True:
        if stop.is_set() and not ex.pending():
            break
        plan = replan()
        if not stop.is_set():
            for task in plan.tasks():
                if ex.capacity is not None and ex.pending() >= ex.capacity:
                    break
                if any(r.key in inflight or attempted.get(r.key, 0) >= 2 for r in task):
                    continue
                for r in task:
                    attempted[r.key] = attempted.get(r.key, 0) + 1
                    inflight.add(r.key)
                    reporter.run_started(r)
                ex.submit(st, [payload(r, study_name, st) for r in task])
        elif stop_since is None:
            stop_since = time.monotonic()
        if not ex.pending():
            break
        for keys, out in ex.wait(timeout=1.0):
            inflight -= set(keys)
            if isinstance(out, BaseException):  # a task lost for good (e.g. its worker died, retries spent)
                for k in keys:
                    rd = st.run(k)
                    if rd.state() != "done":
                        rd.set_status("failed", reason=f"task lost: {type(out).__name__}: {out}")
                    reporter.run_finished(by_key[k], rd.state(), rd.status().get("reason"))
            else:
                for o in out:
                    reporter.run_finished(by_key[o["key"]], o["status"], o["reason"])
                if any(o["status"] == "partial" for o in out):
                    stop.set()
            sync(keys)
        for k in inflight:  # tasks running elsewhere: their progress, from the store
            p = st.run(k).progress()
            if p and k in by_key:
                reporter.run_progress(by_key[k], p["done"], p["total"], p.get("info", {}))
        if inflight and tracker is not None and time.monotonic() - last_sync[0] > sync_every:
            last_sync[0] = time.monotonic()
            sync(inflight)
        if stop_since is not None and time.monotonic() - stop_since > 120:
            ex.cancel_all()


def sync_study(spec_path, *, overrides=(), store="runs", tracking_uri="sqlite:///mlflow.db", only=None,
               wait: bool = False) -> int:
    """Re-sync the whole store into MLflow (e.g. after the server was down, or for run dirs made on a
    machine without MLflow). Returns the number of runs synced."""
    study = load_study(spec_path, overrides)
    st = RunStore(store)
    plan = make_plan(study, st, only=only)
    try:
        lock = st.lock(wait=wait)
    except StoreBusy as e:
        raise EngineError(str(e)) from None
    try:
        try:
            tracker = Tracker(tracking_uri, plan).start()
        except Exception as e:  # noqa: BLE001
            first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
            raise EngineError(f"MLflow at {tracking_uri} is not usable ({first})") from None
        n = tracker.sync_plan(plan)
        for line in tracker.skipped:
            sys.stderr.write(f"not synced: {line}\n")
        return n
    finally:
        lock.release()


def verify_study(spec_path, *, overrides=(), store="runs", only=None, stream: TextIO | None = None) -> int:
    """Check every run directory of the store (and the spec's lock files): JSON files readable,
    config.json hashing to its key, results/artifacts matching their records, every artifact its
    sha256 and size, every checkpoint readable. Prints one line per problem; returns their number."""
    stream = stream or sys.stdout
    study = load_study(spec_path, overrides)
    st = RunStore(store)
    plan = make_plan(study, st, only=only)
    n_bad = 0
    keys = st.keys()
    for k in keys:
        rd = st.run(k)
        probs = rd.problems(deep=True, cached=False)
        for step, path in rd.ckpt.files():
            try:
                rd.ckpt.read(path)
            except Exception as e:  # noqa: BLE001
                probs.append(f"{path}: unreadable checkpoint ({type(e).__name__}); the previous one will be used")
        for p in probs:
            stream.write(p + "\n")
        n_bad += len(probs)
    for sp in plan.stages.values():
        if sp.lock_stale:
            stream.write(sp.lock_stale + "\n")
            n_bad += 1
    stream.write(f"verified {len(keys)} run directories in {st.root}: "
                 + (f"{n_bad} problem(s)\n" if n_bad else "all checks pass\n"))
    return n_bad
