"""The trajectory-bound prior of one reference (Algorithm 1's output), as a plain numpy record.

This module holds the type only (numpy, nothing else): the control layer and the tests build or read
priors without importing the predictor (``sdo.prior.build`` makes them, ``load_prior`` reads them).
``sdo.control.env.ImitationEnv`` takes a :class:`Prior` or any object with its array fields.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PRIOR_ARRAYS = ("target_qpos", "target_qvel", "E_lat", "E_ref", "valid", "s_q", "s_qd")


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

    @property
    def T(self) -> int:
        return len(self.valid)
