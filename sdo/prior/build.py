"""Trajectory-bound prior (Sec. 3.5, Algorithm 1): one stored entry per reference timestep.

For a reference x_0..x_{T-1} (physical units) and each t >= n_hist, only ``x_{t-n_hist}..x_{t-1}``
(normalised with the predictor's own statistics) go into the frozen predictor. Entry t stores:

* ``target_qpos[t]``, ``target_qvel[t]``: the first refined future frame ``X_hat_t[0]``,
  de-normalised to physical units and split at nq; every quaternion block is renormalised to unit
  length (sign kept);
* ``E_lat[t]`` (Eq. 11) and ``E_ref[t]`` (Eq. 13), with the frozen calibration's statistics/quantiles;
* ``valid[t]``: False for t < n_hist and for any entry whose target or energies are non-finite.
  Invalid entries are zeroed: targets 0 except quaternion blocks, which are set to the identity
  (1, 0, 0, 0) so the reward's quaternion normalisation stays finite before masking; energies 0.

Also stored: the state scales ``s_q``, ``s_qd`` (the calibration's state std, Eqs. 15-16), the
reference's name and length, the predictor's fingerprints, the calibration's sha256, and a layout
fingerprint (nq, nv, quat_blocks, joint names). ``load_prior(path, layout)`` refuses a prior whose
layout differs from the model it is loaded for.

All timesteps go through the model in one batched, jitted call (fixed-size chunks).
"""
from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np

from sdo.model.forecast import EVAL_ANCHOR, predictor_forecast, world_histories
from sdo.model.train import PredictorBundle
from sdo.model.windows import clip_states
from sdo.prior.artifacts import ArtifactError, read_npz, write_npz
from sdo.prior.calibrate import Calibration
from sdo.prior.types import PRIOR_ARRAYS, Prior

KIND, FORMAT = "prior", "sdo.prior/1"
_ARRAYS = PRIOR_ARRAYS


def layout_fingerprint(layout: Any) -> str:
    """sha256 of (nq, nv, quat_blocks, joint_names) of a ``Layout`` (or anything with those attributes)."""
    blob = json.dumps({"nq": int(layout.nq), "nv": int(layout.nv),
                       "quat_blocks": np.asarray(layout.quat_blocks, int).reshape(-1, 4).tolist(),
                       "joint_names": [str(n) for n in layout.joint_names]}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _describe(layout: Any) -> str:
    return (f"nq={layout.nq}, nv={layout.nv}, quat_blocks={np.asarray(layout.quat_blocks).reshape(-1, 4).tolist()}, "
            f"{len(layout.joint_names)} joints")


def build_prior(reference: Any, layout: Any, bundle: PredictorBundle, calib: Calibration, name: str = "") -> Prior:
    """Algorithm 1's offline part for one reference: a (T, D) state, (qpos, qvel) or ``Trajectory``."""
    x = clip_states(reference, f"reference {name!r}")
    nq, nv = int(layout.nq), int(layout.nv)
    T, D = x.shape
    if D != nq + nv or D != bundle.state_dim or len(calib.state_std) != D:
        raise ValueError(f"build_prior: reference {name!r} has state dimension {D}; layout nq+nv={nq + nv}, "
                         f"predictor {bundle.state_dim}, calibration {len(calib.state_std)}")
    if (calib.predictor_fingerprint, calib.predictor_params_sha256) != (bundle.fingerprint, bundle.params_sha256):
        raise ValueError("build_prior: the calibration was made for a different predictor")
    qb = np.asarray(layout.quat_blocks, int).reshape(-1, 4)
    N = bundle.cfg.n_hist
    target = np.zeros((T, D))
    E_lat, E_ref = np.zeros(T), np.zeros(T)
    valid = np.zeros(T, bool)
    if T > N:
        ts, H, off = world_histories(x, N)  # only states t-N..t-1, root x, y relative to t-1
        out = predictor_forecast(bundle, H, off)
        first = out["refined"][:, 0, :].copy()
        first[:, list(EVAL_ANCHOR)] += off  # back to the reference's ground-plane frame
        for blk in qb:
            first[:, blk] /= np.linalg.norm(first[:, blk], axis=1, keepdims=True)
        el = np.asarray(calib.E_lat(out["z"].astype(np.float64)))
        er = np.asarray(calib.E_ref(out["refined_n"].astype(np.float64), out["coarse_n"].astype(np.float64)))
        ok = np.all(np.isfinite(first), axis=1) & np.isfinite(el) & np.isfinite(er)
        target[ts], E_lat[ts], E_ref[ts], valid[ts] = first, el, er, ok
    target[~valid] = 0.0
    for blk in qb:
        target[~valid, blk[0]] = 1.0
    E_lat[~valid] = 0.0
    E_ref[~valid] = 0.0
    meta = {"reference": name, "T": int(T), "n_hist": int(N), "n_valid": int(valid.sum()),
            "layout_fingerprint": layout_fingerprint(layout), "layout": _describe(layout),
            "predictor_fingerprint": bundle.fingerprint, "predictor_params_sha256": bundle.params_sha256,
            "calibration_sha256": calib.sha256}
    return Prior(target[:, :nq], target[:, nq:], E_lat, E_ref, valid, np.asarray(calib.state_std[:nq], np.float64),
                 np.asarray(calib.state_std[nq:], np.float64), meta)


def save_prior(prior: Prior, path) -> str:
    """Write the checksummed prior artifact atomically; returns its sha256."""
    arrays = {k: getattr(prior, k) for k in _ARRAYS}
    return write_npz(path, arrays, dict(prior.meta), KIND, FORMAT)


def load_prior(path, layout: Any) -> Prior:
    """Load and verify a prior; refuse it unless its layout (nq, nv, quaternion blocks, joint order) is ``layout``'s."""
    arrays, meta = read_npz(path, KIND, FORMAT)
    missing = [k for k in _ARRAYS if k not in arrays]
    if missing:
        raise ArtifactError(f"{path}: prior artifact lacks {missing}")
    want = layout_fingerprint(layout)
    if meta.get("layout_fingerprint") != want:
        raise ArtifactError(f"{path}: prior layout ({meta.get('layout')}) does not match the model's "
                            f"({_describe(layout)}): quaternion blocks or joint order differ")
    p = Prior(**{k: arrays[k] for k in _ARRAYS}, meta=meta)
    T = p.T
    if p.target_qpos.shape != (T, int(layout.nq)) or p.target_qvel.shape != (T, int(layout.nv)):
        raise ArtifactError(f"{path}: prior arrays have shapes {p.target_qpos.shape}, {p.target_qvel.shape} "
                            f"inconsistent with the layout")
    return p
