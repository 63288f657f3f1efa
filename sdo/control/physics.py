"""The physics backends the imitation env runs on: MJX's JAX implementation and MuJoCo Warp.

Both are ``mujoco.mjx``: ``mjx.put_model(m, impl=...)``, ``mjx.make_data``, ``mjx.step``. What
differs, and is handled here so that ``sdo.control.env`` reads the same fields on either:

- **Buffers (Warp only).** Warp preallocates contacts for *all* worlds of a (nested) ``vmap``
  (``naconmax``) and constraint rows per world (``njmax``). :func:`warp_buffer_sizes` bounds both from
  the model: every collidable geom pair contributes the most contacts its geometry types can make
  (a box on a plane 4, a capsule 2, a sphere 1, ...), every contact ``2 * (condim - 1)`` pyramidal
  rows (``condim`` rows for an elliptic cone), every limited joint one row. For the corpus humanoid
  (two box feet on a plane, condim 3, 28 limited hinges) that is 8 contacts and 60 rows a world; the
  most measured with MuJoCo on the CPU (every reference frame of every clip, and 40 random-torque
  rollouts of 3 s, falls included) was 8 contacts and 40 rows.
- **Overflow (Warp only).** Warp does not fail when a buffer is too small: it drops contacts or
  constraint rows and sets a bit in the per-world ``overflow`` mask (sticky until the world is reset by
  ``mjx`` itself, which the env never does). :data:`FATAL_OVERFLOW` are the bits that mean the physics
  was wrong (buffers); the solver's "iteration limit reached" bits are expected at 4 iterations and
  are not failures. Warp's own per-world printing of overflows is switched off (it halves the rate
  when every world prints "iterations limit reached"); the env reports overflow as a metric and PPO
  fails the run (``sdo.control.train_loop.train_many``).
- **Velocity kinematics.** MJX's ``com_vel`` exists only for the JAX implementation; on Warp the
  body velocities the reward needs are summed from ``cdof`` and ``qvel`` along the kinematic tree
  (:func:`ancestor_dof_matrix`), the same quantity (checked against ``mjx.com_vel`` in the tests).
- **Graph mode (Warp only).** MJX wraps Warp's kernels in a CUDA graph; the default
  (``GraphMode.WARP``) was the fastest inside a ``lax.scan`` of steps in the project's measurements
  (the staged modes 23-27 % slower, none 55 % slower, ``JAX`` fails inside ``scan``).

Warp needs the ``warp-lang`` package (not a dependency of sdo: install ``warp-lang==1.18.0``, the
version mujoco-mjx 3.17.0 pins) and, for the speed it is chosen for, a CUDA GPU;
:func:`backend_problem` says, in one line, why a backend cannot run here.
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np

__all__ = ["BACKENDS", "FATAL_OVERFLOW", "backend_problem", "warp_buffer_sizes", "ancestor_dof_matrix",
           "contacts_per_pair"]

BACKENDS = ("jax", "warp")

# mujoco_warp OverflowType bits: NEFC 1, NJMAX_NNZ 2, BROADPHASE 4, NARROWPHASE 8, CCD 16, HFIELD 32,
# CONTACT_MATCH 64, NVMAX 128, EPA_HORIZON 256 are buffers that were too small; ITERATIONS and
# LS_ITERATIONS (the solver stopped at its iteration cap) and TACTILE are not counted.
FATAL_OVERFLOW = 1 | 2 | 4 | 8 | 16 | 32 | 128 | 256

# the most contacts MuJoCo's (and MuJoCo Warp's) collision functions return for one geom pair,
# by the pair's geom types (mjtGeom: plane 0, hfield 1, sphere 2, capsule 3, ellipsoid 4,
# cylinder 5, box 6, mesh 7, sdf 8); pairs not listed are bounded by mjMAXCONPAIR (50)
_PLANE = 0
_WITH_PLANE = {2: 1, 3: 2, 4: 1, 5: 4, 6: 4, 7: 8}
_MAXCONPAIR = 50


def contacts_per_pair(t1: int, t2: int) -> int:
    a, b = sorted((int(t1), int(t2)))
    if a == _PLANE and b in _WITH_PLANE:
        return _WITH_PLANE[b]
    if (a, b) in {(2, 2), (2, 3), (3, 3), (2, 4), (2, 6)}:
        return 2 if (a, b) == (3, 3) else 1
    if (a, b) == (3, 6):
        return 2
    if (a, b) == (6, 6):
        return 8
    return _MAXCONPAIR


def _collidable_pairs(m) -> list[tuple[int, int]]:
    """Geom pairs MuJoCo's broadphase can pass (contype/conaffinity filter, not in the same or a
    parent-child body, plus explicit <pair>s); exclusions are respected."""
    pairs = set()
    excl = {(int(a), int(b)) for a, b in zip(m.exclude_signature >> 16, m.exclude_signature & 0xFFFF)} if m.nexclude else set()
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if not ((m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i])):
                continue
            bi, bj = int(m.geom_bodyid[i]), int(m.geom_bodyid[j])
            if bi == bj:
                continue
            wi, wj = int(m.body_weldid[bi]), int(m.body_weldid[bj])
            if wi == wj:
                continue
            pi, pj = int(m.body_weldid[m.body_parentid[wi]]), int(m.body_weldid[m.body_parentid[wj]])
            if wi != 0 and wj != 0 and (pi == wj or pj == wi):  # parent-child filter (mjDSBL_FILTERPARENT off)
                continue
            if (min(bi, bj), max(bi, bj)) in excl or (max(bi, bj), min(bi, bj)) in excl:
                continue
            pairs.add((i, j))
    for k in range(m.npair):
        pairs.add(tuple(sorted((int(m.pair_geom1[k]), int(m.pair_geom2[k])))))
    return sorted(pairs)


def warp_buffer_sizes(m, worlds: int) -> dict:
    """``naconmax`` (contacts over all ``worlds``) and ``njmax`` (constraint rows a world) that no
    state of model ``m`` can exceed; see the module docstring. Returns a dict with the bound's parts."""
    if worlds < 1:
        raise ValueError(f"warp_buffer_sizes: worlds={worlds}, need >= 1")
    elliptic = int(m.opt.cone) == 1
    contacts = 0
    rows = 0
    for i, j in _collidable_pairs(m):
        n = contacts_per_pair(m.geom_type[i], m.geom_type[j])
        condim = max(int(m.geom_condim[i]), int(m.geom_condim[j]))
        contacts += n
        rows += n * (condim if elliptic else (1 if condim == 1 else 2 * (condim - 1)))
    limits = int(np.sum(m.jnt_limited)) + int(np.sum(getattr(m, "tendon_limited", np.zeros(0))))
    njmax = rows + limits + int(m.neq) * 6 + int(np.sum(m.dof_frictionloss > 0))
    return dict(contacts_per_world=max(contacts, 1), naconmax=max(contacts, 1) * int(worlds),
                njmax=max(njmax, 1), worlds=int(worlds))


def ancestor_dof_matrix(m, bodies) -> np.ndarray:
    """(len(bodies), nv) float32: 1 where dof d belongs to the body or one of its ancestors, so that
    ``A @ (cdof * qvel[:, None])`` is ``cvel`` of those bodies (MuJoCo's ``mj_comVel`` forward pass)."""
    A = np.zeros((len(bodies), m.nv), np.float32)
    for r, b in enumerate(bodies):
        x = int(b)
        while x > 0:
            A[r, m.dof_bodyid == x] = 1.0
            x = int(m.body_parentid[x])
    return A


def backend_problem(backend: str | None) -> str | None:
    """None if ``backend`` can run in this process, else a one-line reason. Warp needs warp-lang and a
    CUDA GPU (``SDO_WARP_ALLOW_CPU=1`` lets Warp run its CPU kernels, for tests: slow, same physics)."""
    if backend in (None, "jax"):
        return None
    if backend != "warp":
        return f"unknown backend {backend!r} (choose one of {', '.join(BACKENDS)})"
    try:
        import warp  # noqa: F401, PLC0415  (optional dependency, imported only when asked for)
    except Exception as e:  # noqa: BLE001
        return f"backend 'warp' needs the warp-lang package (pip install warp-lang==1.18.0): {type(e).__name__}"
    if os.environ.get("SDO_WARP_ALLOW_CPU") == "1":
        return None
    import jax  # noqa: PLC0415  local: JAX only once a Warp backend is asked for

    try:
        gpus = [d for d in jax.devices() if d.platform in ("gpu", "cuda")]
    except RuntimeError:
        gpus = []
    if not gpus:
        return "backend 'warp' needs a CUDA GPU and JAX sees none on this machine"
    return None


def warp_overflow(data: Any):
    """Per-world bool: a fatal overflow bit is set in a Warp ``mjx.Data`` (see :data:`FATAL_OVERFLOW`)."""
    return (data._impl.overflow & FATAL_OVERFLOW) != 0  # noqa: SLF001 (mjx keeps it private)
