"""The physics-backend plumbing (EnvConfig.backend, Warp buffer sizing, refusal), on the CPU.

Warp itself needs warp-lang and a CUDA GPU; the tests marked ``gpu`` run in a device call
(``python -m pytest -m gpu``) and are skipped elsewhere.
"""
import json
import subprocess
import sys
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from control_fixtures import SITES, TINY_XML, tiny_layout, tiny_qpos
from sdo.config import EnvConfig, MimicConfig
from sdo.control import physics

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
DATASET = ROOT / "data" / "dataset.npz"


def test_backend_left_out_of_identity_until_set():
    assert "backend" not in EnvConfig().model_dump()
    assert EnvConfig().model_dump_json() == EnvConfig(backend=None).model_dump_json()
    d = EnvConfig(backend="warp").model_dump()
    assert d["backend"] == "warp"
    assert EnvConfig(backend="jax").model_dump()["backend"] == "jax"
    with pytest.raises(Exception, match="backend"):
        EnvConfig(backend="cuda")


def test_contacts_per_pair_table():
    assert physics.contacts_per_pair(0, 6) == 4  # box on plane
    assert physics.contacts_per_pair(3, 0) == 2  # capsule on plane
    assert physics.contacts_per_pair(0, 2) == 1  # sphere on plane
    assert physics.contacts_per_pair(7, 7) == 50  # unknown pair: MuJoCo's per-pair cap


def test_buffer_sizes_tiny_model():
    m = mujoco.MjModel.from_xml_string(TINY_XML)
    b = physics.warp_buffer_sizes(m, 100)
    # floor x two sphere feet: 2 contacts, condim 3 pyramidal -> 4 rows each; limited hinges 1 row each
    assert b["contacts_per_world"] == 2
    assert b["naconmax"] == 200
    assert b["njmax"] == 2 * 4 + int(m.jnt_limited.sum())
    with pytest.raises(ValueError, match="worlds"):
        physics.warp_buffer_sizes(m, 0)


@pytest.mark.skipif(not DATASET.exists(), reason="data/dataset.npz is committed; absent only in a partial checkout")
def test_buffer_sizes_bound_measured_humanoid():
    """The bound holds on the corpus humanoid: MuJoCo's own contact and row counts over reference
    frames and random-torque rollouts (falls included) never exceed it."""
    from sdo.data.dataset import MotionDataset

    ds = MotionDataset.load(DATASET)
    m = mujoco.MjModel.from_xml_string(ds.model_xml)
    b = physics.warp_buffer_sizes(m, 1)
    assert b["contacts_per_world"] == 8 and b["njmax"] == 60
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    tr = ds.trajectories[ds.roles["formal"][0]]
    most_con = most_efc = 0
    for k in range(6):
        t0 = int(rng.integers(0, len(tr.qpos) - 1))
        d.qpos[:], d.qvel[:] = tr.qpos[t0], tr.qvel[t0]
        mujoco.mj_forward(m, d)
        for s in range(600):
            if s % 5 == 0:
                d.ctrl[:] = rng.uniform(-1, 1, m.nu)
            mujoco.mj_step(m, d)
            most_con, most_efc = max(most_con, d.ncon), max(most_efc, d.nefc)
    assert 0 < most_con <= b["contacts_per_world"]
    assert 0 < most_efc <= b["njmax"]


def test_site_velocity_from_cdof_matches_com_vel():
    """The Warp path's body velocities (ancestor sum of cdof * qvel) are MJX's com_vel."""
    m = mujoco.MjModel.from_xml_string(TINY_XML)
    mx = mjx.put_model(m)
    q = tiny_qpos(20)[7]
    d = mjx.make_data(mx).replace(qpos=jnp.asarray(q, jnp.float32),
                                  qvel=jnp.asarray(np.linspace(-1, 1, m.nv), jnp.float32))
    d = mjx.com_vel(mx, mjx.com_pos(mx, mjx.kinematics(mx, d)))
    bodies = np.arange(m.nbody)
    A = physics.ancestor_dof_matrix(m, bodies)
    cvel = A @ np.asarray(d.cdof * d.qvel[:, None])
    np.testing.assert_allclose(cvel, np.asarray(d.cvel), atol=1e-5)
    assert np.abs(cvel).max() > 0.1


def test_backend_problem_messages(monkeypatch):
    assert physics.backend_problem(None) is None and physics.backend_problem("jax") is None
    assert "unknown backend" in physics.backend_problem("cuda")
    monkeypatch.setitem(sys.modules, "warp", None)  # import warp -> ImportError
    assert "warp-lang" in physics.backend_problem("warp")
    monkeypatch.setitem(sys.modules, "warp", types.ModuleType("warp"))
    monkeypatch.delenv("SDO_WARP_ALLOW_CPU", raising=False)
    if not any(d.platform in ("gpu", "cuda") for d in jax.devices()):
        assert "CUDA GPU" in physics.backend_problem("warp")


def test_env_refuses_warp_without_gpu(monkeypatch):
    from sdo.control.env import ImitationEnv, kinematic_reference

    monkeypatch.setitem(sys.modules, "warp", None)
    m = mujoco.MjModel.from_xml_string(TINY_XML)
    ref = kinematic_reference(m, tiny_qpos(60), 0.01, SITES)
    cfg = EnvConfig(backend="warp", mimic=MimicConfig(sites=list(SITES)))
    with pytest.raises(ValueError, match="EnvConfig.backend: backend 'warp' needs the warp-lang"):
        ImitationEnv(cfg, TINY_XML, tiny_layout(), [ref])


@pytest.mark.slow
def test_cli_refuses_warp_before_anything_runs(tmp_path):
    """`backend: warp` where it cannot run: exit 2, one line naming the field, nothing written."""
    store = tmp_path / "runs"
    code = ("import sys; sys.modules['warp'] = None; from sdo.orchestrate.cli import main; "
            f"sys.exit(main(['experiments/quickstart.yaml', '--set', 'formal.env.backend=warp', '--store', "
            f"{str(store)!r}, '--no-mlflow', '--executor', 'inprocess']))")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("Failed to import")]
    assert len(lines) == 1 and "formal.env.backend" in lines[0] and "warp" in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not store.exists() or not any(store.rglob("*.json"))


def _gpu_warp() -> bool:
    return physics.backend_problem("warp") is None and any(d.platform in ("gpu", "cuda") for d in jax.devices())


@pytest.mark.gpu
@pytest.mark.skipif(not _gpu_warp(), reason="needs warp-lang and a CUDA GPU (run in a device call)")
def test_warp_env_matches_jax_first_steps_and_trains():
    """On the GPU: from the same reference states and torques the Warp env's first steps and rewards
    are the JAX env's (before chaos separates them), overflow stays 0, and a tiny PPO run trains and
    resumes from its checkpoint to the same numbers."""
    from bench_ppo import synthetic_prior  # noqa: PLC0415
    from sdo.config import PPOConfig, SDOConfig
    from sdo.control.env import ImitationEnv, SDOParams, reference_from_trajectory
    from sdo.control.checkpoint import restore_runners, serialize_runner
    from sdo.control.ppo import make_train
    from sdo.control.train_loop import train_many
    from sdo.data.dataset import MotionDataset

    ds = MotionDataset.load(DATASET)
    ref = reference_from_trajectory(ds.trajectories[ds.roles["formal"][0]])
    prior = synthetic_prior(ref, ds.layout.nq, ds.layout.nv)
    out = {}
    for b in ("jax", "warp"):
        env = ImitationEnv(EnvConfig(backend=b), ds.model_xml, ds.layout, [ref], [prior], worlds=64)
        st = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 64))
        acts = jnp.clip(0.3 * jax.random.normal(jax.random.PRNGKey(1), (3, 64, env.action_size)), -1, 1)
        sdo = SDOParams.from_config(SDOConfig())

        def body(s, a, env=env, sdo=sdo):
            n = jax.vmap(env.step, in_axes=(0, 0, None))(s, a, sdo)
            return n, (n.data.qpos, n.reward, n.metrics["overflow"])

        _, out[b] = jax.jit(lambda s, body=body, acts=acts: jax.lax.scan(body, s, acts))(st)
    assert float(jnp.sum(out["warp"][2])) == 0.0
    assert float(jnp.max(jnp.abs(out["warp"][0][0] - out["jax"][0][0]))) < 1e-3
    assert float(jnp.max(jnp.abs(out["warp"][1][0] - out["jax"][1][0]))) < 1e-2
    env = ImitationEnv(EnvConfig(backend="warp", episode_steps=50), ds.model_xml, ds.layout, [ref], [prior],
                       worlds=128)
    pc = PPOConfig(num_envs=64, num_steps=8, num_minibatches=4, hidden=[32, 32], checkpoint_every=1,
                   total_timesteps=64 * 8 * 3)
    tr = make_train(pc, env)
    rngs = jnp.stack([jax.random.PRNGKey(i) for i in range(2)])
    sp = SDOParams.stack([SDOParams.baseline(), SDOParams.from_config(SDOConfig())])
    saved = {}

    def ck(u, r):
        saved[u] = [serialize_runner(r, index=i) for i in range(2)]

    res = train_many(pc, env, rngs, sp, trainer=tr, checkpoint_fn=ck)
    assert res.failures == [None, None]
    assert all(m[-1]["train/overflow_count"] == 0 for m in res.metrics)
    runner = restore_runners(tr.compiled_init(True)(rngs, env.params), saved[1])
    res2 = train_many(pc, env, rngs, sp, trainer=tr, runner=runner)
    a = [m[-1]["train/mimic_reward"] for m in res.metrics]
    b = [m[-1]["train/mimic_reward"] for m in res2.metrics]
    # Warp is not bitwise deterministic on the GPU (atomics): a resumed run is close, not identical
    np.testing.assert_allclose(a, b, rtol=0.05)
    print(json.dumps(dict(resumed=b, uninterrupted=a)))
