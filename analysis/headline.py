"""The few lines a person reads first: what each stage finished, the paired formal result, the
policies against a zero-torque policy, the SDO bonus, and whether the budget can show the paper's
effect at all.

``sdo-run`` prints them at the end, ``sdo-report`` puts them at the top of ``index.html`` (and in
``headline.txt``), and the driver logs them on the stage parent runs in MLflow. Everything comes
from :class:`analysis.report.StudyTables` (pandas / scipy only, no JAX, no engine import).
"""
from __future__ import annotations

import html
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import pandas as pd
from scipy import stats

from analysis.stats import min_detectable_dz
from analysis.validation import sweep_summary
from sdo.study import SWEPT  # the swept SDO fields' names (a tuple; no engine import)

# What the paper reports for its formal study (Sec. 5.3, Table 5): the budget and the effect it found.
PAPER = {"total_timesteps": 300_000_000, "seeds": 5, "mean_diff": 0.4795, "relative_pct": 2.92, "dz": 1.381,
         # Table 4: 2,048 envs x 200 steps a PPO update. PPO trains whole updates, so the paper's 300M
         # is reached by the last update at or below it (732 updates, 299,827,200 env-steps)
         "steps_per_update": 2048 * 200}
# A bonus whose mean magnitude at the end of training is below this is numerically zero next to a
# MimicReward of order 1 per step: the sdo arm then trains like the baseline.
BONUS_ZERO = 1e-6
# The issue's goal for a policy that visibly learned: its return is at least this multiple of the
# zero-torque policy's on the same starts.
LEARNED_RATIO = 1.3


@dataclass
class Headline:
    lines: list[str]
    # per stage name: the stage's own line(s), for that stage's MLflow parent run
    per_stage: dict[str, list[str]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def _num(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _steps(v: float) -> str:
    if v >= 1e6:
        return f"{v / 1e6:.3g}M"
    return f"{v:,.0f}"


def _stage_line(row: Mapping[str, Any]) -> str:
    runs, done, failed = int(row.get("runs", 0)), int(row.get("done", 0)), int(row.get("failed", 0))
    s = f"{row['stage']} {row.get('status', '?')} ({done}/{runs} runs"
    if failed:
        s += f", {failed} failed"
    wall = _num(row.get("wall_s"))
    if wall is not None:
        s += f", {wall:.0f} s"
        resumed = int(_num(row.get("resumed")) or 0)
        if resumed:  # the store keeps a resumed run's last start only: earlier processes fall outside
            s += f" wall, not counting the earlier processes of {resumed} resumed runs"
    logged, planned = _num(row.get("logged_steps")), _num(row.get("planned_steps"))
    if logged and planned:
        s += f", {100 * logged / planned:.0f} % of the unfinished runs' env-steps logged"
    s += ")"
    if row.get("locked"):
        s += f", locked {row['locked']}"
    return s


def _paired(formal: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, list] | None:
    if formal.empty or not {"seed", "condition", "eval_return"} <= set(formal.columns):
        return None  # e.g. only planned runs, none evaluated yet
    wide = formal.pivot_table(index="seed", columns="condition", values="eval_return", aggfunc="first")
    if not {"baseline", "sdo"} <= set(wide.columns):
        return None
    wide = wide[["baseline", "sdo"]].dropna()
    if len(wide) == 0:
        return None
    return wide["baseline"].to_numpy(float), wide["sdo"].to_numpy(float), list(wide.index)


def _t_ci(d: np.ndarray, alpha: float = 0.05) -> tuple[float | None, float | None, float | None]:
    if len(d) < 2:
        return None, None, None
    sd = float(np.std(d, ddof=1))
    if sd == 0:
        m = float(np.mean(d))
        return m, m, (1.0 if m == 0 else 0.0)
    se = sd / math.sqrt(len(d))
    t = stats.t.ppf(1 - alpha / 2, len(d) - 1)
    p = float(2 * stats.t.sf(abs(float(np.mean(d))) / se, len(d) - 1))
    return float(np.mean(d) - t * se), float(np.mean(d) + t * se), p


def _kinds(df: pd.DataFrame) -> pd.Series:
    """Each row's stage kind as a string (a row without one: its stage's name, as the report reads it)."""
    stage = df["stage"] if "stage" in df.columns else pd.Series(np.nan, index=df.index)
    kind = df["kind"] if "kind" in df.columns else pd.Series(np.nan, index=df.index)
    return kind.where(kind.notna(), stage).astype(str)


def formal_stages(runs: pd.DataFrame | None, stages: pd.DataFrame | None = None) -> list[str]:
    """Names of the stages of kind ``formal`` in ``runs`` and in the plan's ``stages`` table: the one
    named ``formal`` first (the paper's study), then in the plan's order, then by name."""
    found: set[str] = set()
    plan: list[str] = []
    for df in (stages, runs):
        if df is None or not len(df) or "stage" not in df.columns:
            continue
        found |= set(df.loc[_kinds(df) == "formal", "stage"].astype(str))
    if stages is not None and len(stages) and "stage" in stages.columns:
        plan = list(dict.fromkeys(stages["stage"].astype(str)))
    pos = {s: i for i, s in enumerate(plan)}
    return sorted(found, key=lambda s: (s != "formal", pos.get(s, len(pos)), s))


def stage_progress(stages: pd.DataFrame | None, stage: str) -> dict[str, Any] | None:
    """How far ``stage`` of the plan is (its row of ``stages.csv``): ``status``, ``planned_runs``,
    ``finished_runs`` and ``complete`` (every planned run finished); None where the plan has no row."""
    if stages is None or not len(stages) or "stage" not in stages.columns:
        return None
    row = stages[stages["stage"].astype(str) == stage]
    if not len(row):
        return None
    r = row.iloc[0]
    planned, done = _num(r.get("runs")), _num(r.get("done"))
    if planned is None or done is None:
        return None
    status = str(r.get("status", "?"))
    return {"status": status, "planned_runs": int(planned), "finished_runs": int(done),
            "complete": status == "done" and int(done) == int(planned)}


def _interim(progress: Mapping[str, Any] | None) -> str:
    """The words that mark a paired result of a stage whose planned runs are not all finished."""
    if not progress or progress.get("complete"):
        return ""
    return (f" [interim: {progress['finished_runs']} of {progress['planned_runs']} planned runs finished, "
            f"stage {progress['status']}; the registered test is the one at the full n]")


def _paired_line(rows: pd.DataFrame, stage: str, source: Mapping[str, Any] | None,
                 progress: Mapping[str, Any] | None = None) -> tuple[str, int]:
    """One stage's paired result line (sdo - baseline, eval return) and its number of pairs; ``source``
    is the report's paired statistics of that stage (``paired.json`` / ``paired_<stage>.json``), whose
    CI and p are quoted when they are of the same pairs; ``progress`` (:func:`stage_progress`) marks the
    line as interim while the stage's planned runs are not all finished."""
    got = _paired(rows) if len(rows) else None
    if got is None:
        label = "" if stage == "formal" else f" ({stage})"
        return f"paired result{label}: not available (no finished baseline/sdo pair in the {stage} stage)", 0
    b, t, _ = got
    d = t - b
    n_pairs = len(d)
    comp = ((source or {}).get("comparisons") or {}).get("return") if source and source.get("available") else None
    if comp and comp.get("n") == n_pairs:
        lo, hi, p = comp.get("ci_low"), comp.get("ci_high"), comp.get("t_pvalue")
    else:
        lo, hi, p = _t_ci(d)
    rel = 100.0 * float(np.mean(d)) / abs(float(np.mean(b))) if np.mean(b) != 0 else None
    ln = (f"paired result ({stage}, sdo - baseline, eval return, {n_pairs} seeds): mean diff "
          f"{np.mean(d):+.4g}" + (f" ({rel:+.2f} %)" if rel is not None else ""))
    if lo is not None and hi is not None:
        ln += f", 95 % CI [{lo:+.4g}, {hi:+.4g}]"
    if p is not None:
        ln += f", t p = {p:.3g}"
    ln += f"; seeds up {int(np.sum(d > 0))}/{n_pairs}"
    if np.sum(d == 0):
        ln += f" ({int(np.sum(d == 0))} identical)"
    return ln + _interim(progress), n_pairs


def build_headline(tables, study: str, paired: Mapping[str, Any] | None = None,
                   paired_stages: Mapping[str, Mapping[str, Any]] | None = None, *,
                   formal_stage: str | None = None) -> Headline:
    """The headline of a study from its tables (``paired``: the report's ``paired.json``, when built,
    so that the page and the headline quote the same numbers; ``paired_stages``: per stage name, the
    ``paired_<stage>.json`` of each further formal-kind stage).

    The paired result line is that of the stage named ``formal`` where there is one, else of the first
    formal-kind stage (:func:`formal_stages`), or of ``formal_stage`` where given (the report's
    ``--formal``); every further formal-kind stage gets a line of its own
    (``paired result (<stage>, ...)``). Stages are never pooled."""
    lines: list[str] = [f"{study}: what this run found"]
    per_stage: dict[str, list[str]] = {}
    warnings: list[str] = []
    st = getattr(tables, "stages", None)
    if st is not None and len(st):
        parts = []
        for _, row in st.iterrows():
            ln = _stage_line(row)
            parts.append(ln)
            per_stage.setdefault(str(row["stage"]), []).append(ln)
        lines.append("stages: " + "; ".join(parts))
    runs = tables.runs if tables.runs is not None else pd.DataFrame()
    fstages = formal_stages(runs, st)  # of every run, finished or not: a stage with none finished says so
    if len(runs) and "eval_return" in runs.columns:
        runs = runs.copy()
        runs["eval_return"] = pd.to_numeric(runs["eval_return"], errors="coerce")
        ok = runs["eval_return"].notna()
        if "status" in runs.columns:
            ok &= runs["status"].astype(str).str.lower().eq("done") | runs["status"].isna()
        runs = runs[ok]
    if len(runs) and "stage" in runs.columns:
        runs = runs.assign(kind=_kinds(runs), stage=runs["stage"].astype(str))

    # ---- the paired formal result: the stage named formal (else the first formal-kind one), then the others
    if formal_stage is not None and formal_stage in fstages:
        fstages = [formal_stage] + [x for x in fstages if x != formal_stage]
    fstage = fstages[0] if fstages else "formal"
    paired_stages = dict(paired_stages or {})

    def rows_of(stage: str) -> pd.DataFrame:
        if not len(runs) or not {"stage", "kind"} <= set(runs.columns):
            return runs.iloc[0:0]
        return runs[(runs["kind"] == "formal") & (runs["stage"] == stage)]

    formal = rows_of(fstage)
    n_pairs = 0
    for stage in fstages or [fstage]:
        src = paired_stages[stage] if stage in paired_stages else (paired if stage == fstage else None)
        ln, n = _paired_line(rows_of(stage), stage, src, stage_progress(st, stage))
        if stage == fstage:
            n_pairs = n
        lines.append(ln)
        per_stage.setdefault(stage, []).append(ln)

    # ---- can each validation sweep choose? its cells against seed noise (analysis.validation)
    if len(runs) and {"stage", "kind"} <= set(runs.columns):
        for stage, g in runs[runs["kind"] == "validation"].groupby("stage", sort=False):
            params = [p for p in SWEPT if p in g.columns]
            if not params or g[params].drop_duplicates().shape[0] < 2:
                continue
            ln = sweep_summary(g, params, stage=str(stage)).summary()
            lines.append(ln)
            per_stage.setdefault(str(stage), []).append(ln)

    # ---- policies against zero torque, per stage and condition
    zparts = []
    below = []
    if len(runs) and "zero_action_return" in runs.columns:
        z = runs.assign(zero_action_return=pd.to_numeric(runs["zero_action_return"], errors="coerce"))
        z = z.dropna(subset=["zero_action_return"])
        for (stage, cond), g in z.groupby(["stage", "condition"], sort=False):
            ratio = g["eval_return"].to_numpy(float) / g["zero_action_return"].to_numpy(float)
            ratio = ratio[np.isfinite(ratio)]
            if not len(ratio):
                continue
            part = f"{stage} {cond} {np.mean(ratio):.2f}x (min {np.min(ratio):.2f}x, {int(np.sum(ratio > 1))}/{len(ratio)} above)"
            zparts.append(part)
            per_stage.setdefault(str(stage), []).append(f"policies vs zero torque: {part}")
            if str(g["kind"].iloc[0]) == "formal" and np.min(ratio) < LEARNED_RATIO:
                # with several formal-kind stages, say whose policies these are
                below.append(f"{stage + ' ' if len(fstages) > 1 else ''}{cond} {np.min(ratio):.2f}x")
    if zparts:
        lines.append("policies vs zero torque (eval return ratio): " + "; ".join(zparts))
    if below:
        warnings.append(f"warning: formal policies do not clearly beat a zero-torque policy (goal >= {LEARNED_RATIO}x on "
                        f"every seed; lowest {', '.join(below)}): they have not learned to track the reference yet")

    # ---- the SDO bonus
    if len(runs) and "train_sdo_bonus_final" in runs.columns:
        sdo_runs = runs[(runs["condition"].astype(str) == "sdo")]
        bon = pd.to_numeric(sdo_runs["train_sdo_bonus_final"], errors="coerce").dropna().abs()
        if len(bon):
            ln = f"sdo bonus at the end of training: mean {bon.mean():.3g} per step over {len(bon)} sdo runs"
            if "stage" in sdo_runs.columns and sdo_runs["stage"].nunique() > 1:
                # stages of other settings (e.g. action noise) differ by orders of magnitude: never pooled
                by = bon.groupby(sdo_runs.loc[bon.index, "stage"], sort=False)
                ln += " (" + "; ".join(f"{stg} {b.mean():.3g} over {len(b)}" for stg, b in by) + ")"
            lines.append(ln)
            if bon.max() < BONUS_ZERO:
                warnings.append(f"warning: the sdo bonus is numerically zero (< {BONUS_ZERO:g} per step): the sdo "
                                "arm trained like the baseline, so the paired difference says nothing about SDO")

    # ---- can this budget show the paper's effect?
    if len(formal):
        steps_v = None
        if "total_timesteps" in formal.columns:
            steps = pd.to_numeric(formal["total_timesteps"], errors="coerce").dropna()
            steps_v = float(steps.median()) if len(steps) else None
        short = []
        if steps_v is not None and steps_v <= PAPER["total_timesteps"] - PAPER["steps_per_update"]:
            short.append(f"{_steps(steps_v)} of the paper's {_steps(PAPER['total_timesteps'])} env-steps a run")
        if n_pairs and n_pairs < PAPER["seeds"]:
            short.append(f"{n_pairs} of its {PAPER['seeds']} paired seeds")
        if short:
            msg = (f"warning: budget below what the paper's effect needs ({'; '.join(short)}; the paper found "
                   f"+{PAPER['mean_diff']} return, +{PAPER['relative_pct']} %, d_z {PAPER['dz']}")
            if n_pairs >= 2:

                mdz = min_detectable_dz(n_pairs)
                msg += f"; {n_pairs} seeds detect only d_z >= {mdz:.2g} at 80 % power"
            warnings.append(msg + "): not evidence about SDO; the full study is experiments/formal.yaml")
    lines += warnings
    for w in warnings:
        per_stage.setdefault(fstage, []).append(w)
    return Headline(lines=lines, per_stage=per_stage, warnings=warnings)


def headline_html(h: Headline) -> str:

    e = html.escape
    items = "".join(f"<li class='{'warn' if ln.startswith('warning:') else ''}'>{e(ln)}</li>" for ln in h.lines[1:])
    return f"<div class='headline'><h2>{e(h.lines[0])}</h2><ul>{items}</ul></div>"
