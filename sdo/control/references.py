"""Reference and prior arrays as the env's traced inputs (:class:`EnvParams`), built offline in numpy.

- :func:`kinematic_reference`: a kinematic qpos trajectory's velocities (finite differences) and sites
  (MuJoCo forward kinematics), as :class:`ReferenceArrays`;
- :func:`reference_from_trajectory`: a dataset trajectory as :class:`ReferenceArrays`;
- :func:`pack_params`: R references (and their priors, ``sdo.prior.types.Prior`` or any object with its
  fields) padded to one length and checked, as :class:`EnvParams` (``ImitationEnv.make_params``).
"""
from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sdo.prior.types import as_prior

__all__ = ["ReferenceArrays", "EnvParams", "kinematic_reference", "reference_from_trajectory", "pack_params"]


def _err(msg: str) -> ValueError:
    return ValueError(f"ImitationEnv: {msg}")


class ReferenceArrays(NamedTuple):
    """One reference trajectory; site arrays cover ``layout.site_names`` in that order."""

    qpos: np.ndarray  # (T, nq)
    qvel: np.ndarray  # (T, nv)
    site_xpos: np.ndarray  # (T, nsite, 3)
    site_xmat: np.ndarray  # (T, nsite, 9) or (T, nsite, 3, 3)
    site_cvel: np.ndarray  # (T, nsite, 6) [angular, linear] world frame


class EnvParams(NamedTuple):
    """Traced env inputs: R references padded to a common length T (``ref_len`` holds the true ones)."""

    ref_qpos: jax.Array  # (R, T, nq)
    ref_qvel: jax.Array  # (R, T, nv)
    ref_site_xpos: jax.Array  # (R, T, S, 3)  S = the mimic sites, main site first
    ref_site_xmat: jax.Array  # (R, T, S, 3, 3)
    ref_site_cvel: jax.Array  # (R, T, S, 6)
    ref_len: jax.Array  # (R,) int32
    z_lo: jax.Array  # (R,) min root height of the reference
    z_hi: jax.Array  # (R,) max root height of the reference
    prior_qpos: jax.Array  # (R, T, nq)
    prior_qvel: jax.Array  # (R, T, nv)
    E_lat: jax.Array  # (R, T)
    E_ref: jax.Array  # (R, T)
    valid: jax.Array  # (R, T) bool
    s_q: jax.Array  # (nq,)
    s_qd: jax.Array  # (nv,)


def kinematic_reference(mj_model: mujoco.MjModel, qpos: np.ndarray, dt: float,
                        site_names: Sequence[str]) -> ReferenceArrays:
    """Reference arrays of a kinematic qpos trajectory: qvel by finite differences
    (``mj_differentiatePos``, forward; the last frame repeats the previous velocity) and sites by
    MuJoCo forward kinematics, site velocities from ``mj_objectVelocity`` (world frame)."""
    qpos = np.asarray(qpos, dtype=np.float64)
    T = qpos.shape[0]
    if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
        raise _err(f"kinematic_reference: qpos shape {qpos.shape} does not match nq={mj_model.nq}")
    qvel = np.zeros((T, mj_model.nv))
    for i in range(T - 1):
        mujoco.mj_differentiatePos(mj_model, qvel[i], dt, qpos[i], qpos[i + 1])
    if T > 1:
        qvel[-1] = qvel[-2]
    ids = []
    for s in site_names:
        sid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, s)
        if sid < 0:
            raise _err(f"kinematic_reference: site {s!r} not in the model")
        ids.append(sid)
    d = mujoco.MjData(mj_model)
    S = len(ids)
    sx, sm, sc = np.zeros((T, S, 3)), np.zeros((T, S, 9)), np.zeros((T, S, 6))
    res = np.zeros(6)
    for i in range(T):
        d.qpos[:] = qpos[i]
        d.qvel[:] = qvel[i]
        mujoco.mj_kinematics(mj_model, d)
        mujoco.mj_comPos(mj_model, d)
        mujoco.mj_comVel(mj_model, d)
        for j, sid in enumerate(ids):
            sx[i, j] = d.site_xpos[sid]
            sm[i, j] = d.site_xmat[sid]
            mujoco.mj_objectVelocity(mj_model, d, mujoco.mjtObj.mjOBJ_SITE, sid, res, 0)
            sc[i, j] = res
    return ReferenceArrays(qpos, qvel, sx, sm, sc)


def reference_from_trajectory(traj: Any) -> ReferenceArrays:
    """A ``sdo.data.dataset.Trajectory`` (or anything with those fields) as :class:`ReferenceArrays`."""
    return ReferenceArrays(traj.qpos, traj.qvel, traj.site_xpos, traj.site_xmat, traj.site_cvel)


def pack_params(layout: Any, site_idx: Sequence[int], references: Sequence[Any],
                priors: Sequence[Any] | Any | None = None) -> EnvParams:
    """Pad references (and their priors, aligned by index) to one length; validate shapes. ``site_idx``:
    the mimic sites' indices into ``layout.site_names`` (main site first). A prior is validated and
    masked where it is made (``sdo.prior.types.Prior``); here its frames must match its reference's."""
    refs = [r if isinstance(r, ReferenceArrays) else reference_from_trajectory(r) for r in references]
    if not refs:
        raise _err("references: need at least one reference trajectory")
    nq, nv = int(layout.nq), int(layout.nv)
    nsite = len(layout.site_names)
    if priors is not None and hasattr(priors, "target_qpos"):  # one prior
        priors = [priors]
    if priors is not None and len(priors) != len(refs):
        raise _err(f"priors: {len(priors)} priors for {len(refs)} references")
    T = max(r.qpos.shape[0] for r in refs)
    R = len(refs)
    S = len(site_idx)
    f32 = np.float32
    out = dict(
        ref_qpos=np.zeros((R, T, nq), f32), ref_qvel=np.zeros((R, T, nv), f32),
        ref_site_xpos=np.zeros((R, T, S, 3), f32), ref_site_xmat=np.zeros((R, T, S, 3, 3), f32),
        ref_site_cvel=np.zeros((R, T, S, 6), f32), ref_len=np.zeros((R,), np.int32),
        z_lo=np.zeros((R,), f32), z_hi=np.zeros((R,), f32),
        prior_qpos=np.zeros((R, T, nq), f32), prior_qvel=np.zeros((R, T, nv), f32),
        E_lat=np.zeros((R, T), f32), E_ref=np.zeros((R, T), f32), valid=np.zeros((R, T), bool),
        s_q=np.ones((nq,), f32), s_qd=np.ones((nv,), f32),
    )
    for i, r in enumerate(refs):
        L = r.qpos.shape[0]
        if L < 3:
            raise _err(f"references[{i}]: {L} frames, need at least 3")
        shapes = {"qpos": (L, nq), "qvel": (L, nv), "site_xpos": (L, nsite, 3), "site_cvel": (L, nsite, 6)}
        for k, shp in shapes.items():
            if tuple(np.shape(getattr(r, k))) != shp:
                raise _err(f"references[{i}].{k}: shape {np.shape(getattr(r, k))}, expected {shp}")
        xm = np.asarray(r.site_xmat).reshape(L, nsite, 3, 3)
        if not all(np.all(np.isfinite(np.asarray(getattr(r, k)))) for k in ReferenceArrays._fields):
            raise _err(f"references[{i}]: non-finite values")
        si = list(site_idx)
        out["ref_qpos"][i, :L] = r.qpos
        out["ref_qpos"][i, L:] = r.qpos[-1]
        out["ref_qvel"][i, :L] = r.qvel
        out["ref_site_xpos"][i, :L] = np.asarray(r.site_xpos)[:, si]
        out["ref_site_xmat"][i, :L] = xm[:, si]
        out["ref_site_xmat"][i, L:] = np.eye(3)
        out["ref_site_cvel"][i, :L] = np.asarray(r.site_cvel)[:, si]
        out["ref_len"][i] = L
        out["z_lo"][i] = np.min(r.qpos[:, 2])
        out["z_hi"][i] = np.max(r.qpos[:, 2])
        if priors is not None:
            try:  # validated and masked once, where the prior is made (sdo.prior.types.Prior)
                p = as_prior(priors[i])
            except ValueError as e:
                raise _err(f"priors[{i}]{str(e)[len('Prior'):]}") from None
            pshapes = {"target_qpos": (L, nq), "target_qvel": (L, nv), "E_lat": (L,), "E_ref": (L,),
                       "valid": (L,), "s_q": (nq,), "s_qd": (nv,)}
            for k, shp in pshapes.items():
                if tuple(np.shape(getattr(p, k))) != shp:
                    raise _err(f"priors[{i}].{k}: shape {np.shape(getattr(p, k))}, expected {shp}")
            out["prior_qpos"][i, :L] = p.target_qpos
            out["prior_qvel"][i, :L] = p.target_qvel
            out["E_lat"][i, :L] = p.E_lat
            out["E_ref"][i, :L] = p.E_ref
            out["valid"][i, :L] = p.valid
            if i == 0:
                out["s_q"][:] = p.s_q
                out["s_qd"][:] = p.s_qd
            elif not (np.allclose(p.s_q, priors[0].s_q) and np.allclose(p.s_qd, priors[0].s_qd)):
                raise _err(f"priors[{i}]: s_q/s_qd differ from priors[0] (one expert scale per study)")
    return EnvParams(**{k: jnp.asarray(v) for k, v in out.items()})
