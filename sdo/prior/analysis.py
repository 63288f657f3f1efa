"""Energy-error analysis (Sec. 4.5, Sec. 5.1): does larger energy accompany larger prediction error?

Composite error of a predicted state ``x_hat = [q_hat, qd_hat]`` against the truth ``x = [q, qd]``
(physical units; s_q, s_qd the calibration's state scales, eps = 1e-6), mirroring Eqs. 15-17:

    e_pos = mean_{i in pos_idx} ((q_i - q_hat_i) / (s_q,i + eps))^2       (non-quaternion qpos)
    e_vel = mean_{i < nv}       ((qd_i - qd_hat_i) / (s_qd,i + eps))^2
    e_rot = mean_{blocks j}     2 arccos(min(1, |<u_j, u_hat_j>|))        (both quaternions normalised)
    e     = e_pos + e_vel + e_rot

The error at horizon h (1-based, 1 <= h <= M) of a window compares refined future frame h-1
(de-normalised with the predictor's statistics) with true future frame h-1, i.e. the state h steps
after the last history frame.

Per window the energies are E_lat (Eq. 11), E_ref (Eq. 13) and E_SDO = E_lat + lambda_ref E_ref
(Eq. 4). For each (horizon, energy) the table gives Spearman's rho over the windows and a percentile
bootstrap confidence interval: ``n_boot`` resamples of windows with replacement (the same resamples
for every energy and horizon, drawn from ``numpy.random.default_rng(seed)``), interval
[(1-level)/2, (1+level)/2] quantiles of the resampled rho.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
from scipy.stats import rankdata

from analysis.stats import MIN_BOOTSTRAP_BLOCKS, bootstrap_warning  # noqa: F401 - re-exported
from sdo import energy
from sdo.config import CalibrationConfig
from sdo.model.forecast import eval_windows, predictor_forecast
from sdo.model.train import PredictorBundle
from sdo.model.windows import clip_states
from sdo.prior.calibrate import Calibration
from sdo.reward import quat_angle

COLUMNS = ["horizon", "energy", "rho", "ci_low", "ci_high", "n", "blocks"]


def composite_error(pred, true, nq: int, quat_blocks, pos_idx, s_q, s_qd):
    """Composite error (module docstring) of states (..., nq+nv); returns shape ``pred.shape[:-1]``."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    if pred.shape != true.shape:
        raise ValueError(f"composite_error: pred {pred.shape} and true {true.shape} differ")
    pos_idx = np.asarray(pos_idx, int)
    qb = np.asarray(quat_blocks, int).reshape(-1, 4)
    s_q, s_qd = np.asarray(s_q, np.float64), np.asarray(s_qd, np.float64)
    e_pos = np.mean(((true[..., pos_idx] - pred[..., pos_idx]) / (s_q[pos_idx] + energy.EPS)) ** 2, axis=-1) \
        if len(pos_idx) else 0.0
    e_vel = np.mean(((true[..., nq:] - pred[..., nq:]) / (s_qd + energy.EPS)) ** 2, axis=-1)
    if len(qb):
        e_rot = np.mean(quat_angle(true[..., qb], pred[..., qb]), axis=-1)  # (..., blocks, 4) -> (...)
    else:
        e_rot = 0.0
    return e_pos + e_vel + e_rot


def _spearman_rows(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman rho of each row pair of x, y (R, n), average ranks for ties; NaN for a constant row."""
    rx, ry = rankdata(x, axis=-1), rankdata(y, axis=-1)
    rx = rx - rx.mean(axis=-1, keepdims=True)
    ry = ry - ry.mean(axis=-1, keepdims=True)
    den = np.sqrt(np.sum(rx * rx, axis=-1) * np.sum(ry * ry, axis=-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, np.sum(rx * ry, axis=-1) / np.where(den > 0, den, 1.0), np.nan)


def block_bootstrap_indices(groups, n_boot: int, block: int, seed: int) -> np.ndarray:
    """Moving-block bootstrap resamples (n_boot, n) of windows labelled by clip ``groups`` (n,).

    Neighbouring windows of a clip share history and future frames, so resampling single windows
    treats serially correlated windows as independent and gives too-narrow intervals. Here each clip's
    windows (in their order) are resampled separately, by concatenating ``ceil(n_c / block)`` blocks of
    ``block`` consecutive windows with uniformly drawn starts, cut to the clip's ``n_c`` (a clip shorter
    than a block is one block): the resample keeps every clip's share and the within-block dependence.
    ``block = 1`` is the ordinary per-window bootstrap stratified by clip.
    """
    groups = np.asarray(groups)
    if block < 1:
        raise ValueError(f"block_bootstrap_indices: block must be >= 1, got {block}")
    rng = np.random.default_rng(seed)
    cols = []
    for g in list(dict.fromkeys(groups.tolist())):
        idx = np.flatnonzero(groups == g)
        n = len(idx)
        b = min(block, n)
        k = int(np.ceil(n / b))
        starts = rng.integers(0, n - b + 1, size=(n_boot, k))
        pos = (starts[:, :, None] + np.arange(b)[None, None, :]).reshape(n_boot, -1)[:, :n]
        cols.append(idx[pos])
    return np.concatenate(cols, axis=1)


def bootstrap_blocks(groups, block: int) -> int:
    """The fewest blocks any clip's resample is made of (:func:`block_bootstrap_indices`)."""
    groups = np.asarray(groups)
    counts = [int(np.sum(groups == g)) for g in dict.fromkeys(groups.tolist())]
    return min(int(np.ceil(n / min(block, n))) for n in counts)


def spearman_table(
    energies: Mapping[str, np.ndarray], errors: Mapping[int, np.ndarray], n_boot: int = 1000, seed: int = 0,
    level: float = 0.95, chunk: int = 100, groups=None, block: int = 1,
) -> pd.DataFrame:
    """Spearman rho of every energy against the error at every horizon, with bootstrap CIs.

    ``energies``: name -> (n,) per-window energy; ``errors``: horizon -> (n,) per-window error.
    Without ``groups`` the CI resamples windows independently; with ``groups`` (clip label per window,
    windows in clip order) it is the block bootstrap of :func:`block_bootstrap_indices` with ``block``.
    Returns a DataFrame with columns ``horizon, energy, rho, ci_low, ci_high, n, blocks`` (``blocks``:
    the fewest blocks of any clip's resample, :func:`bootstrap_blocks`; ``n`` for the per-window one).
    """
    ns = {len(np.asarray(v)) for v in list(energies.values()) + list(errors.values())}
    if len(ns) != 1:
        raise ValueError(f"spearman_table: energies and errors have different window counts {sorted(ns)}")
    n = ns.pop()
    if n < 3:
        raise ValueError(f"spearman_table: need at least 3 windows, got {n}")
    if n_boot < 1:
        raise ValueError(f"spearman_table: n_boot must be >= 1, got {n_boot}")
    if groups is None:
        idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
        blocks = n
    else:
        if len(groups) != n:
            raise ValueError(f"spearman_table: {len(groups)} group labels for {n} windows")
        idx = block_bootstrap_indices(groups, n_boot, block, seed)
        blocks = bootstrap_blocks(groups, block)
    rows = []
    for h in sorted(errors):
        err = np.asarray(errors[h], np.float64)
        for name, e in energies.items():
            e = np.asarray(e, np.float64)
            rho = float(_spearman_rows(e[None], err[None])[0])
            boots = np.concatenate([_spearman_rows(e[idx[i:i + chunk]], err[idx[i:i + chunk]])
                                    for i in range(0, n_boot, chunk)])
            boots = boots[np.isfinite(boots)]
            lo, hi = (np.quantile(boots, [(1 - level) / 2, (1 + level) / 2]) if len(boots) else (np.nan, np.nan))
            rows.append({"horizon": int(h), "energy": name, "rho": rho, "ci_low": float(lo), "ci_high": float(hi),
                         "n": int(n), "blocks": int(blocks)})
    return pd.DataFrame(rows, columns=COLUMNS)


def window_energies_and_errors(
    clips: Sequence[Any], layout: Any, bundle: PredictorBundle, calib: Calibration, lambda_ref: float,
    horizons: Sequence[int],
) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray]]:
    """Per-window energies (E_SDO, E_lat, E_ref) and composite errors per horizon, over all windows of ``clips``."""
    c = bundle.cfg
    bad = [h for h in horizons if not 1 <= h <= c.n_fut]
    if bad:
        raise ValueError(f"energy-error analysis: horizons {bad} outside 1..{c.n_fut}")
    states = [clip_states(x, f"validation clip {i}") for i, x in enumerate(clips)]
    H, Y_phys, off = eval_windows(states, c.n_hist, c.n_fut)
    if len(H) < 3:
        raise ValueError(f"energy-error analysis: validation clips give {len(H)} windows; need at least 3")
    out = predictor_forecast(bundle, H, off)
    e_lat = np.asarray(calib.E_lat(out["z"].astype(np.float64)))
    e_ref = np.asarray(calib.E_ref(out["refined_n"].astype(np.float64), out["coarse_n"].astype(np.float64)))
    energies = {"E_SDO": np.asarray(energy.joint_energy(e_lat, e_ref, lambda_ref)), "E_lat": e_lat, "E_ref": e_ref}
    nq = int(layout.nq)
    s_q, s_qd = calib.state_std[:nq], calib.state_std[nq:]
    pos_idx = getattr(layout, "pos_idx", None)
    if pos_idx is None:
        qb = set(np.asarray(layout.quat_blocks, int).ravel().tolist())
        pos_idx = [i for i in range(nq) if i not in qb]
    errors = {}
    for h in horizons:
        pred = out["refined"][:, h - 1, :]
        errors[int(h)] = composite_error(pred, Y_phys[:, h - 1, :], nq, layout.quat_blocks, pos_idx, s_q, s_qd)
    return energies, errors


def window_clip_labels(clips: Sequence[Any], n_hist: int, n_fut: int, names: Sequence[str] | None = None) -> np.ndarray:
    """The clip name (or index) of every window of :func:`window_energies_and_errors`, in its order."""
    from sdo.model.windows import window_counts  # noqa: PLC0415

    names = list(names) if names is not None else [getattr(c, "name", str(i)) for i, c in enumerate(clips)]
    counts = window_counts([clip_states(c) for c in clips], n_hist, n_fut)
    return np.asarray([n for n, k in zip(names, counts) for _ in range(k)], dtype=object)


def energy_error_tables(
    clips: Sequence[Any], layout: Any, bundle: PredictorBundle, calib: Calibration, lambda_ref: float,
    cfg: CalibrationConfig, names: Sequence[str] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Sec. 4.5's table pooled over the validation clips *and* within each clip (issue 18).

    Both use the block bootstrap (:func:`block_bootstrap_indices`, block ``cfg.bootstrap_block`` or the
    horizon M when 0). Pooled rho mixes between-clip differences (a clip both harder and further from
    the calibration statistics) with within-clip association; the per-clip rows separate them.
    Returns ``(pooled, within)``: ``horizon, energy, rho, ci_low, ci_high, n`` and the same with ``clip``.
    """
    energies, errors = window_energies_and_errors(clips, layout, bundle, calib, lambda_ref, cfg.horizons)
    labels = window_clip_labels(clips, bundle.cfg.n_hist, bundle.cfg.n_fut, names)
    block = int(cfg.bootstrap_block) or int(bundle.cfg.n_fut)
    pooled = spearman_table(energies, errors, cfg.bootstrap_resamples, cfg.bootstrap_seed, groups=labels,
                            block=block)
    parts = []
    for clip in list(dict.fromkeys(labels.tolist())):
        m = labels == clip
        if m.sum() < 3:
            continue
        t = spearman_table({k: v[m] for k, v in energies.items()}, {h: v[m] for h, v in errors.items()},
                           cfg.bootstrap_resamples, cfg.bootstrap_seed, groups=labels[m], block=block)
        t.insert(0, "clip", clip)
        parts.append(t)
    within = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=["clip"] + COLUMNS)
    return pooled, within


def energy_error_table(
    clips: Sequence[Any], layout: Any, bundle: PredictorBundle, calib: Calibration, lambda_ref: float,
    cfg: CalibrationConfig,
) -> pd.DataFrame:
    """Sec. 4.5's table on the validation clips: ``horizon, energy, rho, ci_low, ci_high, n``."""
    energies, errors = window_energies_and_errors(clips, layout, bundle, calib, lambda_ref, cfg.horizons)
    return spearman_table(energies, errors, cfg.bootstrap_resamples, cfg.bootstrap_seed)
