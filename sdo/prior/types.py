"""The trajectory-bound prior of one reference (Algorithm 1's output), as a plain numpy record.

This module holds the type only (numpy, nothing else): the control layer and the tests build or read
priors without importing the predictor (``sdo.prior.build`` makes them, ``load_prior`` reads them).
``sdo.control.env.ImitationEnv`` takes a :class:`Prior` or any object with its array fields
(:func:`as_prior` turns the latter into the former).

A :class:`Prior` is validated and masked once, when it is made (built, loaded or written by hand): the
arrays agree on the number of frames ``T``, the targets and energies are finite at the valid frames, the
state scales are finite and non-negative, and at the invalid frames the targets and energies are zero
(the root quaternion the identity), so no consumer has to check or mask again.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PRIOR_ARRAYS = ("target_qpos", "target_qvel", "E_lat", "E_ref", "valid", "s_q", "s_qd")
ROOT_QUAT_W = 3  # qpos index of the root quaternion's w (free joint first: x, y, z, w, x, y, z)


@dataclass(frozen=True, eq=False)
class Prior:
    target_qpos: np.ndarray  # (T, nq)
    target_qvel: np.ndarray  # (T, nv)
    E_lat: np.ndarray  # (T,)
    E_ref: np.ndarray  # (T,)
    valid: np.ndarray  # (T,) bool
    s_q: np.ndarray  # (nq,)
    s_qd: np.ndarray  # (nv,)
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        arr = {k: np.asarray(getattr(self, k)) for k in PRIOR_ARRAYS}
        arr["valid"] = arr["valid"].astype(bool)
        T = arr["valid"].shape[0] if arr["valid"].ndim == 1 else -1
        nq = arr["s_q"].shape[0] if arr["s_q"].ndim == 1 else -1
        nv = arr["s_qd"].shape[0] if arr["s_qd"].ndim == 1 else -1
        want = {"valid": (T,), "target_qpos": (T, nq), "target_qvel": (T, nv), "E_lat": (T,), "E_ref": (T,),
                "s_q": (nq,), "s_qd": (nv,)}
        for k, shp in want.items():
            if -1 in shp or arr[k].shape != shp:
                raise ValueError(f"Prior.{k}: shape {arr[k].shape}, expected {shp} (T frames from valid, "
                                 f"nq from s_q, nv from s_qd)")
        v = arr["valid"]
        for k in ("target_qpos", "target_qvel", "E_lat", "E_ref"):
            if not np.all(np.isfinite(arr[k][v])):
                raise ValueError(f"Prior.{k}: non-finite values at valid entries")
        for k in ("s_q", "s_qd"):
            if not np.all(np.isfinite(arr[k])) or np.any(arr[k] < 0):
                raise ValueError(f"Prior.{k}: state scales must be finite and non-negative")
        if not v.all():  # masked copies: the caller's arrays are left as they were
            for k in ("target_qpos", "target_qvel", "E_lat", "E_ref"):
                arr[k] = np.where(v.reshape((T,) + (1,) * (arr[k].ndim - 1)), arr[k], 0).astype(arr[k].dtype)
            if nq > ROOT_QUAT_W:
                arr["target_qpos"][~v, ROOT_QUAT_W] = 1
        for k, x in arr.items():
            object.__setattr__(self, k, x)

    @property
    def T(self) -> int:
        return len(self.valid)


def as_prior(p) -> Prior:
    """``p`` itself if it is a :class:`Prior`, else a :class:`Prior` of its array fields (validated and
    masked; ``ValueError`` naming the field otherwise)."""
    if isinstance(p, Prior):
        return p
    missing = [k for k in PRIOR_ARRAYS if not hasattr(p, k)]
    if missing:
        raise ValueError(f"Prior: object of type {type(p).__name__} lacks {missing}")
    return Prior(**{k: getattr(p, k) for k in PRIOR_ARRAYS}, meta=dict(getattr(p, "meta", {}) or {}))
