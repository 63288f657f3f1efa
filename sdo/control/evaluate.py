"""The common evaluator of Sec. 4.4: saved policy, deterministic actions, frozen observation statistics,
``EvalConfig.num_envs`` (32) parallel envs for ``EvalConfig.steps`` (1000) control steps, beta_eval = 0
(MimicReward only).

Counting rule (documented choice): every episode that *ends* (terminates or is truncated) inside the
window counts with its full return and length. An episode still running when the window closes counts,
with its return-so-far and length-so-far, only if its env finished no episode in the window -- so every
env contributes at least one episode, a policy that never falls (one 1000-step episode per env) is
scored on those episodes, and short trailing fragments of envs that already reset do not drag the mean
down. ``eval_return`` / ``eval_episode_length`` are means over all counted episodes (every episode
weighs the same). Same seed -> same numbers (resets are drawn from ``PRNGKey(seed)``).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sdo.config import EvalConfig, PPOConfig
from sdo.control.env import EnvParams, ImitationEnv, SDOParams
from sdo.control.ppo import RunningStats, actor_mean, normalize_obs

__all__ = ["evaluate", "make_evaluator"]

_CACHE: dict = {}


def make_evaluator(env: ImitationEnv, n_envs: int, steps: int, activation: str = "tanh",
                   normalize: bool = True, deterministic: bool = True, action_std: float = 0.2):
    """A jitted ``f(actor_params, obs_stats, env_params, rng) -> dict`` of device scalars."""

    cfg = PPOConfig(num_envs=1, num_steps=1, num_minibatches=1, activation=activation)
    sdo = SDOParams(*[jnp.float32(0.0)] * 5)  # beta_eval = 0: the reward is MimicReward alone
    v_step = jax.vmap(env.step, in_axes=(0, 0, None, None))

    def run(actor, stats: RunningStats, p: EnvParams, rng):
        k_reset, k_act = jax.random.split(rng)
        state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n_envs), p)

        def body(carry, _):
            state, fin_ret, fin_len, fin_n, ovf, k = carry
            obs = normalize_obs(stats, state.obs) if normalize else state.obs
            action = actor_mean(cfg, actor, obs)
            if not deterministic:
                k, kk = jax.random.split(k)
                action = action + action_std * jax.random.normal(kk, action.shape)
            nxt = v_step(state, action, sdo, p)
            d = nxt.done
            fin_ret = fin_ret + d * nxt.metrics["ep_mimic_return"]
            fin_len = fin_len + d * nxt.metrics["ep_length"]
            return (nxt, fin_ret, fin_len, fin_n + d, ovf + jnp.sum(nxt.metrics["overflow"]), k), None

        z = jnp.zeros((n_envs,), jnp.float32)
        (state, fin_ret, fin_len, fin_n, ovf, _), _ = jax.lax.scan(
            body, (state, z, z, z, jnp.float32(0.0), k_act), None, length=steps)
        open_ = fin_n == 0  # envs that finished nothing contribute their running episode
        ret = jnp.sum(fin_ret) + jnp.sum(jnp.where(open_, state.info["ep_mimic"], 0.0))
        length = jnp.sum(fin_len) + jnp.sum(jnp.where(open_, state.info["ep_length"].astype(jnp.float32), 0.0))
        n = jnp.sum(fin_n) + jnp.sum(open_.astype(jnp.float32))
        return dict(eval_return=ret / n, eval_episode_length=length / n, eval_episodes=n,
                    eval_finished=jnp.sum(fin_n), eval_overflow_steps=ovf)

    return jax.jit(run)


def evaluate(policy_params: Any, obs_stats: RunningStats, env: ImitationEnv, n_envs: int = 32,
             steps: int = 1000, *, env_params: EnvParams | None = None, seed: int = 0,
             activation: str = "tanh", normalize: bool = True, eval_cfg: EvalConfig | None = None) -> dict:
    """Sec. 4.4 evaluation of actor ``policy_params`` with frozen ``obs_stats``; see the module doc.

    ``eval_cfg`` (if given) overrides ``n_envs``/``steps``; its ``beta_eval`` must be 0. Returns
    ``dict(eval_return, eval_episode_length, eval_episodes, eval_finished, eval_overflow_steps)`` as
    Python floats (``eval_overflow_steps``: env steps whose Warp buffers had overflowed; 0 on JAX).
    """
    deterministic = True
    if eval_cfg is not None:
        if eval_cfg.beta_eval != 0.0:
            raise ValueError(f"evaluate: EvalConfig.beta_eval={eval_cfg.beta_eval}; the common "
                             "evaluator scores MimicReward only (beta_eval must be 0)")
        n_envs, steps, deterministic = eval_cfg.num_envs, eval_cfg.steps, eval_cfg.deterministic
    key = (id(env), n_envs, steps, activation, normalize, deterministic)
    if key not in _CACHE:
        _CACHE[key] = make_evaluator(env, n_envs, steps, activation, normalize, deterministic)
    p = env.params if env_params is None else env_params
    out = _CACHE[key](policy_params, obs_stats, p, jax.random.PRNGKey(seed))
    return {k: float(v) for k, v in jax.device_get(out).items()}
