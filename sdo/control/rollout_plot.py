"""A deterministic rollout plotted beside its reference (PNG for a person to look at)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sdo.config import PPOConfig
from sdo.io import atomic_write
from sdo.control.env import EnvParams, ImitationEnv, SDOParams
from sdo.control.ppo import RunningStats, actor_mean, normalize_obs

__all__ = ["rollout", "plot_rollout"]


def rollout(policy_params: Any, obs_stats: RunningStats, env: ImitationEnv, *, traj: int = 0, start: int = 0,
            steps: int = 300, env_params: EnvParams | None = None, activation: str = "tanh",
            normalize: bool = True) -> dict:
    """Deterministic rollout from reference ``traj`` frame ``start`` until the first episode end or
    ``steps`` steps. Returns numpy arrays ``sim_qpos (K, nq)``, ``ref_qpos (K, nq)``, ``mimic (K,)``."""
    p = env.params if env_params is None else env_params
    cfg = PPOConfig(num_envs=1, num_steps=1, num_minibatches=1, activation=activation)
    sdo = SDOParams(*[jnp.float32(0.0)] * 5)

    @jax.jit
    def run(actor, stats, p):
        s0 = env.reset_at(traj, start, jax.random.PRNGKey(0), p)

        def body(carry, _):
            s, alive = carry
            obs = normalize_obs(stats, s.obs) if normalize else s.obs
            nxt = env.step(s, actor_mean(cfg, actor, obs), sdo, p)
            # a done env auto-resets: record the state the step reached via its reference frame index
            out = (s.data.qpos, p.ref_qpos[s.info["traj"], s.info["t"]], nxt.metrics["mimic"], alive)
            return (nxt, alive & (nxt.done < 0.5)), out

        _, (q, rq, r, alive) = jax.lax.scan(body, (s0, jnp.bool_(True)), None, length=steps)
        return q, rq, r, alive

    q, rq, r, alive = jax.device_get(run(policy_params, obs_stats, p))
    k = int(np.sum(alive))
    return dict(sim_qpos=np.asarray(q[:k]), ref_qpos=np.asarray(rq[:k]), mimic=np.asarray(r[:k]),
                rate_hz=1.0 / (env.cfg.physics_dt * env.cfg.substeps))


def _yaw(q):
    w, x, y, z = q[:, 3], q[:, 4], q[:, 5], q[:, 6]
    return np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def plot_rollout(ro: dict, path: str | Path, joint_names: tuple[str, ...] = (), n_joints: int = 4,
                 title: str = "rollout vs reference") -> Path:
    """Root height, heading and the first ``n_joints`` hinge angles over time, sim vs reference (PNG,
    written atomically)."""
    import matplotlib  # local: matplotlib loads only when drawing

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: after matplotlib.use('Agg')

    q, rq = ro["sim_qpos"], ro["ref_qpos"]
    t = np.arange(len(q)) / ro["rate_hz"]
    nj = min(n_joints, q.shape[1] - 7)
    fig, axes = plt.subplots(2 + nj, 1, figsize=(8, 1.8 * (2 + nj)), sharex=True)
    panels = [("root height [m]", q[:, 2], rq[:, 2]), ("heading [rad]", _yaw(q) if len(q) else q[:, 0],
                                                       _yaw(rq) if len(rq) else rq[:, 0])]
    for j in range(nj):
        name = joint_names[j] if j < len(joint_names) else f"hinge {j}"
        panels.append((f"{name} [rad]", q[:, 7 + j], rq[:, 7 + j]))
    for ax, (label, a, b) in zip(np.atleast_1d(axes), panels):
        ax.plot(t, b, "k--", lw=1.2, label="reference")
        ax.plot(t, a, "C0", lw=1.2, label="simulation")
        ax.set_ylabel(label, fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="upper right")
    np.atleast_1d(axes)[0].set_title(f"{title} ({len(q)} steps)", fontsize=9)
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    fig.tight_layout()
    try:
        return atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=90), suffix=".png")
    finally:
        plt.close(fig)
