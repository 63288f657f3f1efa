"""Study report: results tables in, ``reports/<study>/`` out (figures, tables, paired stats, index.html).

The engine fills :class:`StudyTables` from the run store / MLflow
(``sdo.orchestrate.report_source.build_report_from_spec``); :func:`build_report` needs nothing but pandas
DataFrames, so it also runs on CSV files (:meth:`StudyTables.from_dir`). This package never imports the
engine or JAX.  Anything missing — no runs, half-finished runs, a stage not
run yet, no Spearman table — is listed in ``ReportResult.missing`` and on the index page, and the rest is
built.

The stage named ``formal`` (the paper's study) gives ``paired.json``, Fig. 6 and ``table5_*``; every
further stage of kind ``formal`` (e.g. a powered study at a smaller budget) gets a section of its own:
``paired_<stage>.json``, ``table5_<stage>_<metric>`` and a power table ``table_power_<stage>``. Stages
are never pooled; formal-kind stages that trained the same env-steps a run are set side by side in
``table_stage_contrasts`` (their paired effects compared, not merged).

Staleness: ``manifest.json`` records, for every figure and table, the sha256 of its input data and the
code version (hash of this package's source + matplotlib version).  An artifact whose inputs and code are
unchanged and whose files exist is not rebuilt; one whose inputs changed is rebuilt.
"""
from __future__ import annotations

import dataclasses
import hashlib
import html
import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import matplotlib
import pandas as pd

from analysis import figures as F
from analysis import tables as T
from analysis.headline import PAPER, build_headline, formal_stages, headline_html, stage_progress
from analysis.replication import paired_spread, stage_contrasts
from analysis.validation import cells_frame, sweep_summary
from analysis.stats import bootstrap_warning, compare_family, min_detectable_dz, n_required, paired_t_power
from sdo.study import CONDITIONS

__all__ = [
    "StudyTables",
    "ReportResult",
    "NothingToReport",
    "build_report",
    "code_version",
    "COMPLETE_STATUSES",
]

COMPLETE_STATUSES = frozenset({"done"})  # the engine's one finished status (sdo.orchestrate.store)
RUN_COLUMNS = ["stage", "kind", "condition", "seed", "run_key", "status", "total_timesteps", "eval_return",
               "eval_episode_length", *F.SWEEP_PARAMS]
FAMILY = {"return": "eval_return", "episode_length": "eval_episode_length"}
PRIMARY = "return"  # the primary endpoint of a formal-kind stage (its power analysis is of this one)
POWER = 0.8  # the power the power tables are read at


class NothingToReport(LookupError):
    """The store holds no run of the study asked for (the message says what to run)."""


# ----------------------------------------------------------------------------------------- inputs
@dataclass
class StudyTables:
    """What a report is built from (any of it may be missing).

    runs:     one row per run: stage, kind, condition, seed, run_key, status, total_timesteps,
              eval_return, eval_episode_length, plus swept params beta, lambda_ref, tau_energy, tau_distance
    curves:   long table run_key, stage, condition, seed, step, metric, value
    spearman: horizon, energy (E_SDO | E_lat | E_ref), rho, ci_low, ci_high, n
    lock:     the locked parameter values {beta, lambda_ref, tau_energy, tau_distance} or None
    roles:    role, clips, windows (Table 3)
    settings: {"ppo": {...}, "sdo": {...}} as run (Table 4)
    spearman_within: clip, horizon, energy, rho, ci_low, ci_high, n (Fig. 4's within-clip panel)
    forecast: model, split, horizon, forecast, mse (forecast baselines, issue 18)
    prior_sanity: model, reference, role, tau_distance, median_d_prior, median_d_hold_last,
              mean_agreement_perfect_tracker
    prior_warnings: one line per prior that fails the sanity goal
    """

    runs: pd.DataFrame | None = None
    curves: pd.DataFrame | None = None
    spearman: pd.DataFrame | None = None
    lock: dict | None = None
    roles: pd.DataFrame | None = None
    settings: dict | None = None
    spearman_within: pd.DataFrame | None = None
    forecast: pd.DataFrame | None = None
    prior_sanity: pd.DataFrame | None = None
    prior_warnings: list | None = None
    # one row per stage of the plan: stage, kind, status, runs, done, failed, locked, wall_s (the headline)
    stages: pd.DataFrame | None = None

    @classmethod
    def from_dir(cls, path: str | os.PathLike) -> "StudyTables":
        """Read ``runs.csv, curves.csv, spearman.csv, roles.csv, stages.csv, lock.json, settings.json`` (each
        optional)."""
        p = Path(path)
        if not p.is_dir():
            raise FileNotFoundError(f"{p}: not a directory")

        def csv(name):
            f = p / name
            if not f.exists():
                return None
            try:
                return pd.read_csv(f)
            except pd.errors.EmptyDataError:
                return pd.DataFrame()
            except Exception as e:  # noqa: BLE001 - one-line message for the CLI
                raise ValueError(f"{f}: cannot read CSV: {e}") from None

        def js(name):
            f = p / name
            if not f.exists():
                return None
            try:
                return json.loads(f.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{f}: invalid JSON: {e}") from None

        return cls(runs=csv("runs.csv"), curves=csv("curves.csv"), spearman=csv("spearman.csv"),
                   lock=js("lock.json"), roles=csv("roles.csv"), settings=js("settings.json"),
                   spearman_within=csv("spearman_within.csv"), forecast=csv("forecast_baselines.csv"),
                   prior_sanity=csv("prior_sanity.csv"), prior_warnings=js("prior_warnings.json"),
                   stages=csv("stages.csv"))


@dataclass(frozen=True)
class ReportResult:
    out_dir: Path
    index_html: Path
    built: list[str]
    skipped: list[str]
    missing: list[str]
    files: dict[str, list[str]]
    paired: dict | None = None
    headline: Any = None  # analysis.headline.Headline
    # per further formal-kind stage (not the one named formal): its paired_<stage>.json
    paired_stages: dict[str, dict] = field(default_factory=dict)
    # set when the new build was put aside because it lacks what the report it would replace has
    kept_previous: Path | None = None
    # what the previous report had and this build lacks: "formal" (paired.json), paired_<stage>.json names
    lost_comparisons: tuple[str, ...] = ()


# ------------------------------------------------------------------------------------------ hashing
def _pkg_source_hash() -> str:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in ("figures.py", "tables.py", "report.py", "stats.py"):
        h.update((here / name).read_bytes())
    h.update(matplotlib.__version__.encode())
    return h.hexdigest()


def code_version() -> str:
    """Version of the code that draws the artifacts (changes when the analysis source changes)."""
    return "analysis-" + _pkg_source_hash()[:16]


_SORT_KEYS = ["stage", "kind", "condition", "seed", "run_key", "energy", "horizon", "metric", "step", "role"]


def canonical_order(df: pd.DataFrame) -> pd.DataFrame:
    """Rows in a canonical order (key columns first, then every other column), so the run store's row
    order changes neither input hashes nor drawings."""
    keys = [k for k in _SORT_KEYS if k in df.columns] + [c for c in df.columns if c not in _SORT_KEYS]
    if not keys or df.empty:
        return df.reset_index(drop=True)

    def key(s: pd.Series) -> pd.Series:
        num = pd.to_numeric(s, errors="coerce")
        if num.notna().sum() == s.notna().sum():
            return num
        return s.astype(str)

    return df.sort_values(keys, kind="stable", key=key, na_position="last").reset_index(drop=True)


def _canon(obj: Any) -> Any:
    if isinstance(obj, pd.DataFrame):
        df = canonical_order(obj)
        return {"__df__": df.to_csv(index=False, float_format="%.17g")}
    if isinstance(obj, Mapping):
        return {str(k): _canon(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canon(v) for v in obj]
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if isinstance(obj, float) and math.isnan(obj):
        return "NaN"
    return obj


def inputs_hash(*objs: Any) -> str:
    """sha256 of a canonical serialisation of DataFrames / dicts / scalars."""
    blob = json.dumps(_canon(list(objs)), sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)


def _dump_json(obj: Any) -> str:
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, np.generic):
            return clean(x.item())
        return x

    return json.dumps(clean(obj), indent=2, default=_json_default, allow_nan=False) + "\n"


# ------------------------------------------------------------------------------------- run selection
def _normalise_runs(runs: pd.DataFrame | None) -> pd.DataFrame:
    if runs is None:
        runs = pd.DataFrame()
    runs = runs.copy()
    for c in RUN_COLUMNS:
        if c not in runs.columns:
            runs[c] = np.nan
    for c in ("eval_return", "eval_episode_length", "total_timesteps", *F.SWEEP_PARAMS):
        runs[c] = pd.to_numeric(runs[c], errors="coerce")
    runs["kind"] = runs["kind"].where(runs["kind"].notna(), runs["stage"])
    extra = [c for c in runs.columns if c not in RUN_COLUMNS]
    return runs[RUN_COLUMNS + extra]


def _is_complete(runs: pd.DataFrame) -> pd.Series:
    status = runs["status"]
    done = status.astype(str).str.lower().isin(COMPLETE_STATUSES)
    return (done | status.isna()) & runs["eval_return"].notna()


def _stage_rows(runs: pd.DataFrame, kind: str) -> pd.DataFrame:
    k = runs["kind"].astype(str)
    s = runs["stage"].astype(str)
    return runs[(k == kind) | (s == kind) | s.str.startswith(kind)]


def _run_name(r: pd.Series) -> str:
    seed = r["seed"]
    seed = int(seed) if isinstance(seed, (int, float, np.number)) and pd.notna(seed) and float(seed).is_integer() else seed
    return f"{r['stage']}/{r['condition']}/seed={seed}"


def _slug(stage: Any) -> str:
    """A stage name as it appears in file and artifact names."""
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in str(stage))


def _check_stage(runs: pd.DataFrame, kind: str, missing: list[str]) -> pd.DataFrame:
    """Complete runs of ``kind``; records what is missing (no runs, unfinished runs, no eval)."""
    return _check_rows(_stage_rows(runs, kind), kind, missing)


def _check_rows(rows: pd.DataFrame, kind: str, missing: list[str]) -> pd.DataFrame:
    """The complete runs among ``rows`` (the runs of stage ``kind``); records what is missing."""
    if rows.empty:
        missing.append(f"{kind} stage: no runs recorded")
        return rows
    ok = _is_complete(rows)
    bad = rows[~ok]
    if len(bad):
        desc = []
        for _, r in bad.head(8).iterrows():
            st = r["status"] if pd.notna(r["status"]) else "no status"
            if str(st).lower() in COMPLETE_STATUSES:
                st = f"{st}, no eval_return"
            desc.append(f"{_run_name(r)} ({st})")
        more = f", ... (+{len(bad) - 8})" if len(bad) > 8 else ""
        # several stages of this kind (validation_live and validation): say whose runs these are
        names = list(dict.fromkeys(rows["stage"].astype(str))) if "stage" in rows.columns else []
        what = f"{kind} stages ({', '.join(names)})" if len(names) > 1 else f"{kind} stage"
        missing.append(f"{what}: {len(bad)} of {len(rows)} runs not finished: " + ", ".join(desc) + more)
    done = rows[ok]
    if done.empty:
        missing.append(f"{kind} stage: no finished runs")
    return done


def _coerce_seed(df: pd.DataFrame) -> pd.DataFrame:
    df = df.copy()
    s = pd.to_numeric(df["seed"], errors="coerce")
    if s.notna().all() and (s % 1 == 0).all():
        df["seed"] = s.astype(int)
    return df


# ----------------------------------------------------------------------------------------- artifacts
@dataclass
class _Artifact:
    name: str
    title: str
    kind: str  # "figure" | "table"
    inputs: tuple
    build: Callable[[Path], list[Path]]
    caption: str = ""
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)


def _figure_artifact(name, title, caption, inputs, make) -> _Artifact:
    def build(out: Path) -> list[Path]:
        fig = make()
        return F.save_figure(fig, out / "figures" / name)

    return _Artifact(name, title, "figure", inputs, build, caption)


def _table_artifact(name, title, caption, df: pd.DataFrame, floatfmt=None) -> _Artifact:
    def build(out: Path) -> list[Path]:
        return T.write_table(df, out / "tables" / name, floatfmt)

    return _Artifact(name, title, "table", (df,), build, caption, {name: df})


def _stale_output(out: Path, name: str) -> Path | None:
    """``out / name`` when it lies inside ``out`` (a manifest never makes the report delete elsewhere)."""
    try:
        root = out.resolve()
        p = (out / str(name)).resolve()
    except (OSError, ValueError):
        return None
    return out / str(name) if p != root and root in p.parents else None


def _load_manifest(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        m = json.loads(path.read_text())
        return m if isinstance(m, dict) else {}
    except (json.JSONDecodeError, OSError):
        return {}


# ---------------------------------------------------------------------------------------- builder
def build_report(tables: StudyTables, out_dir: str | os.PathLike, *, study: str,
                 provenance: Mapping[str, Any] | None = None, n_boot: int = 10_000, seed: int = 0,
                 alpha: float = 0.05, force: bool = False, formal_stage: str = "formal") -> ReportResult:
    """Write the study report into ``out_dir`` and return what was built, skipped and missing.

    ``formal_stage`` is the formal-kind stage the report presents as the formal study (``paired.json``,
    Fig. 6, Table 5; default the stage named ``formal``); every other formal-kind stage, the one named
    ``formal`` included, gets a section of its own. A name that is no formal-kind stage of the tables
    raises ValueError.

    The report is built in a hidden sibling folder (``.<name>.building-<pid>``, seeded with a copy of
    the current report so that up-to-date figures are not redrawn) and moved into place only when the
    build finished. A build that lacks a paired comparison the current report has (the formal one or
    that of a further formal-kind stage: a failed or half-run variant) does not replace it: it goes to
    ``<name>.incomplete/``, and ``kept_previous`` and ``lost_comparisons`` say so. A failed build leaves the current report as it was."""
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.building-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    if out.is_dir():
        shutil.copytree(out, staging, symlinks=True)
    else:
        staging.mkdir()
    try:
        res = _build_into(tables, staging, study=study, provenance=provenance, n_boot=n_boot, seed=seed,
                          alpha=alpha, force=force, formal_stage=formal_stage)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    target, kept = out, None
    have = {"formal"} if (res.paired or {}).get("available") else set()
    have |= {f"paired_{_slug(st)}.json" for st, p in res.paired_stages.items() if (p or {}).get("available")}
    lost = tuple(sorted(_paired_available(out) - have)) if out.is_dir() else ()
    if lost:
        target, kept = out.with_name(out.name + ".incomplete"), out
    _swap_in(staging, target)
    return dataclasses.replace(res, out_dir=target, index_html=target / "index.html", kept_previous=kept,
                               lost_comparisons=lost)


def _paired_available(report_dir: Path) -> set[str]:
    """The paired comparisons a built report holds: ``formal`` for an available ``paired.json``, and the
    file name of each available ``paired_<stage>.json`` (the further formal-kind stages)."""
    def available(f: Path) -> bool:
        try:
            return bool(json.loads(f.read_text()).get("available"))
        except (OSError, ValueError, AttributeError):
            return False
    got = {"formal"} if available(report_dir / "paired.json") else set()
    return got | {f.name for f in report_dir.glob("paired_*.json") if available(f)}


def _swap_in(src: Path, dst: Path) -> None:
    """Put the finished folder ``src`` at ``dst`` (two renames; the old one is removed afterwards)."""
    old = None
    if dst.exists():
        old = dst.parent / f".{dst.name}.old-{os.getpid()}"
        if old.exists():
            shutil.rmtree(old)
        os.rename(dst, old)
    os.rename(src, dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _build_into(tables: StudyTables, out: Path, *, study: str, provenance: Mapping[str, Any] | None,
                n_boot: int, seed: int, alpha: float, force: bool, formal_stage: str = "formal") -> ReportResult:
    out.mkdir(parents=True, exist_ok=True)
    missing: list[str] = []
    provenance = dict(provenance or {})
    if formal_stage != "formal":
        known = formal_stages(tables.runs, tables.stages)
        if formal_stage not in known:
            raise ValueError(f"--formal {formal_stage}: not a formal-kind stage of this study "
                             f"(formal-kind stages: {', '.join(known) or 'none'})")
        provenance["formal_stage"] = formal_stage
    runs = _normalise_runs(tables.runs)
    if tables.runs is None or len(tables.runs) == 0:
        missing.append("runs: the store has no runs")
    T.atomic_write_text(out / "runs.csv", runs.to_csv(index=False))
    T.atomic_write_text(out / "provenance.json", _dump_json(provenance))
    curves = _curves(tables, missing)

    # in this order on the page (and in ``missing``)
    artifacts: list[_Artifact] = []
    artifacts += _fig3_validation(tables, runs, missing)
    artifacts += _table_validation_cells(runs)
    artifacts += _fig4_spearman(tables, missing)
    artifacts += _table_forecast_baselines(tables, missing)
    artifacts += _table_prior_sanity(tables, missing)
    artifacts += _fig5_diagnostic(runs, curves, missing, tables.stages)
    # the formal study (the stage named formal, or formal_stage), then every further formal-kind stage on
    # its own (never pooled with it)
    others = [s_ for s_ in formal_stages(runs, tables.stages) if s_ != formal_stage]
    if formal_stage == "formal":
        formal_rows = runs[~runs["stage"].astype(str).isin(others)]
    else:
        formal_rows = runs[runs["stage"].astype(str) == formal_stage]
    formal_artifacts, paired = _formal(formal_rows, missing, n_boot=n_boot, seed=seed, alpha=alpha,
                                       stage=formal_stage)
    artifacts += formal_artifacts
    T.atomic_write_text(out / "paired.json", _dump_json(paired))
    sections = _formal_sections(runs, others, missing, n_boot=n_boot, seed=seed, alpha=alpha,
                                plan=tables.stages)
    for sec in sections:
        artifacts += sec.artifacts
    _write_section_json(out, sections)
    artifacts += _training_curves(curves, runs)
    artifacts += _paired_spread(curves)
    artifacts += _stage_contrasts(runs, [formal_stage] + others, missing)
    artifacts += _table_zero_action(runs, missing)
    artifacts += _table3_roles(tables, missing)
    artifacts += _table4_settings(tables, missing)

    files, built, skipped = _build_stale(artifacts, out, force, missing, study, provenance)


    paired_stages = {sec.stage: sec.paired for sec in sections}
    head = build_headline(tables, study, paired, paired_stages, formal_stage=formal_stage)
    T.atomic_write_text(out / "headline.txt", head.text())
    if tables.stages is not None and len(tables.stages):
        T.atomic_write_text(out / "stages.csv", tables.stages.to_csv(index=False))
    index = out / "index.html"
    T.atomic_write_text(index, _render_index(study, artifacts, files, missing, paired, provenance, runs, head,
                                             sections=sections))
    return ReportResult(out_dir=out, index_html=index, built=built, skipped=skipped, missing=missing,
                        files=files, paired=paired, headline=head, paired_stages=paired_stages)


def _curves(tables: StudyTables, missing: list[str]) -> pd.DataFrame | None:
    """The training curves with numeric steps and values (None, noted in ``missing``, where unusable)."""
    curves = tables.curves
    if curves is None or len(curves) == 0:
        missing.append("curves: no training curves recorded")
        return None
    need = [c for c in ("stage", "condition", "seed", "step", "metric", "value") if c not in curves.columns]
    if need:
        missing.append(f"curves: missing column(s) {need}; training curves not drawn")
        return None
    curves = curves.copy()
    curves["value"] = pd.to_numeric(curves["value"], errors="coerce")
    curves["step"] = pd.to_numeric(curves["step"], errors="coerce")
    return curves


def _fig3_validation(tables: StudyTables, runs: pd.DataFrame, missing: list[str]) -> list[_Artifact]:
    """Fig. 3: validation candidates."""
    val = _check_stage(runs, "validation", missing)
    if val.empty:
        return []
    cols = ["stage", "condition", "seed", "eval_return", *F.SWEEP_PARAMS]
    val_in = canonical_order(_coerce_seed(val[cols]))
    stage_locks = _stage_locks(tables, set(val_in["stage"].astype(str)))
    if not tables.lock and not stage_locks:
        missing.append("lock: no locked configuration recorded; Fig. 3 drawn without the diamond")
    lock = dict(tables.lock) if tables.lock else None
    caption = ("Repeated multi-seed validation candidates (points: seeds; bars: mean ± sd); the diamond marks "
               "the configuration locked before the formal study.")
    if len(stage_locks) > 1:
        caption = ("Repeated multi-seed validation candidates of each sweep (points: seeds; bars: mean ± sd); "
                   "the diamond marks each sweep's own locked configuration.")
    # the per-stage locks enter the figure's inputs only where there are any (older reports stay fresh)
    inputs = (val_in, lock, stage_locks) if stage_locks else (val_in, lock)
    return [_figure_artifact(
        "fig3_validation", "Fig. 3 — validation candidates", caption, inputs,
        lambda: F.fig_validation_candidates(val_in, lock, stage_locks=stage_locks or None))]


def _table_validation_cells(runs: pd.DataFrame) -> list[_Artifact]:
    """Per validation-kind stage of two cells or more: each cell's mean and t interval, the rule's pick,
    and whether the cells differ by more than seed noise (analysis.validation)."""
    if not len(runs) or not {"stage", "kind", "eval_return"} <= set(runs.columns):
        return []
    done = runs[(runs["kind"].astype(str) == "validation") & _is_complete(runs)]
    out = []
    for stage, g in done.groupby(done["stage"].astype(str), sort=False):
        params = [p for p in F.SWEEP_PARAMS if p in g.columns]
        if not params or g[params].drop_duplicates().shape[0] < 2:
            continue
        res = sweep_summary(g, params, stage=stage)
        caption = (f"{res.summary()}. Each cell: seeds n, mean deterministic eval return, sample sd, "
                   "95 % t interval of the mean (n ≥ 2); 'picked' is Sec. 4.3's rule (highest mean). The "
                   "F and Kruskal-Wallis tests ask whether any cell differs from the others by more than "
                   "its seeds do; where every cell ran the same seeds, the same F and Friedman's rank test "
                   "take seed as a block (a seed shifts every cell alike). The stability is the share of "
                   "bootstrap resamples of each cell's seeds in which the rule picks the same cell, beside the same share with the returns dealt to "
                   "the cells at random (the reference a pick by noise reaches; p: the share of such "
                   "shuffles at least as stable). The margin is what the sweep can resolve: how far one cell's "
                   "true mean must lie above all the others' for the rule to pick it in 80 % of sweeps, at the "
                   "pooled seed sd and the smallest cell's seeds.")
        out.append(_table_artifact(f"table_validation_{_slug(stage)}", f"Validation cells ({stage})", caption,
                                   cells_frame(res), {"mean": ".3f", "sd": ".3f", "ci_low": ".3f",
                                                      "ci_high": ".3f"}))
    return out


def _stage_locks(tables: StudyTables, stages: set[str]) -> dict[str, dict]:
    """Each of ``stages``' locked values, read from the stages table's ``locked`` column
    ("beta=0.05, tau_distance=16, ..."); stages without a recorded lock are left out."""
    st = tables.stages
    if st is None or not len(st) or not {"stage", "locked"} <= set(st.columns):
        return {}
    out: dict[str, dict] = {}
    for _, row in st.iterrows():
        name, text = str(row["stage"]), row["locked"]
        if name not in stages or not isinstance(text, str) or not text.strip():
            continue
        vals: dict[str, Any] = {}
        for part in text.split(","):
            k, sep, v = part.strip().partition("=")
            if not sep:
                continue
            try:
                vals[k.strip()] = float(v)
            except ValueError:
                vals[k.strip()] = v.strip()
        if vals:
            out[name] = vals
    return out


def _fig4_spearman(tables: StudyTables, missing: list[str]) -> list[_Artifact]:
    """Fig. 4 and its tables: Spearman correlation of the energies with the prediction error."""
    sp = tables.spearman
    if sp is None or len(sp) == 0:
        missing.append("spearman: no energy-error analysis recorded; Fig. 4 not built")
        return []
    need = [c for c in ("horizon", "energy", "rho") if c not in sp.columns]
    if need:
        missing.append(f"spearman: missing column(s) {need}; Fig. 4 not built")
        return []
    sp_in = canonical_order(sp.copy())
    wi = tables.spearman_within
    wi_in = canonical_order(wi.copy()) if wi is not None and len(wi) and "clip" in wi.columns else None
    out = [_figure_artifact(
        "fig4_spearman", "Fig. 4 — energy vs prediction error",
        "Spearman correlation of E_SDO, E_lat and E_ref with composite future-state error by "
        "horizon, pooled over the validation clips"
        + (" (left) and within each clip (right)" if wi_in is not None else "")
        + "; bands are block-bootstrap 95% CIs.", (sp_in, wi_in), lambda: F.fig_spearman(sp_in, wi_in))]
    for w in (bootstrap_warning(sp_in, "energy table (pooled)"), bootstrap_warning(wi_in, "energy table (within clip)")):
        if w:
            missing.append(f"WARNING: {w}")
    out.append(_table_artifact("table_spearman", "Spearman table (pooled)", "", sp_in,
                               {"rho": ".3f", "ci_low": ".3f", "ci_high": ".3f"}))
    if wi_in is not None:
        out.append(_table_artifact("table_spearman_within", "Spearman table (within clip)", "", wi_in,
                                   {"rho": ".3f", "ci_low": ".3f", "ci_high": ".3f"}))
    return out


def _table_forecast_baselines(tables: StudyTables, missing: list[str]) -> list[_Artifact]:
    """The predictor's forecasts against simple baselines (issue 18)."""
    fc = tables.forecast
    if fc is None or len(fc) == 0:
        missing.append("forecast_baselines: no forecast-baseline table recorded")
        return []
    return [_table_artifact(
        "table_forecast_baselines", "Forecast baselines",
        "MSE (normalised state, pretraining statistics) of the predictor's refined and coarse futures and "
        "of hold-last, constant-velocity and ridge forecasts, on never-seen clips and held-out blocks.",
        T.table_forecast(fc), {"refined": ".4g", "coarse": ".4g", "hold_last": ".4g",
                               "constant_velocity": ".4g", "linear": ".4g"})]


def _table_prior_sanity(tables: StudyTables, missing: list[str]) -> list[_Artifact]:
    """The prior's sanity table (issue 18); the prior's warnings go to ``missing``."""
    out = []
    ps = tables.prior_sanity
    if ps is None or len(ps) == 0:
        missing.append("prior_sanity: no prior-sanity table recorded")
    else:
        out.append(_table_artifact(
            "table_prior_sanity", "Prior sanity",
            "d_state (Eqs. 15-18) of a perfect tracker (the reference frame) to the prior's target vs to the "
            "previous reference frame (hold-last), and a perfect tracker's mean agreement (Eq. 19).",
            canonical_order(ps.copy()), {"median_d_prior": ".4g", "median_d_hold_last": ".4g",
                                         "mean_agreement_perfect_tracker": ".3f"}))
    for w in tables.prior_warnings or []:
        missing.append(f"WARNING: {w}")
    return out


def diagnostic_stages(runs: pd.DataFrame, stages: pd.DataFrame | None = None) -> list[str]:
    """The diagnostic stages among ``runs``: of kind ``diagnostic`` (or, in a table without kinds, named
    ``diagnostic...``), the one named ``diagnostic`` first, then in the plan's order, then by name."""
    found = list(dict.fromkeys(_stage_rows(runs, "diagnostic")["stage"].astype(str))) if len(runs) else []
    plan = list(dict.fromkeys(stages["stage"].astype(str))) if stages is not None and len(stages) \
        and "stage" in stages.columns else []
    pos = {s_: i for i, s_ in enumerate(plan)}
    return sorted(found, key=lambda s_: (s_ != "diagnostic", pos.get(s_, len(pos)), s_))


def _fig5_diagnostic(runs: pd.DataFrame, curves: pd.DataFrame | None, missing: list[str],
                     stages: pd.DataFrame | None = None) -> list[_Artifact]:
    """Fig. 5, one per diagnostic stage: a study may hold several (the paper's one-seed 1M-step one
    and a longer one of its own), whose budgets and locks differ, so they are never pooled. The stage
    named ``diagnostic`` (or the only one) keeps the name ``fig5_diagnostic``."""
    names = diagnostic_stages(runs, stages)
    if not names:
        _check_stage(runs, "diagnostic", missing)  # records "no runs recorded"
        return []
    out: list[_Artifact] = []
    for name in names:
        rows = runs[runs["stage"].astype(str) == name]
        diag = _check_rows(rows, name, missing)
        if diag.empty:
            continue
        label = f"{name} stage"
        diag_in = canonical_order(_coerce_seed(diag[["stage", "condition", "seed", "eval_return"]]))
        dcurves = None
        if curves is not None:
            dcurves = curves[curves["stage"].astype(str) == name]
            dcurves = dcurves[dcurves["metric"] == "train/mimic_return"]
            dcurves = None if dcurves.empty else canonical_order(dcurves)
        if dcurves is None:
            missing.append(f"{label}: no training-return curves; Fig. 5(a) left empty")
        for c in CONDITIONS:
            if c not in set(diag_in["condition"]):
                missing.append(f"{label}: no finished {c} run")
        solo = name == "diagnostic" or len(names) == 1
        art = "fig5_diagnostic" if solo else f"fig5_{_slug(name)}"
        title = "Fig. 5 — ungated-prior diagnostic" + ("" if solo else f" (stage {name})")
        suptitle = None if solo else f"Fig. 5  Ungated-prior diagnostic: stage {name}"
        out.append(_figure_artifact(
            art, title,
            "(a) training return (includes the SDO bonus) and (b) deterministic return under the common "
            "SDO-free evaluator for baseline, ungated prior and full SDO.",
            (diag_in, dcurves) if solo else (diag_in, dcurves, name),
            lambda d=diag_in, c=dcurves, t=suptitle: F.fig_diagnostic(d, c, title=t)))
    return out


def _formal(runs: pd.DataFrame, missing: list[str], *, n_boot: int, seed: int,
            alpha: float, stage: str = "formal") -> tuple[list[_Artifact], dict]:
    """The formal study: Fig. 6, Table 5 per metric of the family, and the paired statistics
    (``paired.json``: ``available`` False with a reason where there are no pairs). ``stage`` names the
    formal study in the page's titles and in ``missing`` (``runs`` hold only its rows unless it is the
    stage named ``formal``)."""
    formal = _check_stage(runs, "formal", missing) if stage == "formal" else _check_rows(runs, stage, missing)
    artifacts: list[_Artifact] = []
    paired: dict | None = None
    if not formal.empty:
        formal_in = _paired_input(formal)
        _note_unpaired(formal_in, missing, stage)
        if set(formal_in.loc[formal_in["condition"] == "baseline", "seed"]) \
                & set(formal_in.loc[formal_in["condition"] == "sdo", "seed"]):
            artifacts.append(_figure_artifact(
                "fig6_paired", "Fig. 6 — paired formal results" + ("" if stage == "formal" else f" ({stage})"),
                "(a) deterministic MimicReward return with the SDO bonus disabled, (b) episode length; a line "
                "joins the two runs of each seed, diamonds show condition means.",
                (formal_in,), lambda: F.fig_paired(formal_in, stage=None if stage == "formal" else stage)))
        tabs, family = _paired_tables(formal_in, stage, "table5", "Table 5" + ("" if stage == "formal" else f" ({stage})"),
                                      missing)
        artifacts += tabs
        paired = _family_stats(family, n_boot=n_boot, seed=seed, alpha=alpha)
    if paired is None:
        paired = {"available": False, "reason": f"no {stage} baseline/sdo pairs (see missing)"}
    else:
        paired["available"] = True
    if stage != "formal":
        paired["stage"] = stage
    return artifacts, paired


def _paired_input(rows: pd.DataFrame) -> pd.DataFrame:
    cols = ["stage", "condition", "seed", "eval_return", "eval_episode_length"]
    return canonical_order(_coerce_seed(rows[cols]))


def _paired_tables(stage_in: pd.DataFrame, stage: str, prefix: str, title: str, missing: list[str]
                   ) -> tuple[list[_Artifact], dict[str, tuple[np.ndarray, np.ndarray, list]]]:
    """Table 5 (``<prefix>_<metric>``) per metric of the family and the pairs the statistics need
    (metric -> (baseline, sdo, seeds)); a metric without pairs or with one pair only goes to ``missing``."""
    artifacts: list[_Artifact] = []
    family: dict[str, tuple[np.ndarray, np.ndarray, list]] = {}
    for name, col in FAMILY.items():
        wide = F.paired_wide(stage_in, col)
        if len(wide) == 0:
            missing.append(f"{stage} stage: no paired {col} values")
            continue
        artifacts.append(_table_artifact(
            f"{prefix}_{name}", f"{title} — paired {name.replace('_', ' ')}",
            "Per-seed paired deterministic evaluation (β_eval = 0) with the mean row; relative difference "
            "of the mean row is mean(d)/|mean(baseline)|.", T.table5_paired(wide),
            {"baseline": ".4f", "sdo": ".4f", "difference": "+.4f", "relative_difference_pct": "+.3f"}))
        if len(wide) < 2:
            missing.append(f"{stage} stage: only {len(wide)} paired seed(s) for {col}; statistics need 2")
            continue
        family[name] = (wide["baseline"].to_numpy(float), wide["sdo"].to_numpy(float), list(wide.index))
    return artifacts, family


def _family_stats(family: Mapping[str, tuple[np.ndarray, np.ndarray, list]], *, n_boot: int, seed: int,
                  alpha: float) -> dict | None:
    """:func:`compare_family` over the family (Holm and BH across it) with each comparison's seeds; None
    where no metric has two pairs."""
    if not family:
        return None
    fam = compare_family({k: v[:2] for k, v in family.items()}, alpha=alpha, n_boot=n_boot, seed=seed)
    paired = fam.to_dict()
    for k, v in family.items():
        paired["comparisons"][k]["seeds"] = [x.item() if isinstance(x, np.generic) else x for x in v[2]]
    return paired


def _note_unpaired(formal_in: pd.DataFrame, missing: list[str], stage: str = "formal") -> None:
    """A condition with no finished run of ``stage``, and each seed finished in one condition only."""
    conds = set(formal_in["condition"])
    for c in ("baseline", "sdo"):
        if c not in conds:
            missing.append(f"{stage} stage: no finished {c} run")
    b_seeds = set(formal_in.loc[formal_in["condition"] == "baseline", "seed"])
    t_seeds = set(formal_in.loc[formal_in["condition"] == "sdo", "seed"])
    for s in sorted(b_seeds ^ t_seeds, key=str):
        has = "baseline" if s in b_seeds else "sdo"
        other = "sdo" if has == "baseline" else "baseline"
        missing.append(f"{stage} stage: seed {s} has a finished {has} run but no finished {other} run (unpaired)")


# ------------------------------------------------------------------------- further formal-kind stages
@dataclass
class _Section:
    """A formal-kind stage other than the one named formal: its artifacts and ``paired_<slug>.json``."""
    stage: str
    slug: str
    paired: dict
    artifacts: list[_Artifact] = field(default_factory=list)


def power_summary(n: int, dz_observed: float | None, *, alpha: float = 0.05, power: float = POWER) -> dict:
    """Power of the two-sided paired t test at ``n`` pairs: the smallest d_z it detects with ``power``,
    and for the observed d_z and the paper's (Sec. 5.3) the power at n and the pairs that power needs."""
    def at(dz: float | None) -> dict:
        if dz is None or not math.isfinite(dz):
            return {"dz": None, "power": None, "n_required": None}
        return {"dz": float(dz), "power": paired_t_power(abs(dz), n, alpha=alpha),
                "n_required": n_required(dz, power=power, alpha=alpha)}

    return {"endpoint": PRIMARY, "n": int(n), "alpha": float(alpha), "power": float(power),
            "min_detectable_dz": min_detectable_dz(n, power=power, alpha=alpha),
            "observed": at(dz_observed), "paper": at(PAPER["dz"])}


def power_frame(pw: Mapping[str, Any]) -> pd.DataFrame:
    """The power table of a stage: one row for the observed effect of the primary endpoint, one for the
    paper's."""
    rows = []
    for key, label in (("observed", f"observed (eval {pw['endpoint']})"), ("paper", "paper (Sec. 5.3)")):
        r = pw[key]
        rows.append({"effect": label, "dz": r["dz"], "pairs": pw["n"], "power_at_pairs": r["power"],
                     "pairs_for_power": r["n_required"], "min_detectable_dz": pw["min_detectable_dz"]})
    out = pd.DataFrame(rows)
    out["pairs_for_power"] = pd.Series([r["pairs_for_power"] for r in rows], dtype=object)  # int or None
    return out


def _formal_sections(runs: pd.DataFrame, stages: Sequence[str], missing: list[str], *, n_boot: int,
                     seed: int, alpha: float, plan: pd.DataFrame | None = None) -> list[_Section]:
    """One section per further formal-kind stage: Table 5 per metric, the family comparison (Holm and BH)
    and the power of its paired t test. With ``plan`` (``stages.csv``), each ``paired_<stage>.json``
    carries the stage's ``progress`` (planned and finished runs, ``complete``), so a comparison of a
    stage still running reads as interim, not as its registered result."""
    out: list[_Section] = []
    taken = {"paired"}  # fig6_paired is the formal study's figure
    for stage in stages:
        slug = _slug(stage)
        if slug in taken:
            missing.append(f"{stage} stage: its file name {slug!r} is another formal-kind stage's; not reported")
            continue
        taken.add(slug)
        done = _check_rows(runs[(runs["stage"].astype(str) == stage) & (runs["kind"].astype(str) == "formal")],
                           stage, missing)
        sec = _Section(stage, slug, {})
        paired = None
        if not done.empty:
            stage_in = _paired_input(done)
            _note_unpaired(stage_in, missing, stage)
            sec.artifacts, family = _paired_tables(stage_in, stage, f"table5_{slug}", f"Table 5 ({stage})",
                                                   missing)
            if set(stage_in.loc[stage_in["condition"] == "baseline", "seed"]) \
                    & set(stage_in.loc[stage_in["condition"] == "sdo", "seed"]):
                sec.artifacts.insert(0, _figure_artifact(
                    f"fig6_{slug}", f"Fig. 6 ({stage}) — paired results",
                    "(a) deterministic MimicReward return with the SDO bonus disabled, (b) episode length; a "
                    "line joins the two runs of each seed, diamonds show condition means.",
                    (stage_in,), lambda d=stage_in, st=stage: F.fig_paired(d, stage=st)))
            paired = _family_stats(family, n_boot=n_boot, seed=seed, alpha=alpha)
        if paired is None:
            sec.paired = {"stage": stage, "available": False,
                          "reason": f"no {stage} baseline/sdo pairs (see missing)"}
        else:
            paired = {"stage": stage, **paired, "available": True}
            progress = stage_progress(plan, stage)
            if progress is not None:
                paired["progress"] = progress
                if not progress["complete"]:
                    missing.append(f"{stage} stage: interim comparison, {progress['finished_runs']} of "
                                   f"{progress['planned_runs']} planned runs finished")
            prim = paired["comparisons"].get(PRIMARY)
            if prim is not None:
                paired["power"] = power_summary(prim["n"], prim.get("dz"), alpha=alpha)
                sec.artifacts.append(_table_artifact(
                    f"table_power_{slug}", f"Power of the paired t test ({stage})",
                    f"Two-sided paired t test, α = {alpha:g}: the smallest d_z detected with "
                    f"{POWER * 100:.0f} % power at these pairs, and for the observed d_z of eval return and "
                    f"the paper's d_z = {PAPER['dz']} the power at these pairs and the pairs "
                    f"{POWER * 100:.0f} % power needs.",
                    power_frame(paired["power"]),
                    {"dz": ".4g", "power_at_pairs": ".4f", "min_detectable_dz": ".4g"}))
            else:
                missing.append(f"{stage} stage: no paired eval_return; no power analysis")
            sec.paired = paired
        out.append(sec)
    return out


def _write_section_json(out: Path, sections: Sequence[_Section]) -> None:
    """``paired_<slug>.json`` per section; one left by a stage no longer in the runs is removed."""
    keep = {f"paired_{sec.slug}.json" for sec in sections}
    for sec in sections:
        T.atomic_write_text(out / f"paired_{sec.slug}.json", _dump_json(sec.paired))
    for f in out.glob("paired_*.json"):
        if f.name not in keep and f.is_file():
            f.unlink()


PAIRED_SPREAD_WINDOW = 10


def _paired_spread(curves: pd.DataFrame | None) -> list[_Artifact]:
    """Fig. and table: the paired difference (sdo - baseline) of the train mimic return along training,
    for every stage with both arms logged for at least three seeds (analysis.replication.paired_spread)."""
    if curves is None:
        return []
    spreads, rows = {}, []
    for stage, g in curves.groupby("stage", sort=True):
        try:
            sp = paired_spread(g, window=PAIRED_SPREAD_WINDOW)
        except ValueError:
            continue
        if len(sp) == 0 or int(sp["n"].max()) < 3:
            continue
        spreads[str(stage)] = sp
        top = sp.loc[sp["sd"].idxmax()]
        last = sp.iloc[-1]
        rows.append({"stage": str(stage), "seeds": int(sp["n"].max()), "last_step": float(last["step"]),
                     "sd_last": float(last["sd"]), "mean_last": float(last["mean"]),
                     "sd_max": float(top["sd"]), "step_of_sd_max": float(top["step"])})
    if not spreads:
        return []
    table = pd.DataFrame(rows)
    caption = (f"The paired difference sdo − baseline of the train mimic return along training, each arm "
               f"first averaged over its last {PAIRED_SPREAD_WINDOW} logged updates; the sd and the mean are "
               "over the seeds that logged both arms (training logs, not the evaluated endpoint). Where a "
               "stage's bonus is numerically zero (see the bonus line of the headline) its two arms differ "
               "only by execution, so its curve is the yardstick for the others.")
    inputs = (pd.concat(spreads, names=["stage"]).reset_index(level=0),)
    return [
        _figure_artifact("paired_spread", "Paired differences along training", caption, inputs,
                         lambda s=spreads: F.fig_paired_spread(s, window=PAIRED_SPREAD_WINDOW)),
        _table_artifact("table_paired_spread", "Paired differences along training, by stage",
                        caption + " One row a stage: at its last logged update, and where the sd peaks.", table,
                        {"last_step": ".4g", "step_of_sd_max": ".4g", "sd_last": ".2f", "mean_last": ".2f",
                         "sd_max": ".2f"}),
    ]


def _stage_contrasts(runs: pd.DataFrame, stages: Sequence[str], missing: list[str]) -> list[_Artifact]:
    """Table: every pair of formal-kind stages with the same env-steps a run, their paired effects side
    by side (analysis.replication.stage_contrasts). Beside a stage whose bonus is ~0, whose paired
    differences are execution noise alone, it says whether another stage's effect is more than that."""
    if runs is None or runs.empty or len(stages) < 2:
        return []
    df = stage_contrasts(runs, list(stages))
    if df.empty:
        missing.append("stage contrasts: no two formal-kind stages with the same env-steps a run and "
                       "three finished pairs each")
        return []
    caption = ("Two formal-kind stages that trained the same env-steps a run: the mean and sd over seeds of "
               "each one's sdo − baseline difference, the difference of the means (b − a) with Welch's t and "
               "a two-sided permutation test over splits of the pooled differences, Brown–Forsythe's test of "
               "the spreads, and each stage's final sdo bonus a step. Where one stage's bonus is ~0, its "
               "differences are what execution alone gives, the yardstick for the other's.")
    return [_table_artifact("table_stage_contrasts", "Paired effects of stages with the same budget", caption, df,
                            {"mean_a": ".4g", "mean_b": ".4g", "sd_a": ".4g", "sd_b": ".4g", "mean_diff": ".4g",
                             "welch_t": ".4g", "welch_pvalue": ".4f", "perm_pvalue": ".4f", "spread_pvalue": ".4f",
                             "bonus_a": ".3g", "bonus_b": ".3g"})]


def _training_curves(curves: pd.DataFrame | None, runs: pd.DataFrame | None = None) -> list[_Artifact]:
    """One training-curve figure per stage. Runs that are not finished (cut by a deadline, or
    waiting to resume) still draw their curves up to where they stopped; the caption and the title
    say how many of the drawn runs those are, from ``runs``' status."""
    out = []
    if curves is None:
        return out
    status = {}
    if runs is not None and {"run_key", "status"} <= set(runs.columns):
        status = dict(zip(runs["run_key"].astype(str), runs["status"]))
    for stage, g in curves.groupby("stage", sort=True):
        g = canonical_order(g.copy())
        name = "curves_" + _slug(stage)
        keys = sorted(set(g["run_key"].astype(str))) if "run_key" in g.columns else []
        open_ = [k for k in keys if k in status and str(status[k]).lower() not in COMPLETE_STATUSES]
        caption = "Training metrics per condition, mean ± sd over seeds."
        title = f"Training curves: {stage} (mean ± sd over seeds)"
        if open_:
            caption += (f" {len(open_)} of the {len(keys)} runs drawn are not finished; their curves end "
                        "where they stopped, and the band's seed count falls there.")
            title = f"Training curves: {stage} (mean ± sd over seeds; {len(open_)} of {len(keys)} runs unfinished)"
        out.append(_figure_artifact(
            name, f"Training curves — {stage}", caption, (g, pd.DataFrame({"unfinished": open_}, dtype=str)),
            lambda g=g, title=title: F.fig_training_curves(g, title=title)))
    return out


def _table_zero_action(runs: pd.DataFrame, missing: list[str]) -> list[_Artifact]:
    """Every control run against a zero-torque policy on the same starts (Sec. 4.4's evaluator)."""
    if not {"zero_action_return", "eval_return"} <= set(runs.columns):
        return []
    try:
        zt = T.table_zero_action(runs)
    except ValueError as e:
        missing.append(str(e))
        return []
    return [_table_artifact(
        "table_zero_action", "Policies vs a zero-torque policy",
        "Mean deterministic return and episode length (common evaluator, β_eval = 0) of each stage's "
        "finished runs per condition, next to a zero-torque policy from the same starts; the ratio is "
        "mean(policy) / mean(zero torque).", zt)]


def _table3_roles(tables: StudyTables, missing: list[str]) -> list[_Artifact]:
    """Table 3: the data roles."""
    if tables.roles is None or len(tables.roles) == 0:
        missing.append("roles: no data-role summary recorded; Table 3 not built")
        return []
    try:
        return [_table_artifact("table3_roles", "Table 3 — data roles", "", T.table3_roles(tables.roles))]
    except ValueError as e:
        missing.append(str(e))
        return []


def _table4_settings(tables: StudyTables, missing: list[str]) -> list[_Artifact]:
    """Table 4: the PPO and SDO settings as run."""
    if not tables.settings:
        missing.append("settings: no PPO/SDO settings recorded; Table 4 not built")
        return []
    return [_table_artifact("table4_settings", "Table 4 — PPO and SDO settings as run", "",
                            T.table4_settings(tables.settings))]


def _build_stale(artifacts: list[_Artifact], out: Path, force: bool, missing: list[str], study: str,
                 provenance: dict) -> tuple[dict[str, list[str]], list[str], list[str]]:
    """Build the artifacts whose inputs or code changed since the manifest (all with ``force``), remove
    the outputs of artifacts that can no longer be built, and write the manifest. Returns (files per
    artifact, built, skipped); an artifact that fails to build is noted in ``missing``."""
    manifest_path = out / "manifest.json"
    old = _load_manifest(manifest_path).get("artifacts", {})
    cv = code_version()
    new_entries: dict[str, dict] = {}
    built, skipped = [], []
    files: dict[str, list[str]] = {}
    for a in artifacts:
        h = inputs_hash(*a.inputs)
        prev = old.get(a.name)
        fresh = (not force and prev is not None and prev.get("inputs_sha256") == h
                 and prev.get("code_version") == cv
                 and all((out / f).exists() for f in prev.get("outputs", [])) and prev.get("outputs"))
        if fresh:
            skipped.append(a.name)
            rel = list(prev["outputs"])
        else:
            try:
                paths = a.build(out)
            except Exception as e:  # noqa: BLE001 - a bad input table must not sink the whole report
                missing.append(f"{a.name}: could not be built: {type(e).__name__}: {e}")
                continue
            built.append(a.name)
            rel = [str(Path(p).relative_to(out)) for p in paths]
        files[a.name] = rel
        new_entries[a.name] = {"kind": a.kind, "inputs_sha256": h, "code_version": cv, "outputs": rel}
    # outputs of artifacts that can no longer be built are removed (a stale figure would mislead)
    for name, prev in old.items():
        if name not in new_entries:
            for f in prev.get("outputs", []):
                p = _stale_output(out, f)
                if p is not None and p.exists() and p.is_file():
                    p.unlink()
    manifest = {
        "study": study,
        "code_version": cv,
        "provenance_code_version": provenance.get("code_version"),
        "artifacts": new_entries,
        "missing": missing,
    }
    T.atomic_write_text(manifest_path, _dump_json(manifest))
    return files, built, skipped


# ------------------------------------------------------------------------------------------- HTML
_PAIRED_ROWS = [
    ("n", "pairs (seeds)"), ("mean_baseline", "mean baseline"), ("sd_baseline", "sd baseline"),
    ("mean_treatment", "mean sdo"), ("sd_treatment", "sd sdo"), ("mean_diff", "mean paired difference"),
    ("sd_diff", "sd of differences"), ("dz", "d_z"), ("hedges_g", "Hedges' g (bias-corrected d_z)"),
    ("t_statistic", "paired t"), ("t_pvalue", "paired t p"), ("t_pvalue_holm", "t p (Holm)"),
    ("t_pvalue_bh", "t p (BH)"), ("ci_low", "t CI low"), ("ci_high", "t CI high"),
    ("wilcoxon_statistic", "Wilcoxon W"), ("wilcoxon_pvalue", "Wilcoxon p"), ("wilcoxon_method", "Wilcoxon method"),
    ("wilcoxon_pvalue_holm", "Wilcoxon p (Holm)"), ("min_exact_pvalue", "smallest exact p at this n"),
    ("perm_pvalue", "sign-flip permutation p"), ("boot_ci_low", "BCa bootstrap CI low"),
    ("boot_ci_high", "BCa bootstrap CI high"), ("hodges_lehmann", "Hodges-Lehmann"),
    ("hl_ci_low", "HL CI low"), ("hl_ci_high", "HL CI high"), ("n_positive", "positive pairs"),
    ("mean_relative_diff_pct", "mean relative difference (%)"),
    ("relative_mean_diff_pct", "relative difference of means (%)"),
    ("min_detectable_dz", "min detectable d_z (80 %)"), ("n_required", "seeds for observed d_z (80 %)"),
]


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def paired_summary_frame(paired: Mapping[str, Any]) -> pd.DataFrame:
    comps = paired.get("comparisons", {})
    rows = []
    for key, label in _PAIRED_ROWS:
        rows.append({"statistic": label, **{name: _fmt(c.get(key)) for name, c in comps.items()}})
    return pd.DataFrame(rows)


def _paired_html(paired: Mapping[str, Any]) -> list[str]:
    """The family paragraph, the summary table and the warnings of one paired comparison."""
    e = html.escape
    parts = ["<p>Family: " + ", ".join(e(x) for x in paired["family"]) +
             "; Holm and Benjamini–Hochberg adjustments across it.</p>",
             paired_summary_frame(paired).to_html(index=False, escape=False)]
    warns = sorted({w for c in paired["comparisons"].values() for w in c.get("warnings", [])})
    if warns:
        parts.append("<ul>" + "".join(f"<li>{e(w)}</li>" for w in warns) + "</ul>")
    return parts


def power_paragraph(pw: Mapping[str, Any]) -> str:
    """The power analysis of a stage in one paragraph (plain text)."""
    def f(v, fmt):
        return "—" if v is None else format(v, fmt)

    def need(r):
        return "more than 100000" if r["dz"] and r["n_required"] is None else f(r["n_required"], "d")

    obs, pap = pw["observed"], pw["paper"]
    return (f"With {pw['n']} pairs the two-sided paired t test (α = {pw['alpha']:g}) detects d_z ≥ "
            f"{f(pw['min_detectable_dz'], '.3g')} with {pw['power'] * 100:.0f} % power. The observed d_z of eval "
            f"{pw['endpoint']} is {f(obs['dz'], '.3g')}: power {f(obs['power'], '.2f')} at these pairs, "
            f"{need(obs)} pairs for {pw['power'] * 100:.0f} %. The paper's d_z = {f(pap['dz'], 'g')}: power "
            f"{f(pap['power'], '.2f')}, {need(pap)} pairs for {pw['power'] * 100:.0f} %.")


def _table_html(a: _Artifact, files: Mapping[str, list[str]]) -> list[str]:
    e = html.escape
    df = next(iter(a.tables.values()))
    links = " · ".join(f"<a href='{e(f)}'>{e(Path(f).suffix[1:])}</a>" for f in files[a.name])
    parts = [f"<h2 id='{e(a.name)}'>{e(a.title)}</h2>"]
    if a.caption:
        parts.append(f"<p>{e(a.caption)}</p>")
    parts.append(df.to_html(index=False, na_rep="—", float_format=lambda x: f"{x:.4f}") + f"<p>{links}</p>")
    return parts


def _section_html(sec: _Section, files: Mapping[str, list[str]]) -> list[str]:
    """A further formal-kind stage on the page: its paired comparison, power analysis and tables."""
    e = html.escape
    parts = [f"<section id='paired_{e(sec.slug)}'><h2>Paired comparison — {e(sec.stage)} (formal kind, "
             f"baseline vs sdo)</h2>",
             f"<p>Statistics: <a href='paired_{e(sec.slug)}.json'>paired_{e(sec.slug)}.json</a></p>"]
    if sec.paired.get("available"):
        parts += _paired_html(sec.paired)
        if sec.paired.get("power"):
            parts.append(f"<p>{e(power_paragraph(sec.paired['power']))}</p>")
    else:
        parts.append(f"<p>Not available: {e(sec.paired.get('reason', ''))}</p>")
    for a in sec.artifacts:
        if a.name in files and a.kind == "table":
            parts += _table_html(a, files)
    parts.append("</section>")
    return parts


def _render_index(study, artifacts, files, missing, paired, provenance, runs, head=None, *,
                  sections: Sequence[_Section] = ()) -> str:

    e = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>SDO report — {e(study)}</title>",
        "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;font-size:13px}"
        "img{max-width:100%;border:1px solid #eee}.missing{background:#fff4e5;border:1px solid #f0a030;"
        "padding:.5em 1em}figure{margin:1.5em 0}figcaption{color:#444;font-size:14px}"
        ".headline{background:#eef4ff;border:1px solid #7a9cd6;padding:.5em 1em}.headline .warn{color:#a04000}"
        "</style></head><body>",
        f"<h1>SDO study report: {e(study)}</h1>",
        headline_html(head) if head is not None else "",
        "<p>Files: <a href='runs.csv'>runs.csv</a> · <a href='paired.json'>paired.json</a> · "
        "<a href='provenance.json'>provenance.json</a> · <a href='manifest.json'>manifest.json</a> · "
        "<a href='headline.txt'>headline.txt</a>"
        + "".join(f" · <a href='paired_{e(sec.slug)}.json'>paired_{e(sec.slug)}.json</a>" for sec in sections)
        + "</p>",
    ]
    if missing:
        parts.append("<div class='missing'><h2>Missing or incomplete</h2><ul>")
        parts += [f"<li>{e(m)}</li>" for m in missing]
        parts.append("</ul></div>")
    else:
        parts.append("<p>Nothing missing: every stage has finished runs.</p>")
    n = len(runs)
    if n:
        counts = runs.groupby(["kind", "status"], dropna=False).size().reset_index(name="runs")
        all_runs = sum(int(v) for v in (provenance.get("runs") or {}).values()) if isinstance(provenance.get("runs"), Mapping) else 0
        of = f" of the study's {all_runs} (data, predictor and calibration runs are not listed)" if all_runs > n else ""
        parts.append(f"<h2>Control runs ({n}{of})</h2>" + counts.to_html(index=False, na_rep="—"))
    parts.append("<h2>Paired formal comparison (baseline vs sdo)</h2>")
    if paired.get("available"):
        parts += _paired_html(paired)
    else:
        parts.append(f"<p>Not available: {e(paired.get('reason', ''))}</p>")
    in_section = set()
    for sec in sections:
        parts += _section_html(sec, files)
        in_section |= {a.name for a in sec.artifacts}
    for a in artifacts:
        if a.name not in files:
            continue
        if a.kind == "figure":
            png = next((f for f in files[a.name] if f.endswith(".png")), None)
            pdf = next((f for f in files[a.name] if f.endswith(".pdf")), None)
            parts.append(f"<figure id='{e(a.name)}'><h2>{e(a.title)}</h2>")
            if png:
                parts.append(f"<img src='{e(png)}' alt='{e(a.title)}'>")
            parts.append(f"<figcaption>{e(a.caption)}" + (f" (<a href='{e(pdf)}'>PDF</a>)" if pdf else "") +
                         "</figcaption></figure>")
    for a in artifacts:
        if a.name not in files or a.kind != "table" or a.name in in_section:
            continue
        parts += _table_html(a, files)
    if provenance:
        parts.append("<h2>Provenance</h2><pre>" + e(_dump_json(provenance)) + "</pre>")
    parts.append("</body></html>\n")
    return "\n".join(parts)
