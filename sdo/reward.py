"""SDO reward interface: Eqs. 14-22 of the paper (pure functions; numpy or jax arrays).

Every function accepts numpy arrays (and then returns numpy) or jax arrays (and then returns jax,
traceable under ``jit``/``vmap``). Leading batch dimensions are allowed everywhere: the last axis of
``q_*`` is nq and of ``qd_*`` is nv.

The total training reward is Eq. 6, ``r_total = r_mimic + r_SDO``. :func:`sdo_bonus` returns *exact*
zeros (not ``0 * x``, which is NaN when ``x`` is) whenever ``beta == 0`` or the prior entry is invalid,
so a run with ``beta = 0`` is bit-identical to the baseline (checked in ``tests/test_control_ppo.py``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from sdo.energy import reliability  # Eq. 14 is sdo.energy's; re-exported with the reward terms

EPS = 1e-6  # the epsilon of Eqs. 15-16

__all__ = [
    "EPS",
    "state_distance",
    "agreement",
    "sdo_bonus",
    "quat_angle",
    "reliability",
    "total_reward",
]


def _xp(*arrays: Any):
    """numpy for numpy/python inputs, jax.numpy as soon as any input is a jax array or tracer."""
    try:
        import jax  # local: JAX only for JAX inputs (numpy callers stay JAX-free)

        if any(isinstance(a, jax.Array) for a in arrays):
            import jax.numpy as jnp  # local: as above

            return jnp
    except ImportError:  # pragma: no cover - jax is a project dependency
        pass
    return np


def quat_angle(u, u_hat):
    """Sign-invariant angle between (normalised) unit quaternions, ``2 arccos(|<u, u_hat>|)`` (Eq. 17;
    also MimicReward's quaternion term, the env's orientation termination and the prior's error).

    Both quaternions are normalised (norm floored at ``EPS``); the absolute inner product is clipped to
    [0, 1] inside ``arccos`` so rounding can never produce NaN. numpy or jax arrays.
    """
    xp = _xp(u, u_hat)
    u = u / xp.maximum(xp.linalg.norm(u, axis=-1, keepdims=True), EPS)
    u_hat = u_hat / xp.maximum(xp.linalg.norm(u_hat, axis=-1, keepdims=True), EPS)
    dot = xp.clip(xp.abs(xp.sum(u * u_hat, axis=-1)), 0.0, 1.0)
    return 2.0 * xp.arccos(dot)


def state_distance(q_sim, qd_sim, q_hat, qd_hat, s_q, s_qd, pos_idx, quat_idx, w=(1.0, 1.0, 1.0)):
    """Structured state distance ``d_state`` of Eqs. 15-18.

    - Eq. 15: ``d_pos = mean_{i in I_p} ((q_sim_i - q_hat_i) / (s_q_i + eps))^2`` over ``pos_idx``
      (the non-quaternion qpos indices; ``s_q`` has length nq and is indexed with ``pos_idx``).
    - Eq. 16: ``d_vel = mean_i ((qd_sim_i - qd_hat_i) / (s_qd_i + eps))^2`` over all nv velocities.
    - Eq. 17: ``d_rot = mean_{j in Q} 2 arccos(|<u_sim_j, u_hat_j>|)`` over the quaternion blocks
      ``quat_idx`` (int array (blocks, 4) of qpos indices), each quaternion normalised first.
    - Eq. 18: ``d_state = w_pos d_pos + w_vel d_vel + w_rot d_rot`` with ``w = (w_pos, w_vel, w_rot)``.

    Returns ``d_state`` with the inputs' leading batch shape. With no quaternion blocks d_rot = 0.
    """
    xp = _xp(q_sim, qd_sim, q_hat, qd_hat, s_q, s_qd)
    pos_idx = np.asarray(pos_idx, dtype=np.int64)
    quat_idx = np.asarray(quat_idx, dtype=np.int64).reshape(-1, 4)
    if q_sim.shape[-1] != q_hat.shape[-1] or q_sim.shape[-1] != np.shape(s_q)[-1]:
        raise ValueError(
            f"sdo/reward.py state_distance: q_sim {q_sim.shape}, q_hat {q_hat.shape}, s_q {np.shape(s_q)} "
            "must share the last (nq) axis"
        )
    if qd_sim.shape[-1] != qd_hat.shape[-1] or qd_sim.shape[-1] != np.shape(s_qd)[-1]:
        raise ValueError(
            f"sdo/reward.py state_distance: qd_sim {qd_sim.shape}, qd_hat {qd_hat.shape}, s_qd {np.shape(s_qd)} "
            "must share the last (nv) axis"
        )
    w_pos, w_vel, w_rot = w
    e_pos = (q_sim[..., pos_idx] - q_hat[..., pos_idx]) / (s_q[..., pos_idx] + EPS)
    d_pos = xp.mean(e_pos**2, axis=-1)  # Eq. 15
    e_vel = (qd_sim - qd_hat) / (s_qd + EPS)
    d_vel = xp.mean(e_vel**2, axis=-1)  # Eq. 16
    if quat_idx.shape[0]:
        ang = quat_angle(q_sim[..., quat_idx], q_hat[..., quat_idx])  # (..., blocks)
        d_rot = xp.mean(ang, axis=-1)  # Eq. 17
    else:
        d_rot = xp.zeros_like(d_pos)
    return w_pos * d_pos + w_vel * d_vel + w_rot * d_rot  # Eq. 18


def agreement(d_state, tau_distance):
    """Policy-prior agreement ``a = exp(-d_state / tau_distance)`` (Eq. 19), in (0, 1] for d >= 0."""
    xp = _xp(d_state, tau_distance)
    return xp.exp(-d_state / tau_distance)


def sdo_bonus(c, d_state, beta, tau_distance, valid):
    """SDO bonus ``r_SDO = beta * c * a`` (Eq. 20), with ``a`` from Eq. 19.

    ``c`` is the reliability gain of Eq. 14 (pass ``c = 1`` for the ungated bonus of Eq. 22). Entries
    with ``valid == False`` are exactly 0, and so is every entry when ``beta <= 0`` -- selected with
    ``where`` rather than multiplied, so a NaN in ``d_state`` or ``c`` can never leak into the baseline.
    The result satisfies Eq. 21, ``0 <= r_SDO <= beta``, for ``0 <= c <= 1`` and ``d_state >= 0``.
    """
    xp = _xp(c, d_state, beta, tau_distance, valid)
    on = xp.logical_and(xp.asarray(valid, dtype=bool), xp.asarray(beta) > 0)
    # Make the masked branch harmless as well: evaluate exp on a safe distance where the entry is off.
    safe_d = xp.where(on, d_state, 0.0)
    value = beta * c * agreement(safe_d, tau_distance)
    return xp.where(on, value, xp.zeros_like(value))


def total_reward(r_mimic, r_sdo):
    """Eq. 6: ``r_total = r_mimic + r_SDO``."""
    return r_mimic + r_sdo
