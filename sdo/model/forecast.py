"""Forecasts of the future M frames from the last N history frames: trivial baselines and the predictor,
all in one evaluation frame, and their per-horizon, per-part errors (issue 18).

Evaluation frame. A window's states are taken relative to its last history frame's root x, y (the
predictor's ``anchor_xy``), *not* rotated, in physical units; the error of a forecast is measured
after normalising with fixed statistics ``(mean, std)`` (the pretraining windows' per-dimension mean
and std in that frame, :func:`eval_stats`), so every forecast -- baseline or predictor of any
configuration -- is scored in the same space, the space of the coarse loss (Eq. 7).

Forecasts (each returns physical futures (B, M, D) in the evaluation frame; H is (B, N, D)):

* :func:`hold_last`: ``x_hat_{t-1+h} = x_{t-1}`` for every horizon h = 1..M;
* :func:`constant_velocity`: qpos extrapolated with the last finite-difference velocity,
  ``q_hat_{t-1+h} = q_{t-1} + h (q_{t-1} - q_{t-2})`` (quaternion blocks renormalised), qvel held,
  ``qd_hat = qd_{t-1}``: exact on a clip whose qpos moves at a constant rate;
* :func:`fit_linear` / :func:`linear_forecast`: ridge regression (closed form) of the normalised
  future residual ``Y - x_{t-1}`` on the normalised, flattened history and a bias, fitted on the
  pretraining training windows;
* :func:`predictor_forecast`: the frozen predictor (coarse and refined), its inputs built from the
  evaluation-frame history as in training (heading frame if the predictor uses one), its outputs
  mapped back to the evaluation frame.

Parts of the state (:func:`state_parts`): root position (qpos 0:3), root orientation (the root
quaternion, qpos 3:7), joint angles (the other qpos), velocities (all qvel), and ``all``.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from sdo.model.linear import fit_ridge_residual, ridge_forecast
from sdo.model.train import param_count, predict_chunked
from sdo.model.windows import (STD_FLOOR, anchor_windows, denormalise, heading_windows, make_windows, normalise,
                               nq_of_state_dim, rotate_yaw, split_windows, window_counts)

EVAL_ANCHOR = (0, 1)
FORECASTS = ("refined", "coarse", "hold_last", "constant_velocity", "linear")


def state_parts(nq: int, D: int, quat_blocks=((3, 4, 5, 6),)) -> dict[str, np.ndarray]:
    """Index sets of the state's parts: root_pos, root_rot, joints, velocities, all."""
    qb = set(np.asarray(quat_blocks, int).ravel().tolist())
    return {"root_pos": np.array([0, 1, 2]), "root_rot": np.array([3, 4, 5, 6]),
            "joints": np.array([i for i in range(7, nq) if i not in qb]), "velocities": np.arange(nq, D),
            "all": np.arange(D)}


def eval_windows(clips: Sequence[Any], n_hist: int, n_fut: int):
    """Physical windows ``(H, Y, off)`` of ``clips`` in the evaluation frame (root x, y relative to the
    last history frame), float64; ``off`` (B, 2) the subtracted offsets."""
    H, Y = make_windows(clips, n_hist, n_fut, dtype=np.float64)
    if len(H) == 0:
        return H, Y, np.zeros((0, 2))
    return anchor_windows(H, Y, EVAL_ANCHOR)


def eval_stats(clips: Sequence[Any], n_hist: int, n_fut: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (floored at STD_FLOOR) over every frame of every evaluation-frame window."""
    H, Y, _ = eval_windows(clips, n_hist, n_fut)
    if len(H) == 0:
        raise ValueError("eval_stats: the clips give no windows")
    x = np.concatenate([H.reshape(-1, H.shape[2]), Y.reshape(-1, Y.shape[2])])
    return x.mean(axis=0), np.maximum(x.std(axis=0), STD_FLOOR)


def hold_last(H, n_fut: int) -> np.ndarray:
    """Every future frame is the last history frame."""
    H = np.asarray(H, np.float64)
    return np.repeat(H[:, -1:, :], n_fut, axis=1)


def _renorm_quats(X, quat_blocks) -> np.ndarray:
    for blk in np.asarray(quat_blocks, int).reshape(-1, 4):
        n = np.linalg.norm(X[..., blk], axis=-1, keepdims=True)
        X[..., blk] = X[..., blk] / np.maximum(n, 1e-12)
    return X


def constant_velocity(H, n_fut: int, nq: int, quat_blocks=((3, 4, 5, 6),)) -> np.ndarray:
    """qpos moves on at its last finite-difference rate, qvel holds (module docstring)."""
    H = np.asarray(H, np.float64)
    if H.shape[1] < 2:
        raise ValueError("constant_velocity: needs at least 2 history frames")
    last, prev = H[:, -1, :], H[:, -2, :]
    h = np.arange(1, n_fut + 1, dtype=np.float64)[None, :, None]
    out = np.repeat(last[:, None, :], n_fut, axis=1)
    out[..., :nq] = last[:, None, :nq] + h * (last - prev)[:, None, :nq]
    return _renorm_quats(out, quat_blocks)


def fit_linear(H, Y, mean, std, alpha: float = 1.0) -> np.ndarray:
    """Ridge weights ``W`` (N D + 1, M D): normalised future residual on the normalised history
    (:func:`sdo.model.linear.fit_ridge_residual` on windows normalised with ``mean, std``)."""
    Hn, Yn = normalise(np.asarray(H, np.float64), mean, std), normalise(np.asarray(Y, np.float64), mean, std)
    if len(Hn) == 0:
        raise ValueError("fit_linear: no windows")
    return fit_ridge_residual(Hn, Yn, alpha)


def linear_forecast(W, H, mean, std, n_fut: int) -> np.ndarray:
    """Physical future of the ridge model :func:`fit_linear`."""
    return denormalise(ridge_forecast(W, normalise(np.asarray(H, np.float64), mean, std), n_fut), mean, std)


def model_inputs(H, bundle, off=None) -> tuple[np.ndarray, dict]:
    """Normalised predictor inputs from evaluation-frame physical histories, and the frame to undo.

    ``off`` (B, 2): the histories' root x, y offsets; needed only by a predictor without ``anchor_xy``
    (it sees absolute positions)."""
    c = bundle.cfg
    H = np.array(H, dtype=np.float64, copy=True)
    frame: dict = {}
    if not c.anchor_xy:
        if off is None:
            raise ValueError("model_inputs: a predictor without anchor_xy needs the windows' root offsets")
        H[:, :, list(EVAL_ANCHOR)] += np.asarray(off)[:, None, :]
        frame["off"] = np.asarray(off)
    if c.heading_invariant:
        nq = nq_of_state_dim(H.shape[2])
        q_last = H[:, -1, 3:7].copy()
        H, _, psi = heading_windows(H, None, nq)
        frame = {"psi": psi, "nq": nq, "q_last": q_last}
    return normalise(H, bundle.state_mean, bundle.state_std).astype(np.float32), frame


def from_model_frame(X_norm, bundle, frame: dict) -> np.ndarray:
    """Physical evaluation-frame states from normalised model outputs (B, M, D)."""
    X = denormalise(np.asarray(X_norm, np.float64), bundle.state_mean, bundle.state_std)
    if frame.get("psi") is not None:
        X = rotate_yaw(X, frame["psi"], frame["nq"])
        # q ~ -q: give the forecast the sign of the history's last root quaternion (as in the data)
        sign = np.where(np.sum(X[:, :, 3:7] * frame["q_last"][:, None, :], axis=-1) < 0, -1.0, 1.0)
        X[:, :, 3:7] *= sign[..., None]
    if frame.get("off") is not None:
        X[:, :, list(EVAL_ANCHOR)] -= frame["off"][:, None, :]
    return X


def predictor_forecast(bundle, H, off=None) -> dict:
    """The frozen predictor on evaluation-frame histories: ``coarse``, ``refined`` (physical, evaluation
    frame), and the raw normalised outputs ``z``, ``coarse_n``, ``refined_n`` (for Eqs. 9-13)."""
    Hn, frame = model_inputs(H, bundle, off)
    out = predict_chunked(bundle.params, bundle.cfg, Hn)
    return {"coarse": from_model_frame(out["coarse"], bundle, frame),
            "refined": from_model_frame(out["refined"], bundle, frame),
            "z": out["z"], "coarse_n": out["coarse"], "refined_n": out["refined"]}


def world_histories(x, n_hist: int):
    """All histories of one reference (T, D) for t = n_hist..T-1 in the evaluation frame, with their
    root x, y offsets (add back to a forecast to return to the reference's frame)."""
    x = np.asarray(x, np.float64)
    ts = np.arange(n_hist, len(x))
    H = x[ts[:, None] + np.arange(-n_hist, 0)[None, :]]
    H, _, off = anchor_windows(H, None, EVAL_ANCHOR)
    return ts, H, off


def horizon_mse(pred, Y, mean, std, horizons: Sequence[int], parts: dict[str, np.ndarray]) -> list[dict]:
    """MSE in the normalised evaluation space of ``pred`` vs ``Y`` (B, M, D) at each (1-based) horizon
    and part: rows ``{horizon, part, mse, n}``."""
    P = normalise(np.asarray(pred, np.float64), mean, std)
    T = normalise(np.asarray(Y, np.float64), mean, std)
    rows = []
    for h in horizons:
        if not 1 <= h <= P.shape[1]:
            raise ValueError(f"horizon_mse: horizon {h} outside 1..{P.shape[1]}")
        e = (P[:, h - 1, :] - T[:, h - 1, :]) ** 2
        for part, idx in parts.items():
            rows.append({"horizon": int(h), "part": part, "mse": float(np.mean(e[:, idx])), "n": int(len(P))})
    return rows


def forecast_rows(H, Y, *, bundle, W, mean, std, horizons, nq: int, quat_blocks=((3, 4, 5, 6),),
                  off=None) -> list[dict]:
    """Every forecast of :data:`FORECASTS` on windows (H, Y): rows ``{forecast, horizon, part, mse, n}``."""
    M, D = Y.shape[1], Y.shape[2]
    parts = state_parts(nq, D, quat_blocks)
    preds = {}
    if bundle is not None:
        pf = predictor_forecast(bundle, H, off)
        preds["refined"], preds["coarse"] = pf["refined"], pf["coarse"]
    preds["hold_last"] = hold_last(H, M)
    preds["constant_velocity"] = constant_velocity(H, M, nq, quat_blocks)
    if W is not None:
        preds["linear"] = linear_forecast(W, H, mean, std, M)
    rows = []
    for name, p in preds.items():
        for r in horizon_mse(p, Y, mean, std, horizons, parts):
            rows.append({"forecast": name, **r})
    return rows


def model_label(cfg, state_dim: int) -> str:
    """A short name of a predictor configuration: ``table1`` at Table 1's sizes, else its sizes."""

    sizes = (cfg.d_model, cfg.heads, cfg.enc_layers, cfg.dec_layers, cfg.ff_dim, cfg.latent_dim, cfg.refine_steps)
    if sizes == (512, 8, 6, 6, 2048, 256, 20):
        base = "table1"
    else:
        base = f"d{cfg.d_model}-L{cfg.enc_layers}/{cfg.dec_layers}-ff{cfg.ff_dim}-z{cfg.latent_dim}-S{cfg.refine_steps}"
    n = param_count(cfg, state_dim)["total"]
    flags = "".join(f"+{f}" for f in ("residual", "heading_invariant") if getattr(cfg, f, False))
    if getattr(cfg, "residual", False) and getattr(cfg, "residual_base", "last") == "linear":
        flags += "+ridge_base"
    return f"{base}{flags} ({n / 1e6:.2f}M)"


def forecast_table(pretrain_clips: Sequence[Any], unseen_clips: Sequence[Any], bundle, *, horizons: Sequence[int],
                   nq: int, quat_blocks=((3, 4, 5, 6),), heldout_fraction: float | None = None,
                   split_seed: int | None = None, groups: Sequence[Any] | None = None, alpha: float = 1.0,
                   model: str | None = None):
    """The forecast-baseline table (issue 18) as a DataFrame with columns
    ``model, split, horizon, forecast, part, mse, n``.

    ``split = unseen``: every window of ``unseen_clips`` (clips no training stage saw). ``split =
    heldout``: the pretraining held-out blocks, re-derived with the pretraining's own
    ``split_windows(counts, heldout_fraction, split_seed, ..., groups)`` (skipped when
    ``heldout_fraction`` is None). The ridge baseline is fitted on the pretraining *training* windows
    (all windows when there is no split); scores use :func:`eval_stats` of the pretraining clips.
    """
    import pandas as pd  # noqa: PLC0415  local: pandas is slow to import; only this table needs it

    c = bundle.cfg if bundle is not None else None
    N, M = (c.n_hist, c.n_fut) if c is not None else (3, max(horizons))
    mean, std = eval_stats(pretrain_clips, N, M)
    H, Y, off = eval_windows(pretrain_clips, N, M)
    tr = np.arange(len(H))
    ho = np.zeros(0, np.int64)
    if heldout_fraction is not None:
        counts = window_counts(pretrain_clips, N, M)
        tr, ho = split_windows(counts, heldout_fraction, int(split_seed or 0), N, M, groups)
    W = fit_linear(H[tr], Y[tr], mean, std, alpha)
    label = model or (model_label(c, bundle.state_dim) if c is not None else "none")
    rows = []
    splits = []
    if len(unseen_clips):
        Hu, Yu, offu = eval_windows(unseen_clips, N, M)
        if len(Hu):
            splits.append(("unseen", Hu, Yu, offu))
    if len(ho):
        splits.append(("heldout", H[ho], Y[ho], off[ho]))
    for split, h, y, o in splits:
        for r in forecast_rows(h, y, bundle=bundle, W=W, mean=mean, std=std, horizons=horizons, nq=nq,
                               quat_blocks=quat_blocks, off=o):
            rows.append({"model": label, "split": split, **r})
    cols = ["model", "split", "horizon", "forecast", "part", "mse", "n"]
    return pd.DataFrame(rows, columns=cols)


def forecast_summary(table) -> dict:
    """Per split: does the refined future beat coarse and every baseline at every horizon (whole state)?
    ``{split: {"refined_beats_all": bool, "losses": ["h=.. vs ..", ...]}}``."""
    out = {}
    t = table[table["part"] == "all"]
    for split, g in t.groupby("split"):
        losses = []
        for h, gh in g.groupby("horizon"):
            m = dict(zip(gh["forecast"], gh["mse"]))
            if "refined" not in m:
                continue
            losses += [f"h={int(h)}: refined {m['refined']:.4g} >= {k} {v:.4g}" for k, v in m.items()
                       if k != "refined" and v <= m["refined"]]
        out[str(split)] = {"refined_beats_all": not losses and "refined" in set(g["forecast"]), "losses": losses}
    return out
