"""MLflow tracking: the driver is the only writer; it syncs the run store into MLflow.

One experiment per study; a parent run per stage (tag ``sdo.stage``, ``sdo.role=stage``) and a
child run per run (``mlflow.parentRunId``), tagged ``sdo.stage, sdo.kind, sdo.condition, sdo.seed,
sdo.run_key, sdo.git_sha, sdo.spec_hash, sdo.code_version`` and, for filtering in the UI
(``tags.stage = 'formal' and tags.condition = 'sdo'``), plain ``stage, kind, condition, seed,
backend`` (``device`` once done). A run is named ``stage/condition/s<seed>[/swept values]/<run key>``.
Params: the flattened resolved config plus the swept values. Metrics (with steps) from
``metrics.jsonl`` with ``log_batch``. Artifacts: the resolved spec (stage parent run), results.json,
config.json and the artifacts a stage marked ``log=True``.

A stage parent run spans its runs (first start to last end, from the store's ``status.json``) and
carries the stage's summary metrics (``summary.*``: runs done / failed, wall time, mean eval return and
zero-torque ratio per condition, the paired difference, the SDO bonus) and, as its description
(``mlflow.note.content``), the study headline's lines about that stage. The study report (index.html,
headline.txt, tables, figures) is logged under ``report/`` on the parent run of the formal stage (the
last stage where there is none).

Sync is idempotent: the MLflow run id lives in the run dir (``mlflow.json``, keyed by tracking URI),
a run is looked up by its ``sdo.run_key`` tag before one is created (so a crash between create and
store-write leaves no duplicate), and per-metric synced-up-to steps are kept; before a batch is sent
the record is marked ``pending``, and a pending record is reconciled against MLflow's metric history
on the next sync. ``mlflow`` is imported only when a Tracker starts.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from sdo.study import CONTROL_KINDS

from .plan import Plan, PlannedRun, StagePlan, git_sha
from .store import RunStore, StoreError, StoreLock, atomic_write_json, read_json_checked

DEFAULT_URI = "sqlite:///mlflow.db"
_MAX_PARAM = 6000


def sqlite_path(uri: str) -> Path | None:
    if uri.startswith("sqlite:///"):
        return Path(uri[len("sqlite:///"):]).resolve()
    return None


def probe_server(uri: str, timeout: float = 3.0) -> None:
    """For an http(s) tracking URI: refuse in seconds when nothing answers there (MLflow itself
    would retry for minutes). Raises ConnectionError with one line."""
    u = urlparse(uri)
    if u.scheme not in ("http", "https"):
        return
    port = u.port or (443 if u.scheme == "https" else 80)
    try:
        with socket.create_connection((u.hostname or "localhost", port), timeout=timeout):
            pass
    except OSError as e:
        raise ConnectionError(f"nothing answers at {u.hostname}:{port} ({e.strerror or type(e).__name__})") from None


def flatten(d: Any, prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    v = d if isinstance(d, str) else json.dumps(d)
    out[prefix[:-1]] = v if len(v) <= _MAX_PARAM else v[: _MAX_PARAM - 3] + "..."
    return out


def stage_window(sp: StagePlan, store: RunStore) -> tuple[float | None, float | None]:
    """(first start, last end) of a stage's runs as the store recorded them (unix seconds)."""
    t0 = t1 = None
    for r in sp.runs:
        if not r.key:
            continue
        st = store.run(r.key).status() or {}
        a = st.get("started", st.get("created"))
        b = st.get("finished")
        if isinstance(a, (int, float)):
            t0 = a if t0 is None else min(t0, a)
        if isinstance(b, (int, float)):
            t1 = b if t1 is None else max(t1, b)
    return t0, t1


def _fmt_param(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def run_name(r: PlannedRun) -> str:
    """``formal/sdo/s0/<key>``; a sweep cell also names its values (``validation/sdo/s0/tau_distance=0.5/<key>``)."""
    cell = ",".join(f"{k}={_fmt_param(v)}" for k, v in sorted((r.params or {}).items()))
    rnd = f"r{r.round}" if r.round else ""
    return "/".join(x for x in (r.stage, r.condition, f"s{r.seed}", rnd, cell, r.key) if x)



def stage_summary(sp: StagePlan, store: RunStore) -> dict[str, float]:
    """The ``summary.*`` metrics of a stage parent run, from its finished runs' results."""
    out: dict[str, float] = {}
    done = [r for r in sp.runs if r.key and r.status == "done"]
    out["summary.runs"] = float(len(sp.runs))
    out["summary.runs_done"] = float(len(done))
    out["summary.runs_failed"] = float(sum(r.status == "failed" for r in sp.runs))
    t0, t1 = stage_window(sp, store)
    if t0 is not None and t1 is not None:
        out["summary.wall_s"] = float(t1 - t0)
    res = {r.key: (store.run(r.key).results() or {}) for r in done}

    def num(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(float(x))

    if sp.kind not in CONTROL_KINDS:
        if len(done) == 1:
            for k, v in res[done[0].key].items():
                if num(v):
                    out[f"summary.{k}"] = float(v)
        return out
    by_cond: dict[str, list[dict]] = {}
    for r in done:
        by_cond.setdefault(r.condition or "-", []).append(res[r.key])
    for cond, rows in by_cond.items():
        ev = [x["eval_return"] for x in rows if num(x.get("eval_return"))]
        if ev:
            out[f"summary.eval_return.{cond}"] = sum(ev) / len(ev)
        el = [x["eval_episode_length"] for x in rows if num(x.get("eval_episode_length"))]
        if el:
            out[f"summary.eval_episode_length.{cond}"] = sum(el) / len(el)
        ratios = [x["eval_return"] / x["zero_action_return"] for x in rows
                  if num(x.get("eval_return")) and num(x.get("zero_action_return")) and x["zero_action_return"] != 0]
        if ratios:
            out[f"summary.zero_torque_ratio.{cond}"] = sum(ratios) / len(ratios)
            out[f"summary.zero_torque_ratio_min.{cond}"] = min(ratios)
        bon = [abs(x["train_sdo_bonus_final"]) for x in rows if num(x.get("train_sdo_bonus_final"))]
        if bon and cond != "baseline":
            out[f"summary.sdo_bonus_final.{cond}"] = sum(bon) / len(bon)
    if sp.kind == "formal":
        arms: dict[str, dict[int, float]] = {}
        for r in done:
            v = res[r.key].get("eval_return")
            if num(v):
                arms.setdefault(r.condition, {})[r.seed] = float(v)
        seeds = sorted(set(arms.get("baseline", {})) & set(arms.get("sdo", {})))
        if seeds:
            d = [arms["sdo"][s] - arms["baseline"][s] for s in seeds]
            out["summary.paired.n"] = float(len(d))
            out["summary.paired.mean_diff"] = sum(d) / len(d)
            out["summary.paired.seeds_up"] = float(sum(x > 0 for x in d))
    return out


class Tracker:
    def __init__(self, uri: str, plan: Plan):
        self.uri = uri
        self.plan = plan
        self.store: RunStore = plan.store
        self.client = None
        self.exp_id: str | None = None
        self._parents: dict[str, str] = {}
        self._reconciled: set[str] = set()
        self.skipped: list[str] = []  # runs sync_plan left out, one line each

    # -- setup (before any worker starts: sqlite schema creation must not race)
    def start(self) -> "Tracker":
        logging.getLogger("mlflow").setLevel(logging.WARNING)
        logging.getLogger("alembic").setLevel(logging.WARNING)
        probe_server(self.uri)
        # a server that dies mid-run must cost seconds, not MLflow's ~250 s of retries; the first
        # failed sync stops syncing (the store has everything: `sdo-run sync` later)
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "15")
        from mlflow.tracking import MlflowClient  # local: MLflow costs seconds to import

        db = sqlite_path(self.uri)
        if db is not None:  # two drivers (two stores, one mlflow.db): one creates the schema at a time
            # the lock file lives in the temp dir (sqlite is one host), never beside the db in a checkout
            lock = Path(tempfile.gettempdir()) / f"sdo-mlflow-{hashlib.sha256(str(db).encode()).hexdigest()[:16]}.lock"
            with StoreLock(lock, what=f"MLflow database {db}").acquire(wait=True):
                self._open(MlflowClient)
        else:
            self._open(MlflowClient)
        return self

    def _open(self, MlflowClient) -> None:
        self.client = MlflowClient(tracking_uri=self.uri)
        exp = self.client.get_experiment_by_name(self.plan.study.name)
        if exp is None:
            # MLflow puts a sqlite store's artifacts in ./mlruns of the working directory, wherever the
            # database is; keep them beside the database instead (for the default ./mlflow.db that is
            # ./mlruns, as before). An existing experiment keeps the location it was created with.
            db = sqlite_path(self.uri)
            loc = (db.parent / "mlruns").as_uri() if db is not None else None
            try:
                self.exp_id = self.client.create_experiment(self.plan.study.name, artifact_location=loc)
            except Exception:  # noqa: BLE001 - created meanwhile by someone else
                exp = self.client.get_experiment_by_name(self.plan.study.name)
                if exp is None:
                    raise
                self.exp_id = exp.experiment_id
        else:
            if exp.lifecycle_stage == "deleted":
                self.client.restore_experiment(exp.experiment_id)
            self.exp_id = exp.experiment_id

    def _common_tags(self) -> dict[str, str]:
        return {
            "sdo.study": self.plan.study.name, "sdo.spec_hash": self.plan.study.spec_hash(),
            "sdo.code_version": self.plan.code_version[:16], "sdo.git_sha": git_sha() or "unknown",
        }

    def _search(self, tag: str, value: str) -> list:
        return self.client.search_runs([self.exp_id], filter_string=f"tags.`{tag}` = '{value}'", max_results=10)

    def parent(self, sp: StagePlan) -> str:
        if sp.name in self._parents:
            return self._parents[sp.name]
        found = self._search("sdo.stage_run", sp.name)
        if found:
            run_id = found[0].info.run_id
        else:
            t0, _ = stage_window(sp, self.store)
            run = self.client.create_run(self.exp_id, run_name=sp.name, start_time=int(t0 * 1000) if t0 else None,
                                         tags={**self._common_tags(), "sdo.stage": sp.name, "sdo.kind": sp.kind,
                                               "sdo.role": "stage", "sdo.stage_run": sp.name, "stage": sp.name,
                                               "kind": sp.kind})
            run_id = run.info.run_id
        tags = self.client.get_run(run_id).data.tags
        spec_hash = self.plan.study.spec_hash()
        if tags.get("sdo.spec_logged") != spec_hash:
            with tempfile.TemporaryDirectory() as d:
                p = Path(d) / "resolved_spec.json"
                p.write_text(json.dumps(self.plan.study.resolved(), indent=1))
                self.client.log_artifact(run_id, str(p))
            self.client.set_tag(run_id, "sdo.spec_hash", spec_hash)
            self.client.set_tag(run_id, "sdo.spec_logged", spec_hash)
        self._parents[sp.name] = run_id
        return run_id

    def finish_parent(self, sp: StagePlan) -> None:
        from mlflow.entities import Metric, RunTag  # local: MLflow costs seconds to import

        run_id = self.parent(sp)
        if sp.lock is not None:
            self.client.log_batch(run_id, tags=[RunTag(f"sdo.locked.{k}", str(v)) for k, v in sp.lock["locked"].items()])
        summary = stage_summary(sp, self.store)
        if summary:  # step 0, same values on a re-sync: the latest value is what the UI shows
            ts = int(time.time() * 1000)
            self.client.log_batch(run_id, metrics=[Metric(k, v, ts, 0) for k, v in sorted(summary.items())])
        status = {"done": "FINISHED", "frozen": "FINISHED", "failed": "FAILED"}.get(sp.status)
        if status:
            _, t1 = stage_window(sp, self.store)
            self.client.set_terminated(run_id, status, end_time=int(t1 * 1000) if t1 else None)

    # -- the study's outcome: headline and report
    def _has_runs(self, sp: StagePlan) -> bool:
        return sp.name in self._parents or any(r.key and self.store.run(r.key).exists() for r in sp.runs)

    def _report_parent(self) -> str | None:
        stages = [sp for sp in self.plan.stages.values() if self._has_runs(sp)]
        if not stages:
            return None
        formal = [sp for sp in stages if sp.kind == "formal"]
        return self.parent((formal or stages)[-1])

    def log_headline(self, headline) -> None:
        """The headline's lines about each stage as that stage parent's description; the whole
        headline on the report's parent run (description and ``headline.txt``)."""
        report_run = self._report_parent()
        for sp in self.plan.stages.values():
            if not self._has_runs(sp):  # no parent run for a stage that never ran
                continue
            lines = list(headline.per_stage.get(sp.name, []))
            run_id = self.parent(sp)
            if run_id == report_run:
                lines = headline.lines
            if lines:
                self.client.set_tag(run_id, "mlflow.note.content", "\n".join(lines))
        if report_run:
            self.client.log_text(report_run, headline.text(), "headline.txt")

    def log_report(self, report_dir: str | Path) -> None:
        """The built report (index.html, headline, tables, figures) under ``report/`` of the study."""
        run_id = self._report_parent()
        d = Path(report_dir)
        if run_id and d.is_dir():
            self.client.log_artifacts(run_id, str(d), artifact_path="report")
            self.client.set_tag(run_id, "sdo.report", str(d))

    # -- one run
    def _meta_path(self, key: str) -> Path:
        return self.store.run(key).path / "mlflow.json"

    def _all_meta(self, key: str) -> dict:
        try:
            return read_json_checked(self._meta_path(key), {}) or {}
        except StoreError:  # unreadable: the MLflow run is found again by its sdo.run_key tag
            return {}

    def _meta(self, key: str) -> dict:
        m = self._all_meta(key).get(self.uri, {})
        return m if isinstance(m, dict) else {}

    def _save_meta(self, key: str, m: dict) -> None:
        allm = self._all_meta(key)
        allm[self.uri] = m
        atomic_write_json(self._meta_path(key), allm)

    def run_id(self, key: str) -> str | None:
        return self._meta(key).get("run_id")

    def sync_run(self, r: PlannedRun) -> str | None:
        from mlflow.entities import Metric, Param, RunStatus, RunTag  # local: MLflow costs seconds to import

        rd = self.store.run(r.key)
        if not rd.exists():
            return None
        m = self._meta(r.key)
        if not m.get("run_id"):
            found = self._search("sdo.run_key", r.key)
            if found:
                m = {"run_id": found[0].info.run_id, "synced": {}, "pending": True}
            else:
                parent = self.parent(self.plan.stages[r.stage])
                tags = {**self._common_tags(), "sdo.stage": r.stage, "sdo.kind": r.kind, "sdo.condition": r.condition,
                        "sdo.seed": str(r.seed), "sdo.run_key": r.key, "sdo.role": "run", "mlflow.parentRunId": parent,
                        "stage": r.stage, "kind": r.kind, "condition": r.condition or "-", "seed": str(r.seed)}
                if r.kind in CONTROL_KINDS:  # the physics implementation the run's env steps with
                    tags["backend"] = str(((r.config or {}).get("env") or {}).get("backend") or "jax")
                if r.round is not None:
                    tags["sdo.round"] = str(r.round)
                st0 = rd.status() or {}
                t_start = st0.get("started", st0.get("created"))
                run = self.client.create_run(self.exp_id, run_name=run_name(r), tags=tags,
                                             start_time=int(t_start * 1000) if isinstance(t_start, (int, float)) else None)
                m = {"run_id": run.info.run_id, "synced": {}, "pending": False}
            self._save_meta(r.key, m)
        run_id = m["run_id"]
        if m.get("pending") and r.key not in self._reconciled:
            synced = {}
            for k in {k for rec in rd.read_metrics() for k in rec if k != "step"}:
                hist = self.client.get_metric_history(run_id, k)
                if hist:
                    synced[k] = max(h.step for h in hist)
            m["synced"], m["pending"] = synced, False
            self._save_meta(r.key, m)
        self._reconciled.add(r.key)
        if not m.get("params"):
            cfg = rd.config() or {}
            params = flatten(cfg.get("config", r.config))
            params.update({f"sweep.{k}": json.dumps(v) for k, v in (cfg.get("params") or r.params).items()})
            params.update({"seed": str(r.seed), "condition": r.condition, "kind": r.kind})
            items = [Param(k, v) for k, v in sorted(params.items())]
            for i in range(0, len(items), 100):
                self.client.log_batch(run_id, params=items[i:i + 100])
            m["params"] = True
            self._save_meta(r.key, m)
        # metrics: only what is past the synced step of each metric
        synced = dict(m.get("synced", {}))
        ts = int(time.time() * 1000)
        batch: list[Metric] = []
        for rec in rd.read_metrics():
            step = int(rec["step"])
            for k, v in rec.items():
                if k != "step" and step > synced.get(k, -1):
                    batch.append(Metric(k, float(v), ts, step))
        if batch:
            m["pending"] = True
            self._save_meta(r.key, m)
            for i in range(0, len(batch), 1000):
                self.client.log_batch(run_id, metrics=batch[i:i + 1000])
            for mt in batch:
                synced[mt.key] = max(synced.get(mt.key, -1), mt.step)
            m["synced"], m["pending"] = synced, False
            self._save_meta(r.key, m)
        # end state
        st = rd.status()
        state = st.get("status")
        if state != m.get("state") or state == "running":
            if state == "done":
                logged = set(m.get("artifacts", []))
                files = [rd.path / "results.json", rd.path / "config.json"]
                files += [rd.artifacts_dir / n for n, a in rd.artifacts().items() if a.get("log")]
                for f in files:
                    if f.name not in logged and f.is_file():
                        self.client.log_artifact(run_id, str(f))
                        logged.add(f.name)
                m["artifacts"] = sorted(logged)
                res = rd.results() or {}
                scalars = [Metric(f"result.{k}", float(v), ts, 0) for k, v in res.items()
                           if isinstance(v, (int, float)) and not isinstance(v, bool)]
                if scalars and "result" not in m:
                    self.client.log_batch(run_id, metrics=scalars)
                    m["result"] = True
                done_tags = [RunTag("sdo.status", "done"), RunTag("sdo.attempts", str(st.get("attempts", 1)))]
                if res.get("device"):
                    done_tags.append(RunTag("device", str(res["device"])))
                self.client.log_batch(run_id, tags=done_tags)
                fin = st.get("finished")
                self.client.set_terminated(run_id, RunStatus.to_string(RunStatus.FINISHED),
                                           end_time=int(fin * 1000) if isinstance(fin, (int, float)) else None)
            elif state == "failed":
                self.client.log_batch(run_id, tags=[RunTag("sdo.status", "failed"),
                                                    RunTag("sdo.failure_reason", str(st.get("reason", ""))[:5000])])
                fin = st.get("finished")
                self.client.set_terminated(run_id, "FAILED", end_time=int(fin * 1000) if isinstance(fin, (int, float)) else None)
            elif state == "partial":
                self.client.set_tag(run_id, "sdo.status", "partial")
                self.client.set_terminated(run_id, "KILLED")
            elif state == "running":
                if m.get("state") != "running":
                    self.client.update_run(run_id, status="RUNNING")
                    self.client.set_tag(run_id, "sdo.status", "running")
            m["state"] = state
            self._save_meta(r.key, m)
        return run_id

    def sync_plan(self, plan: Plan) -> int:
        """Sync every run of the plan that has a run dir; returns how many."""
        self.plan = plan
        n = 0
        for sp in plan.stages.values():
            for r in sp.runs:
                if r.key and self.store.run(r.key).exists():
                    if r.redo:  # corrupt or stale: synced once it is redone
                        self.skipped.append(f"{r.key}: {r.note}")
                        continue
                    try:
                        self.sync_run(r)
                    except StoreError as e:  # an unreadable run file: named, the others still synced
                        self.skipped.append(str(e))
                        continue
                    n += 1
            if sp.status in ("done", "frozen", "failed") and any(
                    r.key and self.store.run(r.key).exists() for r in sp.runs):
                self.finish_parent(sp)
        return n
