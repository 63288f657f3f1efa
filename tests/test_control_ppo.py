"""PPO + evaluator on a tiny floating-walker tracking task (CPU, tiny sizes, one shared program).

Every training call below runs the same jitted, vmapped chunk (2 runs x 32 envs x 16 steps, 5 updates a
chunk): references, priors and SDO parameters are traced inputs, so nothing recompiles between tests.
"""
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from control_fixtures import SITES, ramp_qpos, tiny_layout, tiny_model, tiny_xml  # noqa: E402

from sdo.config import EnvConfig, MimicConfig, PPOConfig, SDOConfig  # noqa: E402
from sdo.control.env import ImitationEnv, SDOParams, kinematic_reference  # noqa: E402
from sdo.prior.types import Prior  # noqa: E402
from sdo.control.evaluate import evaluate  # noqa: E402
from sdo.control.checkpoint import (is_derived, load_policy, policy_from_runner, restore_runner,  # noqa: E402
                                    serialize_policy, serialize_runner)
from sdo.control.ppo import make_train  # noqa: E402
from sdo.control.train_loop import train_many  # noqa: E402
from sdo.control.rollout_plot import plot_rollout, rollout  # noqa: E402

CHUNK = 5
PC = PPOConfig(num_envs=32, num_steps=16, num_minibatches=4, hidden=[16, 16], learning_rate=3e-3,
               total_timesteps=32 * 16 * 10, checkpoint_every=CHUNK)
FORMAL = SDOParams.from_config(SDOConfig())
UNGATED = SDOParams.from_config(SDOConfig(ungated=True))
BASE = SDOParams.baseline()
K0, K1 = jax.random.PRNGKey(0), jax.random.PRNGKey(1)


def _equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in zip(la, lb))


def _run(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@pytest.fixture(scope="module")
def setup():
    m = tiny_model()
    ref = kinematic_reference(m, ramp_qpos(150), 0.01, SITES)
    cfg = EnvConfig(episode_steps=60, mimic=MimicConfig(sites=["upper_body", "right_foot", "left_foot", "head"]))
    env = ImitationEnv(cfg, tiny_xml(gravity=False, damping=20.0), tiny_layout(), [ref], reset_margin=60)
    L = ref.qpos.shape[0]
    # a prior whose target leads the reference by 2 frames, with a small offset; first 3 frames invalid
    tq = np.concatenate([ref.qpos[2:], ref.qpos[-1:].repeat(2, 0)]) + np.r_[np.zeros(7), 0.05 * np.ones(4)]
    tv = np.concatenate([ref.qvel[2:], ref.qvel[-1:].repeat(2, 0)])
    valid = np.ones(L, bool)
    valid[:3] = False
    prior = Prior(tq, tv, np.linspace(0.0, 1.5, L), np.linspace(0.5, 0.0, L), valid, np.full(11, 0.2), np.ones(10))
    prior0 = dataclasses.replace(prior, E_lat=np.zeros(L), E_ref=np.zeros(L))
    nan_ref = ref._replace(qvel=ref.qvel + 1e30)
    params = dict(base=env.make_params([ref]), prior=env.make_params([ref], prior),
                  zeroE=env.make_params([ref], prior0), nan=env.make_params([nan_ref]))
    trainer = make_train(PC, env)
    return env, trainer, params


def _train(setup, pkey, sdos, keys, n=CHUNK, **kw):
    env, trainer, params = setup
    return train_many(PC, env, jnp.stack(keys), SDOParams.stack(sdos), params[pkey], num_updates=n,
                      trainer=trainer, **kw)


@pytest.fixture(scope="module")
def baseline_run(setup):
    return _train(setup, "base", [BASE, BASE], [K0, K1])


@pytest.fixture(scope="module")
def sdo_run(setup):
    return _train(setup, "prior", [FORMAL, UNGATED], [K0, K1])


def test_beta_zero_is_bit_identical_to_baseline(setup, baseline_run):
    """Baseline condition (no prior) vs SDO with beta = 0 (gated and ungated): identical training."""
    res = _train(setup, "prior", [FORMAL._replace(beta=np.float32(0.0)), UNGATED._replace(beta=np.float32(0.0))], [K0, K1])
    # everything (params, optimiser, normalisers, env states, rng) except the env's c/a diagnostics,
    # which report the (unused) prior's gate values
    strip = lambda r: r._replace(env_state=r.env_state.replace(metrics={k: v for k, v in r.env_state.metrics.items() if k not in ("c", "a")}))
    assert _equal(strip(res.runner), strip(baseline_run.runner))
    for i in range(2):
        for ra, rb in zip(res.metrics[i], baseline_run.metrics[i]):
            for k in ("train/mimic_reward", "train/loss", "train/value_loss", "train/mimic_return"):
                assert np.array_equal(ra[k], rb[k], equal_nan=True), k
            assert ra["train/sdo_bonus"] == 0.0
    print(f"[ppo] compile {baseline_run.compile_s:.1f}s, steps/s (2 runs x 32 envs) {res.sps:.0f}")


def test_ungated_equals_sdo_with_unit_gain(setup, sdo_run, baseline_run):
    same = _train(setup, "zeroE", [FORMAL, UNGATED], [K0, K0])  # E_lat = E_ref = 0 -> c = 1
    assert same.metrics[0][0]["train/sdo_bonus"] > 0.0
    assert _equal(_run(same.runner.params, 0), _run(same.runner.params, 1))
    gated = _train(setup, "prior", [FORMAL, UNGATED], [K0, K0])  # c < 1: the gate changes training
    assert not _equal(_run(gated.runner.params, 0), _run(gated.runner.params, 1))
    assert gated.metrics[0][0]["train/c"] < 1.0 and gated.metrics[1][0]["train/c"] == 1.0
    assert not _equal(_run(sdo_run.runner.params, 0), _run(baseline_run.runner.params, 0))  # beta > 0 acts


def test_reward_term_metrics(sdo_run, baseline_run):
    """Every update logs train/reward/<term> for each MimicReward term and the SDO bonus, c, a; the
    mimic terms' per-step means sum to the mean MimicReward (it is clipped at 0 only on hopeless steps)."""
    from sdo.control.mimic import MIMIC_TERMS

    names = [*MIMIC_TERMS, "sdo_bonus", "c", "a"]
    for res in (sdo_run, baseline_run):
        for rows in res.metrics:
            for row in rows:
                assert {f"train/reward/{t}" for t in names} <= set(row)
                total = sum(row[f"train/reward/{t}"] for t in MIMIC_TERMS)
                assert total <= row["train/mimic_reward"] + 1e-5
                np.testing.assert_allclose(total, row["train/mimic_reward"], rtol=1e-3)
                for t in ("sdo_bonus", "c", "a"):
                    assert row[f"train/reward/{t}"] == row[f"train/{t}"]
                assert row["train/reward/action_penalty"] <= 0.0
    assert sdo_run.metrics[0][-1]["train/reward/sdo_bonus"] > 0.0
    assert baseline_run.metrics[0][-1]["train/reward/sdo_bonus"] == 0.0


def test_vmapped_runs_equal_single_runs(setup, sdo_run):
    """A run trained alone equals the same run inside a vmapped group to float rounding (not bit for
    bit: XLA batches the group's arithmetic differently, about 1e-6 in the weights after 5 updates).
    Runs never share statistics. Results therefore record their group (``group_keys``)."""
    env, trainer, params = setup
    init = trainer.compiled_init(False)
    chunk = trainer.compiled_chunk(CHUNK, False)
    for i, (k, sp) in enumerate([(K0, FORMAL), (K1, UNGATED)]):
        r, m = chunk(init(k, params["prior"]), sp, params["prior"])
        for a, b in zip(jax.tree_util.tree_leaves(r.params), jax.tree_util.tree_leaves(_run(sdo_run.runner.params, i))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-5)
        np.testing.assert_allclose(np.asarray(m["train/mimic_reward"]),
                                   [row["train/mimic_reward"] for row in sdo_run.metrics[i]], rtol=1e-3)


def test_checkpoint_resume_is_bit_identical(setup, sdo_run):
    env, trainer, params = setup
    saved = {}
    full = _train(setup, "prior", [FORMAL, UNGATED], [K0, K1], n=2 * CHUNK,
                  checkpoint_fn=lambda u, r: saved.setdefault(u, serialize_runner(r)))
    assert sorted(saved) == [CHUNK, 2 * CHUNK]
    template = jax.eval_shape(jax.vmap(trainer.init, in_axes=(0, None)), jnp.stack([K0, K1]), params["prior"])
    restored = restore_runner(template, saved[CHUNK])
    # the first chunk equals a separate 5-update run in everything a checkpoint keeps (derived physics
    # fields are left out and restored as zeros; the next step recomputes them)
    kept = [(p, x) for p, x in jax.tree_util.tree_flatten_with_path(restored)[0] if not is_derived(p)]
    ref = [x for p, x in jax.tree_util.tree_flatten_with_path(sdo_run.runner)[0] if not is_derived(p)]
    assert len(kept) == len(ref) and all(np.array_equal(np.asarray(a), np.asarray(b)) for (_, a), b in zip(kept, ref))
    assert any(is_derived(p) for p, _ in jax.tree_util.tree_flatten_with_path(restored)[0])
    full_bytes = sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(sdo_run.runner))
    assert len(saved[CHUNK]) < 0.5 * full_bytes  # the derived fields are most of an env state
    resumed = _train(setup, "prior", [FORMAL, UNGATED], [K0, K1], n=2 * CHUNK, runner=restored)
    assert _equal(resumed.runner, full.runner)
    for i in range(2):
        assert [r["train/update"] for r in resumed.metrics[i]] == list(range(CHUNK + 1, 2 * CHUNK + 1))
        for ra, rb in zip(resumed.metrics[i], full.metrics[i][CHUNK:]):
            assert all(np.array_equal(ra[k], rb[k], equal_nan=True) for k in ra if k != "train/sps")
    with pytest.raises(ValueError, match="restore_runner"):
        restore_runner(template, serialize_runner(_run(sdo_run.runner, 0)))


def test_policy_file_roundtrip_and_refusal(sdo_run):
    actor, stats = policy_from_runner(sdo_run.runner, 1)
    cfg = PPOConfig(hidden=[16, 16])
    got, st, meta = load_policy(serialize_policy(actor, stats, cfg))
    assert _equal(got, actor) and _equal(st, stats) and meta["hidden"] == [16, 16]
    with pytest.raises(ValueError, match="not a readable policy file"):
        load_policy(b"garbage", "runs/x/artifacts/policy.msgpack")


def test_nan_physics_fails_run_with_reason(setup):
    res = _train(setup, "nan", [BASE, FORMAL], [K0, K1])
    assert all(isinstance(f, str) and "non-finite" in f for f in res.failures), res.failures
    assert sum(r["train/nan_count"] for r in res.metrics[0]) > 0


def test_ppo_improves_and_evaluator(setup, tmp_path):
    env, trainer, params = setup
    res = _train(setup, "base", [BASE, BASE], [K0, K1], n=20 * CHUNK)
    assert res.failures == [None, None]
    for i in range(2):
        r = np.array([row["train/mimic_reward"] for row in res.metrics[i]])
        assert r[-10:].mean() > r[:10].mean() + 0.15, (r[:10].mean(), r[-10:].mean())
    actor, stats = policy_from_runner(res.runner, 0)
    ev = evaluate(actor, stats, env, n_envs=8, steps=90, env_params=params["base"], seed=3)
    ev2 = evaluate(actor, stats, env, n_envs=8, steps=90, env_params=params["base"], seed=3)
    assert ev == ev2  # same seed -> same numbers
    zero = jax.tree.map(jnp.zeros_like, actor)
    ev0 = evaluate(zero, stats, env, n_envs=8, steps=90, env_params=params["base"], seed=3)
    assert ev["eval_return"] > 1.2 * ev0["eval_return"], (ev, ev0)
    # counting rule: 90 steps, episodes of <= 60 steps -> every env finishes one and its trailing one is dropped
    assert ev0["eval_finished"] >= 8 and ev0["eval_episodes"] == ev0["eval_finished"]
    assert 0 < ev0["eval_episode_length"] <= 60
    ro = rollout(actor, stats, env, traj=0, start=0, steps=50, env_params=params["base"])
    assert ro["sim_qpos"].shape == (50, 11) and ro["ref_qpos"].shape == (50, 11)
    png = plot_rollout(ro, tmp_path / "rollout.png", joint_names=("rhip", "rknee", "lhip", "lknee"))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print(f"[ppo] eval trained {ev['eval_return']:.2f} vs zero-action {ev0['eval_return']:.2f}")


def test_bf16_compute_dtype_stays_out_of_identity_and_trains(setup, baseline_run):
    """PPOConfig.compute_dtype: unset keeps the dump (so stored run keys); bfloat16 runs the MLPs' arrays
    in bfloat16 with float32 parameters, outputs close to float32's, and trains deterministically."""
    from sdo.control.ppo import _mlp
    assert "compute_dtype" not in PC.model_dump()
    b16 = PC.model_copy(update={"compute_dtype": "bfloat16"})
    assert PPOConfig(**b16.model_dump()).model_dump()["compute_dtype"] == "bfloat16"
    with pytest.raises(ValueError, match="compute_dtype"):
        PPOConfig(compute_dtype="float16")
    env, trainer, params = setup
    actor = baseline_run.runner.params["actor"]
    a0 = _run(actor, 0)
    obs = jax.random.normal(K0, (64, env.observation_size))
    y32, y16 = _mlp(a0, obs, jnp.tanh), _mlp(a0, obs, jnp.tanh, jnp.bfloat16)
    assert y16.dtype == jnp.float32
    err = float(jnp.max(jnp.abs(y16 - y32)) / jnp.max(jnp.abs(y32)))
    assert 0.0 < err < 0.05, err  # bfloat16 differs (8-bit mantissa) but not by much
    tr16 = make_train(b16, env)
    runs = [train_many(b16, env, jnp.stack([K0, K1]), SDOParams.stack([BASE, BASE]), params["base"],
                       num_updates=CHUNK, trainer=tr16) for _ in range(2)]
    assert runs[0].failures == [None, None]
    assert jax.tree.leaves(runs[0].runner.params)[0].dtype == jnp.float32
    assert _equal(runs[0].runner.params, runs[1].runner.params)  # a seed fixes a run
    assert not _equal(runs[0].runner.params, baseline_run.runner.params)  # the dtype is used
    r = np.array([row["train/mimic_reward"] for row in runs[0].metrics[0]])
    r32 = np.array([row["train/mimic_reward"] for row in baseline_run.metrics[0]])
    assert np.all(np.isfinite(r)) and np.allclose(r, r32, atol=0.05), (r, r32)
