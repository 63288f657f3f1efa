"""ImitationEnv + MimicReward on a tiny humanoid-like model (CPU, tiny sizes)."""
import sys
from types import SimpleNamespace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from control_fixtures import SITES, TINY_XML, tiny_layout, tiny_model, tiny_qpos, tiny_xml  # noqa: E402

from sdo.config import EnvConfig, MimicConfig  # noqa: E402
from sdo.control.env import REWARD_TERM_KEYS, ImitationEnv, SDOParams, kinematic_reference  # noqa: E402
from sdo.prior.types import Prior, as_prior  # noqa: E402
from sdo.control.mimic import (MIMIC_TERMS, max_mimic_reward, mimic_distances, mimic_reward,  # noqa: E402
                              mimic_terms)

N_ENVS = 6


@pytest.fixture(scope="module")
def env():
    m = tiny_model()
    refs = [kinematic_reference(m, tiny_qpos(120), 0.01, SITES),
            kinematic_reference(m, tiny_qpos(90, phase=1.0, yaw_rate=-0.2), 0.01, SITES)]
    cfg = EnvConfig(episode_steps=10, mimic=MimicConfig(sites=["upper_body", "right_foot", "left_foot", "head"]))
    # floating variant (no floor, no joint limits): a much smaller MJX program to compile on CPU; contacts
    # are exercised by tests/test_control_humanoid.py
    return ImitationEnv(cfg, tiny_xml(gravity=False), tiny_layout(), refs, reset_margin=20)


@pytest.fixture(scope="module")
def fns(env):
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None, None)))
    return reset, step


def test_shapes_and_reset_copies_reference(env, fns):
    reset, _ = fns
    s = reset(jax.random.split(jax.random.PRNGKey(0), N_ENVS), env.params)
    assert s.obs.shape == (N_ENVS, env.observation_size) and s.obs.dtype == jnp.float32
    p = env.params
    for i in range(N_ENVS):
        tr, t = int(s.info["traj"][i]), int(s.info["t"][i])
        np.testing.assert_array_equal(np.asarray(s.data.qpos[i]), np.asarray(p.ref_qpos[tr, t]))
        # absolute root x,y copied: the reference never starts near the origin in this fixture
        assert abs(float(s.data.qpos[i, 0]) - 1.0) < 1.0 and abs(float(s.data.qpos[i, 1]) + 2.0) < 1.0
        L = int(p.ref_len[tr])
        assert 0 <= t < L - 1 - min(20, L // 2)
    assert len(set(np.asarray(s.info["traj"]).tolist())) == 2  # both references drawn


def test_mimic_reward_of_replayed_reference_is_maximal(env):
    """The reference replayed kinematically through the env's own sim-side path scores the maximum."""
    p = env.params
    refresh = jax.jit(env.refresh)
    best = max_mimic_reward(env.cfg.mimic)
    for tr, t in [(0, 0), (0, 57), (1, 33)]:
        d = env.data0.replace(qpos=p.ref_qpos[tr, t], qvel=p.ref_qvel[tr, t])
        sim = env.sim_state(refresh(d))
        ref = env.ref_state(p, tr, t)
        r, terms = mimic_reward(env.cfg.mimic, sim, ref, env.pos_idx, env.quat_idx, jnp.zeros(4))
        assert abs(float(r) - best) < 2e-3, (tr, t, float(r), {k: float(v) for k, v in terms.items()})
        # a perturbed hinge, velocity or out-of-bounds action all score strictly less
        d2 = d.replace(qpos=d.qpos.at[8].add(0.2), qvel=d.qvel.at[7].add(1.0))
        r2, _ = mimic_reward(env.cfg.mimic, env.sim_state(refresh(d2)), ref, env.pos_idx, env.quat_idx, jnp.zeros(4))
        assert float(r2) < float(r) - 1e-3
        r3, t3 = mimic_reward(env.cfg.mimic, sim, ref, env.pos_idx, env.quat_idx, jnp.full(4, 2.0))
        np.testing.assert_allclose(float(t3["action_penalty"]), -0.01 * 4.0, rtol=1e-6)  # a negative term
        np.testing.assert_allclose(float(r3), float(r) - 0.04, atol=1e-5)
    assert best == pytest.approx(1.6)


def test_mimic_terms_are_the_weighted_distances_and_sum_to_the_reward(env):
    """Each named term is w_k exp(-k_k d_k) with the config's weights and scales (the penalty its
    negative), and the terms sum to MimicReward wherever it is not clipped."""
    p = env.params
    cfg = MimicConfig(sites=list(env.cfg.mimic.sites), w_qpos=0.7, w_qvel=0.05, w_rpos=0.2, w_rquat=0.3, w_rvel=0.15,
                      k_qpos=3.0, k_qvel=0.2, k_rpos=50.0, k_rquat=4.0, k_rvel=0.3, action_penalty=0.02)
    action = jnp.array([1.5, -0.2, -3.0, 0.9])
    sim = env.ref_state(p, 0, 40)
    sim = sim._replace(qpos=sim.qpos.at[8].add(0.3), qvel=sim.qvel.at[7].add(0.5))
    ref = env.ref_state(p, 0, 41)
    r, terms = mimic_reward(cfg, sim, ref, env.pos_idx, env.quat_idx, action)
    assert tuple(terms) == MIMIC_TERMS
    d = mimic_distances(sim, ref, env.pos_idx, env.quat_idx)
    w = dict(qpos=(0.7, 3.0), qvel=(0.05, 0.2), rpos=(0.2, 50.0), rquat=(0.3, 4.0), rvel_ang=(0.15, 0.3),
             rvel_lin=(0.15, 0.3))
    for k, (wk, kk) in w.items():
        np.testing.assert_allclose(float(terms[k]), wk * np.exp(-kk * float(d[k])), rtol=1e-5, err_msg=k)
        assert 0.0 < float(terms[k]) <= wk
    np.testing.assert_allclose(float(terms["action_penalty"]), -0.02 * (0.5 + 2.0), rtol=1e-6)
    assert float(r) > 0.0
    np.testing.assert_allclose(sum(float(v) for v in terms.values()), float(r), rtol=1e-6)
    assert mimic_terms(cfg, d, 0.0)["action_penalty"] == 0.0


def test_step_metrics_carry_the_reward_terms(env, fns):
    """The env's step puts each term in its metrics (reward_<term>); they sum to ``mimic``."""
    reset, step = fns
    s = reset(jax.random.split(jax.random.PRNGKey(4), N_ENVS), env.params)
    assert set(REWARD_TERM_KEYS) <= set(s.metrics)
    a = jnp.asarray(np.random.default_rng(0).uniform(-1.6, 1.6, (N_ENVS, 4)), jnp.float32)
    for _ in range(3):
        s = step(s, a, SDOParams.baseline(), env.params)
        mimic = np.asarray(s.metrics["mimic"])
        terms = np.stack([np.asarray(s.metrics[k]) for k in REWARD_TERM_KEYS])
        assert terms.dtype == np.float32 and terms.shape == (len(MIMIC_TERMS), N_ENVS)
        on = mimic > 0
        assert on.sum() >= N_ENVS // 2
        np.testing.assert_allclose(terms.sum(axis=0)[on], mimic[on], rtol=1e-5)
        pen = 0.01 * np.sum(np.maximum(np.abs(np.asarray(a)) - 1.0, 0.0), axis=1)
        np.testing.assert_allclose(np.asarray(s.metrics["reward_action_penalty"]), -pen, rtol=1e-5)
        w = env.cfg.mimic
        for k, wk in (("qpos", w.w_qpos), ("qvel", w.w_qvel), ("rpos", w.w_rpos), ("rquat", w.w_rquat),
                      ("rvel_ang", w.w_rvel), ("rvel_lin", w.w_rvel)):
            v = np.asarray(s.metrics[f"reward_{k}"])
            assert np.all((v >= 0) & (v <= wk + 1e-6)), k


def test_mimic_nan_and_clip(env):
    p = env.params
    ref = env.ref_state(p, 0, 5)
    bad = ref._replace(qpos=ref.qpos.at[0].set(jnp.nan))
    r, _ = mimic_reward(env.cfg.mimic, bad, ref, env.pos_idx, env.quat_idx, jnp.zeros(4))
    assert float(r) == 0.0
    r, _ = mimic_reward(env.cfg.mimic, ref, ref, env.pos_idx, env.quat_idx, jnp.full(4, 1e4))
    assert float(r) == 0.0  # clipped at 0


def test_rsi_draws_new_starts_after_done(env, fns):
    reset, step = fns
    s = reset(jax.random.split(jax.random.PRNGKey(1), N_ENVS), env.params)
    first = np.asarray(s.info["start"]).copy()
    sp = SDOParams.baseline()
    starts = [[] for _ in range(N_ENVS)]
    n_done = 0
    for _ in range(25):  # episode_steps = 10, so every env resets at least twice
        s = step(s, jnp.zeros((N_ENVS, 4)), sp, env.params)
        done = np.asarray(s.done) > 0
        n_done += done.sum()
        for i in np.nonzero(done)[0]:
            starts[i].append((int(s.info["traj"][i]), int(s.info["start"][i])))
            assert int(s.info["step"][i]) == 0 and int(s.info["t"][i]) == int(s.info["start"][i])
    assert n_done >= 2 * N_ENVS
    for i in range(N_ENVS):
        assert len(starts[i]) >= 2
        # the new starts are fresh draws: not all equal to each other or to the first start
        assert len(set(starts[i]) | {(-1, int(first[i]))}) >= 3
    flat = [x for ss in starts for x in ss]
    assert len(set(flat)) > len(flat) // 2


def test_nan_physics_is_flagged_and_reset(env, fns):
    reset, step = fns
    s = reset(jax.random.split(jax.random.PRNGKey(2), N_ENVS), env.params)
    s = s.replace(data=s.data.replace(qvel=s.data.qvel.at[0, 6].set(jnp.nan)))
    s2 = step(s, jnp.zeros((N_ENVS, 4)), SDOParams.baseline(), env.params)
    assert float(s2.metrics["nan"][0]) == 1.0 and float(s2.done[0]) == 1.0
    assert float(s2.reward[0]) == 0.0 and float(s2.metrics["terminated"][0]) == 1.0
    assert np.all(np.isfinite(np.asarray(s2.data.qpos))) and np.all(np.isfinite(np.asarray(s2.obs)))
    assert np.all(np.asarray(s2.metrics["nan"][1:]) == 0.0)
    assert all(float(s2.metrics[k][0]) == 0.0 for k in REWARD_TERM_KEYS)  # a NaN step's terms are 0, like its reward


def test_sdo_bonus_in_step_and_beta_zero(env, fns):
    reset, step = fns
    p0 = env.params
    T = p0.ref_qpos.shape[1]
    priors = []
    for r in range(2):
        L = int(p0.ref_len[r])
        rq = np.asarray(p0.ref_qpos[r, :L])
        rv = np.asarray(p0.ref_qvel[r, :L])
        valid = np.ones(L, bool)
        valid[:3] = False
        priors.append(Prior(rq, rv, np.full(L, 0.3), np.full(L, 0.1), valid, np.full(11, 0.2), np.full(10, 1.0)))
    m = tiny_model()
    refs = [kinematic_reference(m, tiny_qpos(120), 0.01, SITES),
            kinematic_reference(m, tiny_qpos(90, phase=1.0, yaw_rate=-0.2), 0.01, SITES)]
    pp = env.make_params(refs, priors)
    assert pp.ref_qpos.shape == p0.ref_qpos.shape and T == 120
    keys = jax.random.split(jax.random.PRNGKey(3), N_ENVS)
    s = reset(keys, pp)
    a = 0.3 * jnp.ones((N_ENVS, 4))
    formal = SDOParams(np.float32(0.05), np.float32(2.0), np.float32(1.0), np.float32(0.5), np.float32(0.0))
    ungated = formal._replace(ungated=np.float32(1.0))
    s_f = step(s, a, formal, pp)
    s_u = step(s, a, ungated, pp)
    s_b = step(reset(keys, p0), a, SDOParams.baseline(), p0)
    s_0 = step(s, a, formal._replace(beta=np.float32(0.0)), pp)
    valid_t = np.asarray(s.info["t"]) + 1 >= 3  # frames 0-2 of the prior are invalid
    assert valid_t.sum() >= 3 and (~valid_t).sum() >= 1
    c = np.asarray(s_f.metrics["c"])
    np.testing.assert_allclose(c[valid_t], np.exp(-(0.3 + 2 * 0.1)), rtol=1e-5)  # Eq. 14
    assert np.all(np.asarray(s_u.metrics["c"]) == 1.0)
    bonus = np.asarray(s_f.metrics["sdo_bonus"])
    assert np.all((bonus[valid_t] > 0) & (bonus[valid_t] <= 0.05))
    assert np.all(bonus[~valid_t] == 0.0)  # invalid prior entries give exactly 0
    np.testing.assert_allclose(np.asarray(s_f.reward), np.asarray(s_f.metrics["mimic"]) + bonus, rtol=1e-6)
    # beta = 0 (with a prior) and the baseline (no prior) give bit-identical rewards and states
    np.testing.assert_array_equal(np.asarray(s_0.reward), np.asarray(s_b.reward))
    np.testing.assert_array_equal(np.asarray(s_0.obs), np.asarray(s_b.obs))
    assert np.all(np.asarray(s_0.metrics["sdo_bonus"]) == 0.0)


def test_bad_inputs_raise(env):
    m = tiny_model()
    ref = kinematic_reference(m, tiny_qpos(50), 0.01, SITES)
    with pytest.raises(ValueError, match="site 'nope'"):
        ImitationEnv(EnvConfig(mimic=MimicConfig(sites=["upper_body", "nope"])), TINY_XML, tiny_layout(), [ref])
    bad = SimpleNamespace(target_qpos=ref.qpos, target_qvel=ref.qvel, E_lat=np.zeros(3), E_ref=np.zeros(50),
                          valid=np.ones(50, bool), s_q=np.ones(11), s_qd=np.ones(10))
    with pytest.raises(ValueError, match=r"priors\[0\]\.E_lat: shape"):  # a duck-typed prior is checked as a Prior
        env.make_params([ref], bad)
    with pytest.raises(ValueError, match=r"Prior\.E_lat: shape"):
        Prior(ref.qpos, ref.qvel, np.zeros(3), np.zeros(50), np.ones(50, bool), np.ones(11), np.ones(10))
    short = Prior(ref.qpos[:40], ref.qvel[:40], np.zeros(40), np.zeros(40), np.ones(40, bool), np.ones(11), np.ones(10))
    with pytest.raises(ValueError, match=r"priors\[0\]\.target_qpos: shape"):  # frames must match the reference
        env.make_params([ref], short)
    with pytest.raises(ValueError, match=r"references\[0\]\.qvel"):
        env.make_params([ref._replace(qvel=ref.qvel[:, :5])])


def test_prior_is_validated_and_masked_once_when_made():
    T = 6
    tq, tv = np.full((T, 11), 0.5), np.full((T, 10), 0.25)
    tq[0] = np.nan  # an invalid frame may hold anything
    valid = np.array([False, True, True, True, True, False])
    p = Prior(tq, tv, np.arange(T, dtype=float), np.ones(T), valid, np.full(11, 0.2), np.ones(10))
    assert np.all(p.target_qpos[~valid][:, [0, 1, 2, 4, 5, 6, 7]] == 0) and np.all(p.target_qpos[~valid, 3] == 1)
    assert np.all(p.target_qvel[~valid] == 0) and np.all(p.E_lat[~valid] == 0) and np.all(p.E_ref[~valid] == 0)
    np.testing.assert_array_equal(p.target_qpos[valid], tq[valid])  # valid frames untouched
    assert np.isnan(tq[0, 0])  # the caller's arrays are left as they were
    assert p.valid.dtype == bool
    nan_valid = tv.copy()
    nan_valid[2, 1] = np.inf
    with pytest.raises(ValueError, match=r"Prior\.target_qvel: non-finite values at valid entries"):
        Prior(tq, nan_valid, np.zeros(T), np.zeros(T), valid, np.full(11, 0.2), np.ones(10))
    with pytest.raises(ValueError, match=r"Prior\.s_qd: .*non-negative"):
        Prior(tq, tv, np.zeros(T), np.zeros(T), valid, np.full(11, 0.2), -np.ones(10))
    with pytest.raises(ValueError, match=r"lacks \['E_ref'"):
        as_prior(SimpleNamespace(target_qpos=tq, target_qvel=tv, E_lat=np.zeros(T), valid=valid,
                                 s_q=np.ones(11), s_qd=np.ones(10)))


def test_solver_choice_reaches_the_model_and_stays_out_of_old_identities():
    import mujoco

    from sdo.orchestrate.spec import sha256_json

    m = tiny_model()
    refs = [kinematic_reference(m, tiny_qpos(60), 0.01, SITES)]
    sites = MimicConfig(sites=["upper_body", "right_foot", "left_foot", "head"])
    kept = ImitationEnv(EnvConfig(mimic=sites), tiny_xml(), tiny_layout(), refs, reset_margin=20)
    cg = ImitationEnv(EnvConfig(mimic=sites, solver="CG", solver_iterations=3), tiny_xml(), tiny_layout(), refs,
                      reset_margin=20)
    assert kept.mj_model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON  # the MJCF's own
    assert cg.mj_model.opt.solver == mujoco.mjtSolver.mjSOL_CG and cg.mj_model.opt.iterations == 3
    assert int(cg.model.opt.solver) == int(mujoco.mjtSolver.mjSOL_CG)  # what MJX steps with
    # unset, the field is not in the dump (stored runs keep their keys); set, it changes the identity
    base = EnvConfig().model_dump(mode="json")
    assert "solver" not in base and EnvConfig.model_validate(base) == EnvConfig()
    dumped = EnvConfig(solver="CG").model_dump(mode="json")
    assert dumped["solver"] == "CG" and sha256_json(dumped) != sha256_json(base)
    with pytest.raises(Exception, match="solver"):
        EnvConfig(solver="PGS")
