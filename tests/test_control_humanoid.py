"""Integration: the env on the corpus humanoid (sdo.data.humanoid), one jitted step (slow-ish on CPU)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sdo.config import EnvConfig
from sdo.control.env import ImitationEnv, SDOParams, kinematic_reference
from sdo.control.mimic import max_mimic_reward, mimic_reward

humanoid = pytest.importorskip("sdo.data.humanoid")


@pytest.mark.slow
def test_env_on_real_humanoid():
    try:
        xml = humanoid.build_humanoid_xml()
    except (FileNotFoundError, ImportError) as e:  # pybullet data absent
        pytest.skip(f"humanoid URDF unavailable: {e}")
    m = mujoco.MjModel.from_xml_string(xml)
    layout = humanoid.layout_from_model(m)
    assert (layout.nq, layout.nv) == (35, 34)
    T = 60
    q = np.repeat(m.qpos0[None], T, 0)
    q[:, 2] = 1.0
    q[:, 0] = 0.5 * np.arange(T) / 100.0
    q[:, 7:] += 0.05 * np.sin(np.arange(T)[:, None] / 10.0 + np.arange(m.nq - 7)[None])
    ref = kinematic_reference(m, q, 0.01, layout.site_names)
    env = ImitationEnv(EnvConfig(episode_steps=20), xml, layout, [ref], reset_margin=10)
    assert env.observation_size == 2 * 33 + 2 * 34 + 2 and env.action_size == m.nu
    # the kinematically replayed reference scores MimicReward's maximum through the MJX path
    p = env.params
    d = env.data0.replace(qpos=p.ref_qpos[0, 17], qvel=p.ref_qvel[0, 17])
    sim = env.sim_state(jax.jit(env.refresh)(d))
    r, _ = mimic_reward(env.cfg.mimic, sim, env.ref_state(p, 0, 17), env.pos_idx, env.quat_idx, jnp.zeros(m.nu))
    assert abs(float(r) - max_mimic_reward(env.cfg.mimic)) < 5e-3
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(3):
        s = step(s, jnp.zeros(m.nu), SDOParams.baseline())
    assert np.all(np.isfinite(np.asarray(s.obs))) and float(s.metrics["nan"]) == 0.0
    assert 0.0 < float(s.reward) <= max_mimic_reward(env.cfg.mimic)
