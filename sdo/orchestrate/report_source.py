"""Read a study's results out of the run store into ``analysis.report.StudyTables``, and build its report.

``sdo-report SPEC`` plans the study (no execution) to learn which run key belongs to which
stage / condition / seed, then reads each run's ``results.json``, ``metrics.jsonl`` and artifacts.
``sdo-report --experiment NAME`` asks MLflow which run keys belong to the experiment and reads the
same store. Nothing here imports JAX.
"""
from __future__ import annotations

import importlib.metadata as md
import json
import os
import platform
from pathlib import Path
from typing import Any, Sequence

import pandas as pd

from analysis.report import NothingToReport, ReportResult, StudyTables, build_report

from sdo.study import CONTROL_KINDS, SWEPT, resolve_sdo

from .plan import code_version as _code_version
from .plan import git_sha, make_plan
from .spec import SpecError, load_study
from .store import RunStore
from .tracking import stage_window

PACKAGES = ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx", "numpy", "scipy", "pandas",
            "matplotlib", "mlflow", "ray", "pydantic")


def _versions() -> dict[str, str | None]:
    out = {}
    for p in PACKAGES:
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            out[p] = None
    return out


# each final training metric of results.json, and the logged metric it is the last update's value of
FINAL_METRICS = {"train_mimic_return_final": "train/mimic_return", "train_sdo_bonus_final": "train/sdo_bonus"}


def _run_rows(plan, store: RunStore) -> tuple[list[dict], list[dict], dict]:
    rows, curves, extra = [], [], {"devices": set(), "calibration": None, "stages": {}}
    for sp in plan.stages.values():
        for r in sp.runs:
            if sp.kind == "calibration" and r.key and store.run(r.key).state() == "done":
                extra["calibration"] = store.run(r.key)
            if sp.kind not in CONTROL_KINDS:
                continue
            row: dict[str, Any] = {"stage": r.stage, "kind": r.kind, "condition": r.condition, "seed": r.seed,
                                   "run_key": r.key, "status": r.status, "round": r.round}
            sdo = resolve_sdo((r.config or {}).get("sdo", {}), r.condition, cell=r.params)
            row.update({k: sdo.get(k) for k in SWEPT})
            row["ungated"] = bool(sdo.get("ungated", False))
            res = store.run(r.key).results() if r.key else None
            logged = store.run(r.key).read_metrics() if r.key else []
            if res:
                for k in ("total_timesteps", "eval_return", "eval_episode_length", "eval_episodes",
                          "zero_action_return", "zero_action_episode_length",
                          "train_mimic_return_final", "train_sdo_bonus_final", "wall_s", "sps", "device",
                          "wall_s_total", "attempts"):
                    if k in res:
                        row[k] = res[k]
                # every device the run's processes ran on (results since 2026-12-24; before, the last only)
                ran_on = [str(d) for d in (res.get("devices") or ([res["device"]] if res.get("device") else []))]
                if ran_on:
                    row["devices"] = " + ".join(ran_on)
                # a run resumed at its last update trains nothing in its last process, whose results then
                # hold no final training metric (2026-12-24: 8 of 24 powered_std05 sdo runs): the last
                # logged update is that metric, as it is for every run trained in one go
                if logged and res.get("updates") is not None:
                    last = max(logged, key=lambda m: m.get("step", -1))
                    if last.get("step") == res["updates"]:
                        for k, name in FINAL_METRICS.items():
                            if row.get(k) is None and isinstance(last.get(name), (int, float)):
                                row[k] = float(last[name])
                extra["devices"].update(ran_on)
                if store.run(r.key).state() == "done":  # what ran where, per stage (the report's provenance)
                    stored = (store.run(r.key).config() or {}).get("config") or r.config or {}
                    env = stored.get("env") or {}
                    st = extra["stages"].setdefault(r.stage, {
                        "kind": r.kind, "backend": res.get("backend", env.get("backend")),
                        "solver_iterations": env.get("solver_iterations"), "ls_iterations": env.get("ls_iterations"),
                        "devices": set(), "total_timesteps": set(), "runs_done": 0})
                    st["runs_done"] += 1
                    st["devices"].update(ran_on)
                    if res.get("total_timesteps") is not None:
                        st["total_timesteps"].add(int(res["total_timesteps"]))
            rows.append(row)
            if r.key:
                for m in logged:
                    x = m.get("train/env_steps", m.get("step"))  # against environment steps where known
                    for name, v in m.items():
                        if name.startswith("train/") and name not in ("train/env_steps", "train/update") \
                                and isinstance(v, (int, float)):
                            curves.append({"run_key": r.key, "stage": r.stage, "condition": r.condition,
                                           "seed": r.seed, "step": x, "metric": name, "value": float(v)})
    return rows, curves, extra


def _settings(plan, store: RunStore | None = None) -> dict | None:
    for sp in plan.stages.values():
        if sp.kind == "formal" and sp.runs:
            cfg = next((r.config for r in sp.runs if r.config), None)
            if not cfg:
                continue
            sdo = dict(cfg.get("sdo", {}))
            if sp.runs and sp.runs[-1].params:
                sdo.update({k: v for k, v in sp.runs[-1].params.items() if k in SWEPT})
            for r in sp.runs:
                if r.condition == "sdo" and r.config:
                    sdo.update({k: r.config.get("sdo", {}).get(k) for k in SWEPT})
                    break
            env = dict(cfg.get("env", {}))
            if not env.get("references") and store is not None:  # empty = the data roles: say which ran
                for r in sp.runs:
                    res = store.run(r.key).results() if r.key else None
                    if res and res.get("references"):
                        env["references"] = list(res["references"])
                        break
            return {"ppo": cfg.get("ppo", {}), "sdo": sdo, "env": env, "eval": cfg.get("eval", {})}
    return None


def _logged_steps(sp, store: RunStore) -> tuple[float, float]:
    """(env-steps logged, env-steps planned) over a stage's unfinished runs, from each run's
    ``progress.json``: how far their training got, also where its checkpoints are not in this store
    (a GPU study keeps them elsewhere between working days, and such a run plans as ``todo``)."""
    done = total = 0.0
    for r in sp.runs:
        if r.status == "done":
            continue
        try:
            pr = (store.run(r.key).progress() if r.key else None) or {}
        except Exception:  # noqa: BLE001 - an unreadable progress file counts as no progress
            pr = {}
        d, t = pr.get("done"), pr.get("total")
        if (pr.get("info") or {}).get("unit") == "env-steps" and isinstance(d, (int, float)) \
                and isinstance(t, (int, float)) and t > 0:
            done, total = done + min(float(d), float(t)), total + float(t)
            continue
        # no progress logged: nothing done of its planned env-steps (from its config, where it has one)
        planned = ((getattr(r, "config", None) or {}).get("ppo") or {}).get("total_timesteps")
        if isinstance(planned, (int, float)) and planned > 0:
            total += float(planned)
    if done == 0:
        return 0.0, 0.0  # nothing logged: the stage's line says nothing of progress
    return done, total


def stage_rows(plan, store: RunStore) -> list[dict]:
    """One row per stage: what finished, the locked values, the stage's wall time (from the first
    run's start to the last run's end, as the store recorded them; a resumed run's recorded start is its
    last process's, so ``resumed`` counts the runs for which the window misses earlier processes) and, for its unfinished runs, the
    env-steps their training logged against those planned (``logged_steps`` / ``planned_steps``)."""
    out = []
    for sp in plan.stages.values():
        c: dict[str, int] = {}
        resumed = 0  # runs whose recorded start is that of a later process (a resume), not their first
        for r in sp.runs:
            c[r.status] = c.get(r.status, 0) + 1
            st = (store.run(r.key).status() or {}) if r.key else {}
            if st.get("resumed_from") is not None or int(st.get("attempts", 1) or 1) > 1:
                resumed += 1
        logged, planned = _logged_steps(sp, store)
        t0, t1 = stage_window(sp, store)
        locked = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in sorted((sp.lock or {}).get("locked", {}).items()))
        out.append({"stage": sp.name, "kind": sp.kind, "status": sp.status, "runs": len(sp.runs),
                    "done": c.get("done", 0), "failed": c.get("failed", 0), "locked": locked,
                    "wall_s": round(t1 - t0, 1) if t0 is not None and t1 is not None else None,
                    "resumed": resumed,
                    "logged_steps": logged if planned else None, "planned_steps": planned if planned else None})
    return out


def _lock(plan) -> dict | None:
    for sp in plan.stages.values():
        if sp.kind == "validation" and sp.lock:
            return dict(sp.lock.get("locked", {}))
    return None


def _n_done(plan) -> int:
    return sum(1 for r in plan.runs if r.status == "done")


def _plan_for_store(study, rs: RunStore):
    """The plan under the current code version; if the store holds this study's runs under another
    code version (the code changed after they ran) and that plan finds more finished runs, report
    those runs, and say so in the provenance (``code_version`` is then the runs')."""
    plan = make_plan(study, rs)
    seen: dict[str, float] = {}
    for k in rs.keys():
        cfg = rs.run(k).config() or {}
        if cfg.get("study") == study.name and cfg.get("code_version"):
            p = rs.run(k).path / "config.json"
            seen[cfg["code_version"]] = max(seen.get(cfg["code_version"], 0.0), p.stat().st_mtime)
    best = plan
    for cv in sorted(seen, key=seen.get, reverse=True):
        if cv == plan.code_version:
            continue
        alt = make_plan(study, rs, code_version_override=cv)
        if _n_done(alt) > _n_done(best):
            best = alt
    return best


def collect_study(spec_path: str | None = None, store: str | None = None, experiment: str | None = None,
                  overrides=()):
    """Return ``(StudyTables, study_name, provenance)`` for a spec (or an MLflow experiment)."""
    rs = RunStore(store or "runs")
    if spec_path is None:
        return _collect_experiment(experiment, rs)
    try:
        study = load_study(spec_path, list(overrides))
    except SpecError as e:  # one line, exit 2 in the CLI (no traceback)
        raise ValueError(str(e)) from None
    plan = _plan_for_store(study, rs)
    if not any(r.key and rs.run(r.key).exists() for r in plan.runs):
        sets = "".join(f" --set {o}" for o in overrides)
        store_arg = "" if store in (None, "runs") else f" --store {store}"
        raise NothingToReport(f"{spec_path}: the store {rs.root}/ holds no run of study '{study.name}' with these "
                              f"settings; run `sdo-run {spec_path}{store_arg}{sets}` first")
    rows, curves, extra = _run_rows(plan, rs)
    cal_tables: dict = {}
    cal = extra["calibration"]
    if cal is not None:  # the calibration stage's tables (issue 18 added the last three and the warnings)
        for name in ("spearman", "roles", "spearman_within", "forecast_baselines", "prior_sanity"):
            p = cal.artifacts_dir / f"{name}.csv"
            if p.is_file():
                cal_tables[name] = pd.read_csv(p)
        res = cal.path / "results.json"
        if res.is_file():
            cal_tables["prior_warnings"] = list(json.loads(res.read_text()).get("prior_warnings") or [])
    tables = StudyTables(
        runs=pd.DataFrame(rows) if rows else None,
        curves=pd.DataFrame(curves) if curves else None,
        spearman=cal_tables.get("spearman"), lock=_lock(plan), roles=cal_tables.get("roles"),
        settings=_settings(plan, rs), spearman_within=cal_tables.get("spearman_within"),
        forecast=cal_tables.get("forecast_baselines"), prior_sanity=cal_tables.get("prior_sanity"),
        prior_warnings=cal_tables.get("prior_warnings"), stages=pd.DataFrame(stage_rows(plan, rs)))
    provenance = {
        "study": study.name, "spec": str(spec_path), "spec_hash": study.spec_hash(),
        "code_version": plan.code_version, "git_sha": git_sha(), "packages": _versions(),
        "python": platform.python_version(), "host": platform.node(),
        "devices": sorted(extra["devices"]) or ["unknown"], "store": str(rs.root),
        "runs": {k: v for k, v in plan.counts().items()},
        # per control stage with finished runs: the physics backend, its solver iterations, the devices
        # its runs' results name and their env-steps
        "stages": {name: {**st, "devices": sorted(st["devices"]), "total_timesteps": sorted(st["total_timesteps"])}
                   for name, st in extra["stages"].items()},
    }
    return tables, study.name, provenance


def _collect_experiment(experiment: str, rs: RunStore):
    """Read the run keys an MLflow experiment holds, then the same store."""
    import mlflow  # noqa: PLC0415 (MLflow's import costs seconds; only --experiment reads it)
    from mlflow.tracking import MlflowClient  # noqa: PLC0415

    client = MlflowClient()
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ValueError(f"no MLflow experiment named {experiment!r} at {mlflow.get_tracking_uri()}")
    runs = client.search_runs([exp.experiment_id], filter_string="tags.`sdo.role` = 'run'", max_results=50000)
    rows, curves = [], []
    for run in runs:
        t = run.data.tags
        if t.get("sdo.kind") not in CONTROL_KINDS:
            continue
        key = t.get("sdo.run_key")
        res = rs.run(key).results() or {}
        row = {"stage": t.get("sdo.stage"), "kind": t.get("sdo.kind"), "condition": t.get("sdo.condition"),
               "seed": int(t.get("sdo.seed", -1)), "run_key": key, "status": t.get("sdo.status", "unknown")}
        for k in ("total_timesteps", "eval_return", "eval_episode_length"):
            row[k] = res.get(k, run.data.metrics.get(k))
        cfg = rs.run(key).config() or {}
        for k in SWEPT:
            row[k] = (cfg.get("sdo") or {}).get(k)
        rows.append(row)
    tables = StudyTables(runs=pd.DataFrame(rows) if rows else None, curves=pd.DataFrame(curves) if curves else None)
    return tables, experiment, {"experiment": experiment, "tracking_uri": mlflow.get_tracking_uri(),
                                "code_version": _code_version(), "packages": _versions()}


def build_report_from_spec(spec_path: str | os.PathLike | None, out_dir: str | os.PathLike | None = None,
                           store: str | os.PathLike | None = None, *, experiment: str | None = None,
                           overrides: Sequence[str] = (), **kwargs: Any) -> ReportResult:
    """The report of a study spec (or an MLflow experiment) from the run store: :func:`collect_study`'s
    tables into ``analysis.report.build_report``. ``overrides`` are the ``--set PATH=VALUE`` strings
    the runs were planned with; ``out_dir`` defaults to ``reports/<study>``."""
    tables, study, prov = collect_study(spec_path=None if spec_path is None else str(spec_path),
                                        store=None if store is None else str(store), experiment=experiment,
                                        overrides=list(overrides))
    out = Path(out_dir) if out_dir is not None else Path("reports") / str(study)
    return build_report(tables, out, study=str(study), provenance=prov, **kwargs)
