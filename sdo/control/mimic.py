"""LocoMuJoCo 1.0's MimicReward, re-implemented from its documented definition (jax; jit/vmap-able).

``r = sum_k w_k exp(-k_k dist_k) - penalty``, clipped at 0, NaN -> 0, with the terms

- ``qpos``:  MSE over the non-quaternion qpos (root x, y, z and hinges) + the mean angle of the
  quaternion blocks, ``2 arccos(|<u_sim, u_ref>|)`` (only the root quaternion in our models);
- ``qvel``:  MSE over all qvel;
- ``rpos``:  MSE of the site positions relative to the main (``upper_body``) site, expressed in the
  main site's frame, ``R_main^T (p_site - p_main)``;
- ``rquat``: the relative rotation of each site, ``R_rel = R_main^T R_site``; the distance is the mean
  over sites of the squared norm of the rotation vector of the error rotation ``R_rel_ref^T R_rel_sim``
  (i.e. the squared geodesic angle). Comparing the error rotation rather than differencing two
  rotation vectors avoids the rotation vector's discontinuity at angle pi;
- ``rvel``:  relative site velocities ``R_main^T (v_site - v_main)`` for the angular and the linear
  part, each an MSE and each its own term with weight ``w_rvel`` (so the maximum reward is
  ``w_qpos + w_qvel + w_rpos + w_rquat + 2 w_rvel`` = 1.6 with the default weights).

The main site itself is excluded from the relative terms (it is identically zero there).

Named terms: :func:`mimic_distances` gives each ``dist_k``, :func:`mimic_terms` each contribution
``w_k exp(-k_k dist_k)`` and ``action_penalty = -penalty``, keyed by :data:`MIMIC_TERMS`;
:func:`mimic_reward` returns them beside ``r`` (their sum before the clip), and the env logs each one
(``reward_<term>`` in its metrics, ``train/reward/<term>`` in PPO's).

Out-of-bounds action penalty (our exact form): ``action_penalty * sum_i max(|a_i| - 1, 0)`` on the raw
policy action (the env clips the action to [-1, 1] before applying it).

Root x,y defect fix: LocoMuJoCo's reset leaves the simulated root x,y at 0 while the reward compares
them with the reference's absolute x,y. Our env (``sdo.control.env``) copies the reference's *absolute*
root x,y into the simulated state at every reset, so simulation and reference start at the same place
and the qpos term compares both in that common frame; a perfect tracker gets the full qpos term.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from sdo.config import MimicConfig
from sdo.reward import quat_angle

__all__ = ["MIMIC_TERMS", "MimicState", "mimic_reward", "mimic_distances", "mimic_terms", "action_penalty",
           "max_mimic_reward", "site_velocity", "rotation_angle"]


class MimicState(NamedTuple):
    """The quantities MimicReward compares, for one state. Site 0 is the main (upper-body) site."""

    qpos: jnp.ndarray  # (nq,)
    qvel: jnp.ndarray  # (nv,)
    site_xpos: jnp.ndarray  # (S, 3)
    site_xmat: jnp.ndarray  # (S, 3, 3)
    site_cvel: jnp.ndarray  # (S, 6) [angular, linear], world frame


def max_mimic_reward(cfg: MimicConfig) -> float:
    """The reward of a perfect tracker with in-bounds actions."""
    return cfg.w_qpos + cfg.w_qvel + cfg.w_rpos + cfg.w_rquat + 2.0 * cfg.w_rvel


def rotation_angle(R):
    """Geodesic angle of rotation matrices (..., 3, 3), from the trace (clipped, NaN-free)."""
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return jnp.arccos(jnp.clip((tr - 1.0) * 0.5, -1.0, 1.0))


def site_velocity(site_xpos, cvel_body, subtree_com_root):
    """World-frame [angular, linear] velocity of site points from MuJoCo's com-based body ``cvel``.

    ``cvel`` (6: rotation, translation) is the body's spatial velocity referred to the subtree centre of
    mass of its kinematic tree's root (``subtree_com[body_rootid]``); the site point's linear velocity is
    ``v + w x (p_site - p_com)``. This matches ``mj_objectVelocity(..., flg_local=0)``.
    """
    ang = cvel_body[..., :3]
    lin = cvel_body[..., 3:] + jnp.cross(ang, site_xpos - subtree_com_root)
    return jnp.concatenate([ang, lin], axis=-1)


def _relative(state: MimicState):
    R_main = state.site_xmat[0]  # (3, 3)
    p = state.site_xpos[1:] - state.site_xpos[0]
    rel_pos = p @ R_main  # rows: R_main^T p
    rel_rot = jnp.einsum("ji,sjk->sik", R_main, state.site_xmat[1:])  # R_main^T R_site
    dv = state.site_cvel[1:] - state.site_cvel[0]
    rel_ang = dv[:, :3] @ R_main
    rel_lin = dv[:, 3:] @ R_main
    return rel_pos, rel_rot, rel_ang, rel_lin


# the named terms of MimicReward, in the order they are summed; ``mimic_terms`` returns them and the env's
# metrics carry each as ``reward_<term>`` (PPO logs them as ``train/reward/<term>``)
MIMIC_TERMS = ("qpos", "qvel", "rpos", "rquat", "rvel_ang", "rvel_lin", "action_penalty")


def mimic_distances(sim: MimicState, ref: MimicState, pos_idx, quat_idx) -> dict:
    """The distance of each term between a simulated state and its reference frame (module docstring):
    ``{"qpos", "qvel", "rpos", "rquat", "rvel_ang", "rvel_lin"}``."""
    e_q = sim.qpos[pos_idx] - ref.qpos[pos_idx]
    d_qpos = jnp.mean(e_q**2)
    if len(quat_idx):
        d_qpos = d_qpos + jnp.mean(quat_angle(sim.qpos[quat_idx], ref.qpos[quat_idx]))
    d_qvel = jnp.mean((sim.qvel - ref.qvel) ** 2)
    s_pos, s_rot, s_ang, s_lin = _relative(sim)
    r_pos, r_rot, r_ang, r_lin = _relative(ref)
    d_rpos = jnp.mean((s_pos - r_pos) ** 2)
    err = jnp.einsum("sji,sjk->sik", r_rot, s_rot)  # R_rel_ref^T R_rel_sim
    d_rquat = jnp.mean(rotation_angle(err) ** 2)
    d_rvel_ang = jnp.mean((s_ang - r_ang) ** 2)
    d_rvel_lin = jnp.mean((s_lin - r_lin) ** 2)
    return dict(qpos=d_qpos, qvel=d_qvel, rpos=d_rpos, rquat=d_rquat, rvel_ang=d_rvel_ang, rvel_lin=d_rvel_lin)


def action_penalty(cfg: MimicConfig, action):
    """The out-of-bounds action penalty, ``action_penalty * sum_i max(|a_i| - 1, 0)`` (>= 0, subtracted)."""
    return cfg.action_penalty * jnp.sum(jnp.maximum(jnp.abs(action) - 1.0, 0.0))


def mimic_terms(cfg: MimicConfig, d: dict, penalty) -> dict:
    """Each term's contribution to the reward, keyed by :data:`MIMIC_TERMS`: ``w_k exp(-k_k d_k)`` for
    the distances ``d`` (:func:`mimic_distances`) and ``-penalty`` (:func:`action_penalty`). Their sum
    is MimicReward before the clip at 0."""
    return dict(
        qpos=cfg.w_qpos * jnp.exp(-cfg.k_qpos * d["qpos"]),
        qvel=cfg.w_qvel * jnp.exp(-cfg.k_qvel * d["qvel"]),
        rpos=cfg.w_rpos * jnp.exp(-cfg.k_rpos * d["rpos"]),
        rquat=cfg.w_rquat * jnp.exp(-cfg.k_rquat * d["rquat"]),
        rvel_ang=cfg.w_rvel * jnp.exp(-cfg.k_rvel * d["rvel_ang"]),
        rvel_lin=cfg.w_rvel * jnp.exp(-cfg.k_rvel * d["rvel_lin"]),
        action_penalty=-penalty,
    )


def mimic_reward(cfg: MimicConfig, sim: MimicState, ref: MimicState, pos_idx, quat_idx, action):
    """MimicReward of one simulated state against its reference frame (see module docstring).

    ``pos_idx``: non-quaternion qpos indices; ``quat_idx``: (blocks, 4) quaternion qpos indices (static
    numpy arrays). Returns ``(r, terms)``: ``terms`` (:func:`mimic_terms`) holds each term's contribution,
    keyed by :data:`MIMIC_TERMS` (the penalty as its negative); ``r`` is their sum clipped at 0 (NaN -> 0).
    """
    d = mimic_distances(sim, ref, pos_idx, quat_idx)
    penalty = action_penalty(cfg, action)
    t = mimic_terms(cfg, d, penalty)
    # summed in this order and the penalty subtracted (not its negative added): the reward's arithmetic
    # is the same as before the terms were named
    r = t["qpos"] + t["qvel"] + t["rpos"] + t["rquat"] + t["rvel_ang"] + t["rvel_lin"] - penalty
    r = jnp.where(jnp.isfinite(r), jnp.maximum(r, 0.0), 0.0)
    return r, t
