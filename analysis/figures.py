"""The paper's figures (Figs. 3-6) and training curves, drawn from plain results tables.

Every function takes pandas DataFrames (the columns of :class:`analysis.report.StudyTables`) and returns
a :class:`matplotlib.figure.Figure` built without pyplot (no global state, Agg canvas), so callers can
inspect its Axes and save it with :func:`save_figure`.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from sdo.io import atomic_write
from sdo.study import CONDITIONS, SWEPT, SWEPT_SYMBOLS

__all__ = [
    "CONDITION_COLORS",
    "SWEEP_PARAMS",
    "fig_validation_candidates",
    "fig_spearman",
    "fig_diagnostic",
    "fig_paired",
    "fig_training_curves",
    "fig_paired_spread",
    "reward_term_metrics",
    "seed_bands",
    "save_figure",
]

CONDITION_COLORS = {"baseline": "#6b6b6b", "ungated": "#e08214", "sdo": "#2166ac"}
ENERGY_COLORS = {"E_SDO": "#2166ac", "E_lat": "#1b9e77", "E_ref": "#d95f02"}
ENERGY_LABELS = {"E_SDO": r"$E_{SDO}$ (joint)", "E_lat": r"$E_{lat}$", "E_ref": r"$E_{ref}$"}
SWEEP_PARAMS = SWEPT  # the swept SDO fields (sdo.study)
PARAM_SYMBOLS = SWEPT_SYMBOLS


def _new_figure(width: float, height: float, ncols: int = 1) -> tuple[Figure, list]:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _color(condition: str, i: int = 0) -> str:
    if condition in CONDITION_COLORS:
        return CONDITION_COLORS[condition]
    cycle = ["#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d"]
    return cycle[i % len(cycle)]


def _require(df: pd.DataFrame | None, cols: Sequence[str], what: str) -> pd.DataFrame:
    if df is None or len(df) == 0:
        raise ValueError(f"{what}: no data")
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise ValueError(f"{what}: missing column(s) {missing}; has {list(df.columns)}")
    return df


def _fmt(v) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return f"{f:g}"


def config_label(row: pd.Series | dict, params: Sequence[str]) -> str:
    return ", ".join(f"{PARAM_SYMBOLS.get(p, p)}={_fmt(row[p])}" for p in params)


def _matches_lock(row, lock: dict | None, params: Sequence[str]) -> bool:
    if not lock:
        return False
    for p in params:
        if p not in lock:
            return False
        try:
            if not np.isclose(float(row[p]), float(lock[p]), rtol=1e-9, atol=1e-12):
                return False
        except (TypeError, ValueError):
            if str(row[p]) != str(lock[p]):
                return False
    return True


# ------------------------------------------------------------------------------------------ Fig. 3
def fig_validation_candidates(runs: pd.DataFrame, lock: dict | None = None, *, metric: str = "eval_return",
                              stage_locks: Mapping[str, dict] | None = None) -> Figure:
    """Fig. 3: repeated three-seed validation candidates.

    One column per (stage, configuration) of the swept parameters present in ``runs``; each seed's
    deterministic return is a point, the candidate mean a horizontal bar with ± sd, and the
    configuration equal to ``lock`` is marked with a diamond at its mean. With ``stage_locks``
    (stage name -> locked values), each stage is marked by its own lock instead (a stage not listed:
    no diamond), so a study with several sweeps marks each sweep's choice and no other.
    """
    _require(runs, ["seed", metric], "Fig. 3 (validation runs)")
    params = [p for p in SWEEP_PARAMS if p in runs.columns and runs[p].notna().any()]
    keys = (["stage"] if "stage" in runs.columns else []) + params
    df = runs.dropna(subset=[metric])
    if df.empty:
        raise ValueError("Fig. 3 (validation runs): no finite values of " + metric)
    groups = list(df.groupby(keys, sort=False, dropna=False)) if keys else [((), df)]
    summary = []
    for key, g in groups:
        key = key if isinstance(key, tuple) else (key,)
        row = dict(zip(keys, key))
        summary.append((row, g[metric].to_numpy(float)))
    # order: by stage (first appearance), then by mean return
    stages = list(dict.fromkeys(r.get("stage", "") for r, _ in summary))
    summary.sort(key=lambda s: (stages.index(s[0].get("stage", "")), float(np.mean(s[1]))))
    fig, (ax,) = _new_figure(max(6.0, 0.55 * len(summary) + 2.5), 4.6)
    rng = np.random.default_rng(0)
    locked_seen = False
    for i, (row, vals) in enumerate(summary):
        x = i + rng.uniform(-0.12, 0.12, size=vals.size)
        ax.scatter(x, vals, s=18, color="#4d4d4d", alpha=0.8, zorder=2, label="seed" if i == 0 else None)
        m = float(np.mean(vals))
        sd = float(np.std(vals, ddof=1)) if vals.size > 1 else 0.0
        ax.errorbar(i, m, yerr=sd, fmt="_", color="#2166ac", markersize=16, capsize=3, zorder=3,
                    label="mean ± sd" if i == 0 else None)
        mark = stage_locks.get(str(row.get("stage"))) if stage_locks else lock
        if _matches_lock(row, mark, params):
            ax.scatter([i], [m], marker="D", s=90, color="#b2182b", edgecolor="black", zorder=4,
                       label=None if locked_seen else "locked configuration (mean)", gid="locked")
            locked_seen = True
    varying = [p for p in params if df[p].nunique(dropna=False) > 1] or params
    fixed = [p for p in params if p not in varying]
    labels = [config_label(r, varying) if varying else str(i) for i, (r, _) in enumerate(summary)]
    if "stage" in keys and len(stages) > 1:
        labels = [f"{r.get('stage')}: {lab}" for (r, _), lab in zip(summary, labels)]
    ax.set_xticks(range(len(summary)))
    ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
    ax.set_xlabel("candidate configuration" + (
        " (fixed: " + config_label(summary[0][0], fixed) + ")" if fixed else ""))
    ax.set_ylabel("deterministic return (β_eval = 0)")
    title = "Fig. 3  Validation candidates (per-seed returns)"
    if (lock or stage_locks) and not locked_seen:
        title += " — locked configuration not among candidates"
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


# ------------------------------------------------------------------------------------------ Fig. 4
def _spearman_panel(ax, spearman: pd.DataFrame, title: str, *, linestyle="-", label_suffix="", legend_ci=True):
    energies = list(dict.fromkeys(spearman["energy"]))
    order = [e for e in ENERGY_COLORS if e in energies] + [e for e in energies if e not in ENERGY_COLORS]
    for i, e in enumerate(order):
        g = spearman[spearman["energy"] == e].sort_values("horizon")
        h = g["horizon"].to_numpy(float)
        color = ENERGY_COLORS.get(e, _color(e, i))
        ax.plot(h, g["rho"].to_numpy(float), marker="o", color=color, ls=linestyle,
                label=ENERGY_LABELS.get(e, e) + label_suffix)
        if {"ci_low", "ci_high"} <= set(g.columns) and g[["ci_low", "ci_high"]].notna().all().all():
            ax.fill_between(h, g["ci_low"].to_numpy(float), g["ci_high"].to_numpy(float), color=color, alpha=0.15,
                            label="shaded: 95% CI" if (i == 0 and legend_ci) else None)
    ax.set_xticks(sorted(spearman["horizon"].unique()))
    ax.axhline(0.0, color="black", lw=0.7)
    ax.set_xlabel("prediction horizon (steps)")
    ax.set_ylabel("Spearman ρ with composite error")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def fig_spearman(spearman: pd.DataFrame, within: pd.DataFrame | None = None) -> Figure:
    """Fig. 4: Spearman rho of E_SDO, E_lat and E_ref with composite future error vs horizon, CI bands;
    with ``within`` (a ``clip`` column), a second panel per clip (line style per clip)."""
    _require(spearman, ["horizon", "energy", "rho"], "Fig. 4 (spearman table)")
    if within is None or len(within) == 0:
        fig, (ax,) = _new_figure(6.0, 4.2)
        _spearman_panel(ax, spearman, "Fig. 4  Energy vs future prediction error")
        return fig
    _require(within, ["clip", "horizon", "energy", "rho"], "Fig. 4 (within-clip table)")
    fig, (a1, a2) = _new_figure(11.0, 4.2, ncols=2)
    _spearman_panel(a1, spearman, "Fig. 4  pooled over validation clips")
    styles = ["-", "--", ":", "-."]
    for i, clip in enumerate(dict.fromkeys(within["clip"])):
        _spearman_panel(a2, within[within["clip"] == clip], "within each validation clip",
                        linestyle=styles[i % len(styles)], label_suffix=f" ({clip})", legend_ci=i == 0)
    ymin = min(a1.get_ylim()[0], a2.get_ylim()[0])
    ymax = max(a1.get_ylim()[1], a2.get_ylim()[1])
    a1.set_ylim(ymin, ymax)
    a2.set_ylim(ymin, ymax)
    return fig


# ------------------------------------------------------------------------------------ seed bands
def seed_bands(curves: pd.DataFrame, metric: str, *, by: str = "condition") -> dict[str, pd.DataFrame]:
    """Mean ± sd over seeds of one metric, per ``by`` value, on the union of logged steps.

    Each seed's curve is linearly interpolated onto the union grid inside its own logged range (NaN
    outside), so seeds logged at different steps still align.  Returns {group: DataFrame(step, mean,
    sd, n)}.
    """
    _require(curves, ["step", "metric", "value", "seed", by], "training curves")
    c = curves[curves["metric"] == metric].dropna(subset=["value", "step"])
    out = {}
    for grp, g in c.groupby(by, sort=False):
        grid = np.unique(g["step"].to_numpy(float))
        stack = []
        for _, s in g.groupby("seed"):
            s = s.groupby("step", as_index=False)["value"].mean().sort_values("step")
            x, y = s["step"].to_numpy(float), s["value"].to_numpy(float)
            v = np.interp(grid, x, y)
            v[(grid < x[0]) | (grid > x[-1])] = np.nan
            stack.append(v)
        arr = np.vstack(stack)
        n = np.sum(~np.isnan(arr), axis=0)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(arr, axis=0)
            sd = np.where(n > 1, np.nanstd(arr, axis=0, ddof=1), 0.0)
        out[str(grp)] = pd.DataFrame({"step": grid, "mean": mean, "sd": sd, "n": n})
    return out


_STYLES = ("-", "--", ":", "-.")


def _band(ax, bands: dict[str, pd.DataFrame], *, sd: bool = True) -> None:
    # each condition its own dash pattern and a thinner line than the one before, so that identical
    # curves (e.g. an SDO bonus that is ~0) stay visible on top of each other instead of hiding
    for i, (cond, b) in enumerate(bands.items()):
        color = _color(cond, i)
        nmax = int(b["n"].max()) if len(b) else 0
        ax.plot(b["step"], b["mean"], color=color, label=f"{cond} (n={nmax})", linestyle=_STYLES[i % len(_STYLES)],
                linewidth=max(0.8, 2.4 - 0.6 * i))
        if sd and nmax > 1:
            ax.fill_between(b["step"], b["mean"] - b["sd"], b["mean"] + b["sd"], color=color, alpha=0.2)


# ------------------------------------------------------------------------------------------ Fig. 5
def fig_diagnostic(runs: pd.DataFrame, curves: pd.DataFrame | None = None, *,
                   conditions: Sequence[str] = CONDITIONS, title: str | None = None) -> Figure:
    """Fig. 5: the short diagnostic — (a) training return curves, (b) common-evaluator return bars;
    ``title`` replaces the figure's own (e.g. to name the stage)."""
    _require(runs, ["condition", "eval_return"], "Fig. 5 (diagnostic runs)")
    fig, (ax_a, ax_b) = _new_figure(10.0, 4.2, ncols=2)
    present = [c for c in conditions if c in set(runs["condition"])]
    present += [c for c in dict.fromkeys(runs["condition"]) if c not in present]
    if curves is not None and len(curves) and "train/mimic_return" in set(curves.get("metric", [])):
        bands = seed_bands(curves, "train/mimic_return")
        _band(ax_a, {c: bands[c] for c in present if c in bands})
        ax_a.legend(fontsize=8)
    else:
        ax_a.text(0.5, 0.5, "no training curves recorded", ha="center", va="center", transform=ax_a.transAxes)
    ax_a.set_xlabel("environment steps")
    ax_a.set_ylabel("training return (incl. SDO bonus)")
    ax_a.set_title("(a) training return")
    ax_a.grid(alpha=0.3)
    means, sds, ns = [], [], []
    for c in present:
        v = runs.loc[runs["condition"] == c, "eval_return"].dropna().to_numpy(float)
        means.append(float(v.mean()) if v.size else np.nan)
        sds.append(float(v.std(ddof=1)) if v.size > 1 else 0.0)
        ns.append(v.size)
    x = np.arange(len(present))
    bars = ax_b.bar(x, means, yerr=sds, color=[_color(c, i) for i, c in enumerate(present)], capsize=4)
    for rect, m in zip(bars, means):
        if np.isfinite(m):
            ax_b.annotate(f"{m:.3f}", (rect.get_x() + rect.get_width() / 2, m), ha="center", va="bottom",
                          fontsize=8, xytext=(0, 3), textcoords="offset points")
    finite = [m for m in means if np.isfinite(m)]
    if finite:
        lo, hi = min(finite), max(finite)
        pad = max(0.5, 0.15 * (hi - lo), 0.05 * abs(hi))
        ax_b.set_ylim(lo - pad, hi + pad)
    ax_b.set_xticks(x)
    ax_b.set_xticklabels([f"{c}\n(n={n})" for c, n in zip(present, ns)])
    ax_b.set_xlabel("condition")
    ax_b.set_ylabel("deterministic return (β_eval = 0)")
    ax_b.set_title("(b) common evaluator")
    ax_b.grid(axis="y", alpha=0.3)
    fig.suptitle(title or "Fig. 5  Ungated-prior diagnostic")
    return fig


# ------------------------------------------------------------------------------------------ Fig. 6
def _paired_panel(ax, wide: pd.DataFrame, baseline: str, treatment: str, ylabel: str, title: str) -> None:
    rng = np.random.default_rng(0)
    for i, (seed, row) in enumerate(wide.iterrows()):
        y = [row[baseline], row[treatment]]
        up = y[1] > y[0]
        ax.plot([0, 1], y, color="#2166ac" if up else "#b2182b", alpha=0.7, lw=1.2, marker="o", ms=4,
                label=None)
        ax.annotate(f"s{seed}", (1.02, y[1]), fontsize=7, va="center")
    for x, col in ((0, baseline), (1, treatment)):
        m = float(wide[col].mean())
        ax.scatter([x], [m], marker="D", s=80, color=_color(col), edgecolor="black", zorder=4,
                   label=f"{col} mean {m:.3f}")
    ax.plot([], [], color="#2166ac", label="seed pair (treatment higher)")
    if (wide[treatment] <= wide[baseline]).any():
        ax.plot([], [], color="#b2182b", label="seed pair (treatment not higher)")
    ax.set_xticks([0, 1])
    ax.set_xticklabels([baseline, treatment])
    ax.set_xlim(-0.35, 1.35)
    ax.set_xlabel("condition (same seed joined)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="best")


def paired_wide(runs: pd.DataFrame, metric: str, baseline: str = "baseline", treatment: str = "sdo") -> pd.DataFrame:
    """Seed-indexed table of ``metric`` with one column per condition, only seeds with both."""
    _require(runs, ["condition", "seed", metric], "paired table")
    sub = runs[runs["condition"].isin([baseline, treatment])].dropna(subset=[metric])
    wide = sub.pivot_table(index="seed", columns="condition", values=metric, aggfunc="mean")
    for c in (baseline, treatment):
        if c not in wide.columns:
            wide[c] = np.nan
    return wide[[baseline, treatment]].dropna().sort_index()


def fig_paired(runs: pd.DataFrame, *, baseline: str = "baseline", treatment: str = "sdo",
               stage: str | None = None) -> Figure:
    """Fig. 6: paired formal results, (a) deterministic return (b) episode length; a line per seed,
    diamonds for the condition means (``stage``: named in the title, for a stage other than formal)."""
    panels = [("eval_return", "deterministic MimicReward return", "(a) return"),
              ("eval_episode_length", "episode length (steps)", "(b) episode length")]
    panels = [p for p in panels if p[0] in runs.columns]
    if not panels:
        raise ValueError("Fig. 6 (formal runs): neither eval_return nor eval_episode_length present")
    fig, axes = _new_figure(5.0 * len(panels), 4.4, ncols=len(panels))
    drawn = 0
    for ax, (metric, ylabel, title) in zip(axes, panels):
        wide = paired_wide(runs, metric, baseline, treatment)
        if wide.empty:
            ax.text(0.5, 0.5, f"no complete {baseline}/{treatment} pairs", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_xlabel("condition")
            ax.set_ylabel(ylabel)
            ax.set_title(title)
            continue
        drawn += 1
        _paired_panel(ax, wide, baseline, treatment, ylabel, f"{title} — {len(wide)} paired seeds")
    if not drawn:
        raise ValueError(f"Fig. 6 (formal runs): no seed has both {baseline} and {treatment} results")
    fig.suptitle("Fig. 6  Paired formal results" + (f" ({stage})" if stage else ""))
    return fig


# -------------------------------------------------------------------------------- training curves
CURVE_METRICS = ("train/mimic_return", "train/sdo_bonus", "train/episode_length", "train/sps")
# per-step means of the reward's terms (sdo.control.ppo: each MimicReward term, the SDO bonus); the
# gate c and agreement a are logged beside them but are not paid, so the terms panel leaves them out
REWARD_TERM_PREFIX = "train/reward/"
REWARD_NOT_PAID = ("train/reward/c", "train/reward/a")
_TERM_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf",
                "#bcbd22", "#7f7f7f")


def reward_term_metrics(curves: pd.DataFrame) -> list[str]:
    """The ``train/reward/<term>`` metrics of ``curves`` that are paid to the policy (not c, a), in the
    order they appear; empty for stores written before the terms were logged."""
    if curves is None or not len(curves) or "metric" not in curves.columns:
        return []
    return [m for m in dict.fromkeys(curves["metric"])
            if isinstance(m, str) and m.startswith(REWARD_TERM_PREFIX) and m not in REWARD_NOT_PAID]


def _terms_panel(ax, curves: pd.DataFrame, terms: Sequence[str]) -> None:
    """One line per reward term (colour) and condition (dash), each the mean over seeds."""
    conds: list[str] = []
    for i, m in enumerate(terms):
        color = _TERM_COLORS[i % len(_TERM_COLORS)]
        for cond, b in seed_bands(curves, m).items():
            if cond not in conds:
                conds.append(cond)
            j = conds.index(cond)
            ax.plot(b["step"], b["mean"], color=color, linestyle=_STYLES[j % len(_STYLES)],
                    linewidth=max(0.8, 1.8 - 0.4 * j))
    handles = [Line2D([], [], color=_TERM_COLORS[i % len(_TERM_COLORS)], label=m[len(REWARD_TERM_PREFIX):])
               for i, m in enumerate(terms)]
    if len(conds) > 1:
        handles += [Line2D([], [], color="#4d4d4d", linestyle=_STYLES[j % len(_STYLES)], label=c)
                    for j, c in enumerate(conds)]
    ax.axhline(0.0, color="#999999", linewidth=0.6)
    ax.legend(handles=handles, fontsize=6, ncol=2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("per-step reward (mean over seeds)")
    ax.set_title("reward terms (what the policy is paid for)")
    ax.grid(alpha=0.3)


def fig_training_curves(curves: pd.DataFrame, *, title: str = "Training curves (mean ± sd over seeds)",
                        metrics: Sequence[str] | None = None, reward_terms: bool = True) -> Figure:
    """One panel per training metric, a line per condition with a mean ± sd band over seeds; and, when
    ``curves`` holds ``train/reward/<term>`` metrics (``reward_terms``), a last panel of the per-step
    mean of each reward term (MimicReward's terms, the action penalty negative, and the SDO bonus)."""
    _require(curves, ["step", "metric", "value", "seed", "condition"], "training curves")
    have = list(dict.fromkeys(curves["metric"]))
    terms = reward_term_metrics(curves) if reward_terms else []
    if metrics is None:
        plain = [m for m in have if not str(m).startswith(REWARD_TERM_PREFIX)]
        metrics = [m for m in CURVE_METRICS if m in have] or plain[:4]
    metrics = [m for m in metrics if m in have]
    if not metrics and not terms:
        raise ValueError(f"training curves: none of the metrics present; have {have}")
    ncols = len(metrics) + bool(terms)
    fig, axes = _new_figure(4.2 * ncols, 3.8, ncols=ncols)
    for ax, m in zip(axes, metrics):
        _band(ax, seed_bands(curves, m))
        ax.set_xlabel("environment steps")
        ax.set_ylabel(m.split("/", 1)[-1].replace("_", " "))
        ax.set_title(m)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if terms:
        _terms_panel(axes[-1], curves, terms)
    fig.suptitle(title)
    return fig


def fig_paired_spread(spreads: Mapping[str, pd.DataFrame], *, metric: str = "train/mimic_return",
                      window: int = 10) -> Figure:
    """Two panels along training, a line per stage: (a) the sd over seeds of the paired difference
    (sdo - baseline) of ``metric``, (b) its mean. ``spreads``: {stage: analysis.replication.paired_spread
    output}; stages with no rows are left out. A line holds the steps where all of its stage's seeds
    are logged (the most it has anywhere): where some seeds have trained further than the others (a
    stage cut while it wrote its checkpoints), the tail of a few seeds is another sample."""
    have = {k: v for k, v in spreads.items() if v is not None and len(v)}
    if not have:
        raise ValueError("paired spread: no stage has two seeds with both arms logged")
    fig, (a, b) = _new_figure(10.0, 3.8, ncols=2)
    for i, (stage, df) in enumerate(have.items()):
        full = int(df["n"].max())
        df = df[df["n"] == full]
        label = f"{stage} ({full} seeds)"
        a.plot(df["step"], df["sd"], color=f"C{i}", lw=1.4, label=label)
        b.plot(df["step"], df["mean"], color=f"C{i}", lw=1.4, label=label)
    b.axhline(0.0, color="k", lw=0.6)
    short = metric.split("/", 1)[-1].replace("_", " ")
    a.set_title(f"(a) sd over seeds of sdo − baseline, {short}")
    b.set_title(f"(b) mean over seeds of sdo − baseline, {short}")
    for ax in (a, b):
        ax.set_xlabel("environment steps")
        ax.set_ylabel(f"{short} (mean of the last {window} updates)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Paired differences along training: where a stage's bonus is ~0, this is execution noise")
    return fig


# ------------------------------------------------------------------------------------------ saving
def save_figure(fig: Figure, path_stem: str | os.PathLike, formats: Sequence[str] = ("png", "pdf"),
                dpi: int = 150) -> list[Path]:
    """Save ``fig`` as ``<stem>.<fmt>`` for each format, atomically (``sdo.io.atomic_write``)."""
    stem = Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for fmt in formats:
        target = stem.with_suffix("." + fmt)
        meta = {"CreationDate": None} if fmt == "pdf" else None
        atomic_write(target, lambda f, fmt=fmt, meta=meta: fig.savefig(f, format=fmt, dpi=dpi, metadata=meta),
                     suffix="." + fmt)
        out.append(target)
    return out
