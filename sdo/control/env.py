"""Trajectory-conditioned humanoid imitation env on MJX, with a MuJoCo-Playground-like pure API.

``env.reset(rng, params) -> State`` and ``env.step(state, action, sdo, params) -> State`` are pure and
jit/vmap-able. ``params`` (:class:`EnvParams`) holds the reference and prior arrays as *traced* inputs,
so one compiled program serves any references of the same shapes; ``env.params`` is the default.

Design (paper Sec. 3.2, LocoMuJoCo 1.0 conventions; see stack-facts.md):

- Physics: ``physics_dt`` (0.002 s) x ``substeps`` (5) = 100 Hz control; the MuJoCo model's solver
  iterations / line-search iterations (and the solver itself, when ``EnvConfig.solver`` is set) are
  set from ``EnvConfig`` before ``mjx.put_model``.
- Reset (random reference-state initialisation): a uniformly drawn reference trajectory and a
  uniformly drawn start frame ``t0 in [0, L - 1 - m)`` with ``m = min(reset_margin, L // 2)`` frames of
  room, so an episode never starts at the reference's end; the simulated state is the reference's
  ``qpos, qvel`` at ``t0`` *including its absolute root x,y* (the LocoMuJoCo root-x,y defect fix: the
  simulation and the reference start at the same place, see ``sdo.control.mimic``).
- Auto-reset: ``step`` resets every env that is done with a *fresh* random draw (a new key split from
  the env's own key each step); the returned state of a done env is the new episode's first state,
  while ``reward``, ``done`` and ``metrics`` describe the finished step. Brax's cached-first-state
  auto-reset (which silently ends RSI after the first episode) cannot occur.
- The reference advances one frame per control step. The episode ends (truncation) after
  ``episode_steps`` steps or when the reference reaches its last frame (no wrapping: references
  need not loop), and terminates when the root height leaves ``[min z_ref - tol, max z_ref + tol]``
  (``height_tolerance``), when the root orientation is more than ``orientation_tolerance`` rad from
  the reference's, or when the physics state is non-finite (``metrics['nan'] = 1``; reward 0).
  PPO does not bootstrap through either kind of end (PureJaxRL convention).
- Observation (float32): ``qpos[2:]`` (no root x,y), ``qvel``, the *next* reference frame's
  ``qpos[2:]`` and ``qvel`` (the target the step is rewarded against), and the reference root x,y
  minus the simulated root x,y at that frame (2 numbers). The last part is our addition: MimicReward
  compares absolute root x,y, so without it part of the reward would be unobservable.
- Action: ``nu`` numbers, clipped to [-1, 1], written to ``ctrl`` (the motors' gears scale them).
- Reward (Eq. 6): ``r = r_mimic + r_SDO`` with the SDO bonus of Eq. 20 computed against the prior
  entry at the reference frame the step lands on; ``c`` from Eq. 14 (``ungated`` -> c = 1, Eq. 22).
  With ``beta == 0`` the reward is *selected* as ``r_mimic`` (bit-identical to the baseline).
- Metrics (``METRIC_KEYS``): ``mimic``, ``sdo_bonus``, ``c``, ``a`` and each MimicReward term's
  contribution ``reward_<term>`` (``sdo.control.mimic.MIMIC_TERMS``; the action penalty negative), which
  sum to ``mimic`` wherever it is not clipped at 0; PPO logs their per-step means as ``train/reward/*``.
"""
from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from sdo import reward as sdo_reward
from sdo.config import EnvConfig, SDOConfig
from sdo.control import physics
from sdo.control.mimic import MIMIC_TERMS, MimicState, mimic_reward, site_velocity
from sdo.control.references import (EnvParams, ReferenceArrays, kinematic_reference, pack_params,
                                    reference_from_trajectory)

__all__ = [
    "SDOParams",
    "ReferenceArrays",
    "EnvParams",
    "State",
    "METRIC_KEYS",
    "REWARD_TERM_KEYS",
    "ImitationEnv",
    "kinematic_reference",
    "reference_from_trajectory",
]


class SDOParams(NamedTuple):
    """SDO reward parameters as float32 leaves (vmappable). ``ungated`` is 0.0 or 1.0."""

    beta: Any
    lambda_ref: Any
    tau_energy: Any
    tau_distance: Any
    ungated: Any

    @classmethod
    def from_config(cls, cfg: SDOConfig) -> "SDOParams":
        f = np.float32
        return cls(f(cfg.beta), f(cfg.lambda_ref), f(cfg.tau_energy), f(cfg.tau_distance), f(float(cfg.ungated)))

    @classmethod
    def baseline(cls) -> "SDOParams":
        """beta = 0 (the other values are the formal ones and have no effect)."""
        return cls.from_config(SDOConfig(beta=0.0))

    @staticmethod
    def stack(items: Sequence["SDOParams"]) -> "SDOParams":
        return SDOParams(*[np.asarray([getattr(p, f) for p in items], np.float32) for f in SDOParams._fields])


@struct.dataclass
class State:
    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array  # float32 0/1
    metrics: dict
    info: dict  # traj, t (reference frame), step, rng, running episode sums


# the env's per-step metrics: ``reward_<term>`` is each MimicReward term's contribution (``MIMIC_TERMS``,
# sdo.control.mimic; 0 on a non-finite step, like ``mimic``), summing to ``mimic`` where it is not clipped.
# PPO keeps every key of REWARD_TERM_KEYS in its rollout and logs its mean as ``train/reward/<term>``
# (a new term outside MimicReward: its ``reward_<name>`` metric from ``step`` and its key here)
REWARD_TERM_KEYS = tuple(f"reward_{t}" for t in MIMIC_TERMS)
METRIC_KEYS = (
    "mimic", "sdo_bonus", "c", "a", "nan", "terminated", "truncated",
    "ep_mimic_return", "ep_sdo_return", "ep_length", "overflow",
) + REWARD_TERM_KEYS

# worlds a Warp env's contact buffers are sized for when the caller does not say (sdo/control/physics.py)
DEFAULT_WARP_WORLDS = 65_536


def _err(msg: str) -> ValueError:
    return ValueError(f"ImitationEnv: {msg}")


class ImitationEnv:
    """See the module docstring. ``layout`` needs ``nq, nv, quat_blocks, pos_idx, site_names, main_site``."""

    def __init__(self, cfg: EnvConfig, model_xml: str, layout: Any,
                 references: Sequence[ReferenceArrays | Any],
                 priors: Sequence[Any] | Any | None = None, *,
                 reset_margin: int | None = None, distance_weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
                 worlds: int | None = None, graph_mode: str | None = None):
        self.cfg = cfg
        self.backend = cfg.backend or "jax"
        # the ``substeps`` physics steps of a control step: a lax.scan (one traced step: compiles fast on
        # the CPU) unless this is set before the first trace (benchmarks/profile_ppo_parts.py measures both)
        self.unroll_substeps = False
        self.layout = layout
        self.reset_margin = int(cfg.reset_margin if reset_margin is None else reset_margin)  # tests override it
        self.distance_weights = tuple(float(w) for w in distance_weights)
        mj = mujoco.MjModel.from_xml_string(model_xml)
        mj.opt.timestep = cfg.physics_dt
        mj.opt.iterations = cfg.solver_iterations
        mj.opt.ls_iterations = cfg.ls_iterations
        if cfg.solver is not None:
            mj.opt.solver = getattr(mujoco.mjtSolver, f"mjSOL_{cfg.solver.upper()}")
        if (mj.nq, mj.nv) != (layout.nq, layout.nv):
            raise _err(f"model has nq={mj.nq}, nv={mj.nv} but layout says nq={layout.nq}, nv={layout.nv}")
        if mj.nu == 0:
            raise _err("model has no actuators (action size 0)")
        self.mj_model = mj
        self.worlds = None
        self.buffers = None
        if self.backend == "warp":
            # Warp preallocates contact buffers for every world stepped at once (all runs x envs of a
            # nested vmap) and constraint rows per world: sized from the model (sdo/control/physics.py)
            problem = physics.backend_problem("warp")
            if problem:
                raise _err(f"EnvConfig.backend: {problem}")
            self.worlds = int(worlds or DEFAULT_WARP_WORLDS)
            self.buffers = physics.warp_buffer_sizes(mj, self.worlds)
            gm = None
            if graph_mode is not None:
                from mujoco.mjx.warp import types as mjxw_types  # noqa: PLC0415 (exists only with warp-lang)
                gm = getattr(mjxw_types.GraphMode, graph_mode)
            model = mjx.put_model(mj, impl="warp", graph_mode=gm)
            # Warp's per-world overflow printing off (it costs up to half the rate); overflow is read
            # from data._impl.overflow instead (the "overflow" metric)
            self.model = model.tree_replace({"opt._impl.warn_overflow": 0})
            self.data0 = mjx.make_data(mj, impl="warp", naconmax=self.buffers["naconmax"],
                                        njmax=self.buffers["njmax"])
        else:
            self.model = mjx.put_model(mj)
            self.data0 = mjx.make_data(self.model)
        self.pos_idx = np.asarray(layout.pos_idx, dtype=np.int64)
        self.quat_idx = np.asarray(layout.quat_blocks, dtype=np.int64).reshape(-1, 4)
        if self.quat_idx.shape[0] == 0 or not np.array_equal(self.quat_idx[0], [3, 4, 5, 6]):
            raise _err(f"layout.quat_blocks {self.quat_idx.tolist()} must start with the root quaternion [3,4,5,6]")
        main = layout.main_site
        names = [main] + [s for s in cfg.mimic.sites if s != main]
        layout_sites = list(layout.site_names)
        self.site_names = tuple(names)
        self._ref_site_idx = []
        sim_ids = []
        for s in names:
            if s not in layout_sites:
                raise _err(f"EnvConfig.mimic.sites: site {s!r} not in layout.site_names {layout_sites}")
            self._ref_site_idx.append(layout_sites.index(s))
            sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, s)
            if sid < 0:
                raise _err(f"EnvConfig.mimic.sites: site {s!r} not in the MJCF model")
            sim_ids.append(sid)
        self._site_ids = np.asarray(sim_ids)
        self._site_root = np.asarray(mj.body_rootid[mj.site_bodyid[self._site_ids]])
        self._site_body = np.asarray(mj.site_bodyid[self._site_ids])
        # cvel of the sites' bodies from cdof and qvel (MJX has com_vel for the JAX implementation only)
        self._site_cvel_map = physics.ancestor_dof_matrix(mj, self._site_body)
        self.action_size = int(mj.nu)
        self.params = self.make_params(references, priors)
        self.observation_size = int(2 * (mj.nq - 2) + 2 * mj.nv + 2)

    # ------------------------------------------------------------------------------------ params
    def make_params(self, references: Sequence[Any], priors: Sequence[Any] | Any | None = None) -> EnvParams:
        """Pad references (and their priors, aligned by index) to one length; validate shapes. A prior is an
        ``sdo.prior.Prior`` or any object with its array fields (``sdo.control.references.pack_params``)."""
        return pack_params(self.layout, self._ref_site_idx, references, priors)

    # ------------------------------------------------------------------------------------ helpers
    def _obs(self, qpos, qvel, p: EnvParams, traj, t):
        tn = jnp.minimum(t + 1, p.ref_len[traj] - 1)
        rq = p.ref_qpos[traj, tn]
        rv = p.ref_qvel[traj, tn]
        obs = jnp.concatenate([qpos[2:], qvel, rq[2:], rv, rq[:2] - qpos[:2]])
        return obs.astype(jnp.float32)

    def ref_state(self, p: EnvParams, traj, t) -> MimicState:
        return MimicState(p.ref_qpos[traj, t], p.ref_qvel[traj, t], p.ref_site_xpos[traj, t],
                          p.ref_site_xmat[traj, t], p.ref_site_cvel[traj, t])

    def sim_state(self, data: mjx.Data) -> MimicState:
        """MimicReward's view of an MJX state (needs kinematics + com_pos + com_vel done)."""
        sx = data.site_xpos[self._site_ids]
        sm = data.site_xmat[self._site_ids].reshape(-1, 3, 3)
        if self.backend == "warp":
            cvel = jnp.asarray(self._site_cvel_map) @ (data.cdof * data.qvel[:, None])
        else:
            cvel = data.cvel[self._site_body]
        cv = site_velocity(sx, cvel, data.subtree_com[self._site_root])
        return MimicState(data.qpos, data.qvel, sx, sm, cv)

    def refresh(self, data: mjx.Data) -> mjx.Data:
        """Positions-and-velocities kinematics of ``data.qpos, data.qvel`` (what ``mj_step`` leaves stale)."""
        data = mjx.kinematics(self.model, data)
        data = mjx.com_pos(self.model, data)
        if self.backend == "warp":
            return data  # body velocities are summed where they are read (sim_state)
        return mjx.com_vel(self.model, data)

    # ------------------------------------------------------------------------------------ API
    def reset(self, rng: jax.Array, params: EnvParams | None = None) -> State:
        """Random reference-state initialisation: uniform trajectory, uniform start frame (see module doc)."""
        p = self.params if params is None else params
        rng, k_traj, k_t = jax.random.split(rng, 3)
        R = p.ref_len.shape[0]
        traj = jax.random.randint(k_traj, (), 0, R)
        L = p.ref_len[traj]
        room = jnp.minimum(self.reset_margin, L // 2)
        t = jax.random.randint(k_t, (), 0, jnp.maximum(L - 1 - room, 1))
        return self.reset_at(traj, t, rng, p)

    def reset_at(self, traj, t, rng: jax.Array, params: EnvParams | None = None) -> State:
        """The state copied from reference ``traj`` at frame ``t`` (absolute root x,y included)."""
        p = self.params if params is None else params
        traj = jnp.asarray(traj, jnp.int32)
        t = jnp.asarray(t, jnp.int32)
        qpos = p.ref_qpos[traj, t]
        qvel = p.ref_qvel[traj, t]
        data = self.data0.replace(qpos=qpos, qvel=qvel)
        obs = self._obs(qpos, qvel, p, traj, t)
        z = jnp.float32(0.0)
        info = dict(traj=traj, t=t, step=jnp.int32(0), rng=rng, ep_mimic=z, ep_sdo=z, ep_length=jnp.int32(0),
                    start=t)
        metrics = {k: z for k in METRIC_KEYS}
        return State(data=data, obs=obs, reward=z, done=z, metrics=metrics, info=info)

    def sdo_terms(self, p: EnvParams, qpos: jax.Array, qvel: jax.Array, traj: jax.Array, t1: jax.Array,
                  finite: jax.Array, sdo: SDOParams) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The SDO bonus (Eqs. 14-20; Eq. 22 when ``sdo.ungated``) of one env against the prior entry at
        reference frame ``t1`` (the frame the step lands on), with its confidence ``c`` and agreement
        ``a`` (Eq. 19; 0 where the prior entry is invalid or the state is not finite)."""
        d_state = sdo_reward.state_distance(qpos, qvel, p.prior_qpos[traj, t1], p.prior_qvel[traj, t1],
                                            p.s_q, p.s_qd, self.pos_idx, self.quat_idx, self.distance_weights)
        c_gate = sdo_reward.reliability(p.E_lat[traj, t1], p.E_ref[traj, t1], sdo.lambda_ref, sdo.tau_energy)
        c = jnp.where(sdo.ungated > 0, jnp.float32(1.0), c_gate)
        valid = p.valid[traj, t1] & finite
        bonus = sdo_reward.sdo_bonus(c, d_state, sdo.beta, sdo.tau_distance, valid)
        agree = jnp.where(valid, sdo_reward.agreement(jnp.where(valid, d_state, 0.0), sdo.tau_distance), 0.0)
        return bonus, c, agree

    def step(self, state: State, action: jax.Array, sdo: SDOParams, params: EnvParams | None = None) -> State:
        p = self.params if params is None else params
        cfg = self.cfg
        a = jnp.clip(action, -1.0, 1.0)
        data = state.data.replace(ctrl=a.astype(state.data.ctrl.dtype))

        if self.unroll_substeps:
            for _ in range(cfg.substeps):
                data = mjx.step(self.model, data)
        else:
            def substep(d, _):
                return mjx.step(self.model, d), None

            data, _ = jax.lax.scan(substep, data, None, length=cfg.substeps)
        data = self.refresh(data)
        info = state.info
        traj = info["traj"]
        L = p.ref_len[traj]
        t1 = jnp.minimum(info["t"] + 1, L - 1)
        qpos, qvel = data.qpos, data.qvel
        finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))

        sim = self.sim_state(data)
        ref = self.ref_state(p, traj, t1)
        r_mimic, terms = mimic_reward(cfg.mimic, sim, ref, self.pos_idx, self.quat_idx, action)
        r_mimic = jnp.where(finite, r_mimic, 0.0)
        terms = {f"reward_{k}": jnp.where(finite, v, 0.0).astype(jnp.float32) for k, v in terms.items()}

        bonus, c, agree = self.sdo_terms(p, qpos, qvel, traj, t1, finite, sdo)
        reward = jnp.where(sdo.beta > 0, sdo_reward.total_reward(r_mimic, bonus), r_mimic)  # Eq. 6; beta = 0 -> exactly r_mimic

        z = qpos[2]
        bad_h = (z < p.z_lo[traj] - cfg.height_tolerance) | (z > p.z_hi[traj] + cfg.height_tolerance)
        bad_o = sdo_reward.quat_angle(qpos[3:7], ref.qpos[3:7]) > cfg.orientation_tolerance
        terminated = bad_h | bad_o | ~finite
        step1 = info["step"] + 1
        truncated = (step1 >= cfg.episode_steps) | (t1 >= L - 1)
        done = terminated | truncated

        overflow = physics.warp_overflow(data) if self.backend == "warp" else jnp.bool_(False)
        ep_mimic = info["ep_mimic"] + r_mimic
        ep_sdo = info["ep_sdo"] + bonus
        ep_len = info["ep_length"] + 1
        f = jnp.float32
        metrics = dict(
            mimic=r_mimic, sdo_bonus=bonus, c=c.astype(f), a=agree.astype(f), nan=(~finite).astype(f),
            terminated=terminated.astype(f), truncated=(truncated & ~terminated).astype(f),
            ep_mimic_return=ep_mimic, ep_sdo_return=ep_sdo, ep_length=ep_len.astype(f),
            overflow=overflow.astype(f), **terms,
        )
        rng, k_reset = jax.random.split(info["rng"])
        cont_info = dict(traj=traj, t=t1, step=step1, rng=rng, ep_mimic=ep_mimic, ep_sdo=ep_sdo,
                         ep_length=ep_len, start=info["start"])
        cont = State(data=data, obs=self._obs(qpos, qvel, p, traj, t1), reward=reward, done=done.astype(f),
                     metrics=metrics, info=cont_info)
        fresh = self.reset(k_reset, p)
        sel = lambda x, y: jnp.where(done, x, y)  # noqa: E731
        # Only the integration state is selected; every derived field of mjx.Data (positions, contacts,
        # constraint arrays) is recomputed from qpos/qvel by the next mjx.step, so selecting the whole
        # Data pytree would only cost memory traffic.
        fd, cd = fresh.data, cont.data
        data = cd.replace(qpos=sel(fd.qpos, cd.qpos), qvel=sel(fd.qvel, cd.qvel), act=sel(fd.act, cd.act),
                          ctrl=sel(fd.ctrl, cd.ctrl), qacc_warmstart=sel(fd.qacc_warmstart, cd.qacc_warmstart),
                          time=sel(fd.time, cd.time))
        info = jax.tree.map(sel, dict(fresh.info, rng=rng), cont_info)
        return State(data=data, obs=sel(fresh.obs, cont.obs), reward=reward, done=done.astype(f),
                     metrics=metrics, info=info)
