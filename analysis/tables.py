"""The paper's tables (Tables 3-5) as DataFrames, with CSV / Markdown / HTML writers."""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from sdo.io import atomic_write

__all__ = [
    "table3_roles",
    "table4_settings",
    "table5_paired",
    "to_markdown",
    "write_table",
    "atomic_write_text",
]

ROLE_TEXT = {
    "pretrain": ("High-level pretraining",
                 "Learn shared temporal structure and predictive dynamics from many expert trajectories"),
    "calibration": ("Expert calibration", "Fix state scales, latent statistics and robust energy quantiles"),
    "validation": ("Validation", "Select SDO reward parameters and analyse the energy-prediction association"),
    "formal": ("Formal control study", "Paired multi-seed baseline versus SDO training on the formal reference"),
}


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write text to ``path`` atomically, readable as a plain ``open()`` would leave it (``sdo.io``)."""
    return atomic_write(path, text)


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_cell(x) for x in v)
    return str(v).replace("|", "\\|").replace("\n", " ")


def to_markdown(df: pd.DataFrame, floatfmt: Mapping[str, str] | None = None) -> str:
    """GitHub-flavoured Markdown table (no tabulate dependency)."""
    floatfmt = floatfmt or {}
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, row in df.iterrows():
        cells = []
        for c in df.columns:
            v = row[c]
            if str(c) in floatfmt and isinstance(v, (float, np.floating)) and not np.isnan(v):
                cells.append(format(float(v), floatfmt[str(c)]))
            else:
                cells.append(_cell(v.item() if isinstance(v, np.generic) else v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_table(df: pd.DataFrame, stem: str | os.PathLike, floatfmt: Mapping[str, str] | None = None) -> list[Path]:
    """Write ``<stem>.csv`` and ``<stem>.md`` atomically."""
    stem = Path(stem)
    return [
        atomic_write_text(stem.with_suffix(".csv"), df.to_csv(index=False)),
        atomic_write_text(stem.with_suffix(".md"), to_markdown(df, floatfmt)),
    ]


# ------------------------------------------------------------------------------------------ Table 3
def table3_roles(roles: pd.DataFrame) -> pd.DataFrame:
    """Table 3: data roles.  Input columns ``role, clips, windows`` (clips: a count or a list of names)."""
    if roles is None or len(roles) == 0:
        raise ValueError("Table 3 (roles): no data")
    missing = [c for c in ("role", "clips", "windows") if c not in roles.columns]
    if missing:
        raise ValueError(f"Table 3 (roles): missing column(s) {missing}; has {list(roles.columns)}")
    order = {k: i for i, k in enumerate(ROLE_TEXT)}
    rows = []
    for _, r in sorted(roles.iterrows(), key=lambda kv: order.get(str(kv[1]["role"]), 99)):
        clips = r["clips"]
        if isinstance(clips, str) and not clips.strip().lstrip("-").isdigit():  # names, space/comma separated
            clips = [c for c in clips.replace(",", " ").split() if c]
        if isinstance(clips, (list, tuple, np.ndarray)):
            names = [str(c) for c in clips]
            n_clips, clip_names = len(names), ", ".join(names)
        else:
            n_clips, clip_names = clips, ""
        stage, text = ROLE_TEXT.get(str(r["role"]), (str(r["role"]), ""))
        windows = r["windows"]
        rows.append({
            "stage": stage,
            "role": text,
            "clips": int(n_clips) if pd.notna(n_clips) else None,
            "windows": int(windows) if pd.notna(windows) else None,
            "clip_names": clip_names,
        })
    out = pd.DataFrame(rows)
    if (out["clip_names"] == "").all():
        out = out.drop(columns="clip_names")
    return out


# ------------------------------------------------------------------------------------------ Table 4
def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out += _flatten(v, key + ".")
        else:
            out.append((key, v))
    return out


def table4_settings(settings: Mapping[str, Any]) -> pd.DataFrame:
    """Table 4: PPO and SDO settings as run.  ``settings`` is ``{"ppo": {...}, "sdo": {...}, ...}``
    (any section dicts; nested dicts are flattened with dots) or a flat dict (one "settings" section)."""
    if not settings:
        raise ValueError("Table 4 (settings): no data")
    sections = {k: v for k, v in settings.items() if isinstance(v, Mapping)}
    flat = {k: v for k, v in settings.items() if not isinstance(v, Mapping)}
    rows = []
    for sec, d in sections.items():
        for k, v in _flatten(d):
            rows.append({"section": sec.upper() if len(sec) <= 4 else sec, "parameter": k, "value": _cell(v)})
    for k, v in flat.items():
        rows.append({"section": "settings", "parameter": k, "value": _cell(v)})
    return pd.DataFrame(rows, columns=["section", "parameter", "value"])


# ------------------------------------------------------------------------------------------ Table 5
def table5_paired(wide: pd.DataFrame, baseline: str = "baseline", treatment: str = "sdo",
                  decimals: int = 4) -> pd.DataFrame:
    """Table 5: per-seed paired values, difference, relative difference (%) and a mean row.

    ``wide`` is indexed by seed with columns ``baseline`` and ``treatment``.  The mean row's relative
    difference is mean(d) / |mean(baseline)| * 100, as printed in the paper's Table 5.
    """
    if wide is None or wide.empty:
        raise ValueError("Table 5: no paired seeds")
    b = wide[baseline].to_numpy(float)
    t = wide[treatment].to_numpy(float)
    d = t - b
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(b != 0, d / np.abs(b) * 100.0, np.nan)
    rows = [{"seed": str(s), baseline: bb, treatment: tt, "difference": dd, "relative_difference_pct": rr}
            for s, bb, tt, dd, rr in zip(wide.index, b, t, d, rel)]
    mb = float(b.mean())
    rows.append({"seed": "Mean", baseline: mb, treatment: float(t.mean()), "difference": float(d.mean()),
                 "relative_difference_pct": float(d.mean()) / abs(mb) * 100.0 if mb != 0 else np.nan})
    out = pd.DataFrame(rows)
    num = [baseline, treatment, "difference", "relative_difference_pct"]
    out[num] = out[num].astype(float).round(decimals)
    return out


# --------------------------------------------------------------------------- policy vs zero torque
ZERO_COLS = ("eval_return", "zero_action_return", "eval_episode_length", "zero_action_episode_length")


def table_zero_action(runs: pd.DataFrame, decimals: int = 3) -> pd.DataFrame:
    """Each finished control run's evaluation next to a zero-torque policy's on the same starts.

    One row per (stage, condition) with the number of runs, the means of the policy's and the
    zero-torque policy's deterministic return and episode length (the common evaluator, beta_eval = 0),
    the return ratio mean(policy) / mean(zero torque), and how many runs beat zero torque on return.
    Runs without a zero-torque score (older stores) are left out. Raises ``ValueError`` when no run has
    both numbers.
    """
    need = ["stage", "condition", *ZERO_COLS]
    missing = [c for c in need if c not in runs.columns]
    if missing:
        raise ValueError(f"zero-action table: runs lack column(s) {missing}")
    df = runs[need].copy()
    for c in ZERO_COLS:
        df[c] = pd.to_numeric(df[c], errors="coerce")
    df = df.dropna(subset=["eval_return", "zero_action_return"])
    if df.empty:
        raise ValueError("zero-action table: no finished run has both an evaluation and a zero-torque score")
    rows = []
    for (stage, cond), g in df.groupby(["stage", "condition"], sort=False):
        pr, zr = g["eval_return"].to_numpy(float), g["zero_action_return"].to_numpy(float)
        rows.append({"stage": stage, "condition": cond, "runs": int(len(g)),
                     "eval_return": float(pr.mean()), "zero_action_return": float(zr.mean()),
                     "return_ratio": float(pr.mean() / zr.mean()) if zr.mean() != 0 else np.nan,
                     "runs_above_zero_action": int(np.sum(pr > zr)),
                     "eval_episode_length": float(g["eval_episode_length"].mean()),
                     "zero_action_episode_length": float(g["zero_action_episode_length"].mean())})
    out = pd.DataFrame(rows)
    num = ["eval_return", "zero_action_return", "return_ratio", "eval_episode_length", "zero_action_episode_length"]
    out[num] = out[num].astype(float).round(decimals)
    return out


def table_forecast(fc: pd.DataFrame) -> pd.DataFrame:
    """Forecast baselines wide: one row per (model, split, horizon), one MSE column per forecast."""
    need = {"model", "split", "horizon", "forecast", "mse"}
    if not need <= set(fc.columns):
        raise ValueError(f"forecast_baselines: missing column(s) {sorted(need - set(fc.columns))}")
    if "part" in fc.columns:
        fc = fc[fc["part"] == "all"]
    wide = fc.pivot_table(index=["model", "split", "horizon"], columns="forecast", values="mse", aggfunc="first")
    order = [c for c in ("refined", "coarse", "hold_last", "constant_velocity", "linear") if c in wide.columns]
    wide = wide[order].reset_index()
    wide.columns.name = None
    return wide.sort_values(["model", "split", "horizon"]).reset_index(drop=True)
