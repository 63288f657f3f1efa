"""PPO in the PureJaxRL spirit, with the paper's Table 4 / LocoMuJoCo 1.0 settings (``PPOConfig``).

One update = a ``num_steps`` rollout of ``num_envs`` envs (``lax.scan``), GAE, then ``update_epochs``
epochs x ``num_minibatches`` minibatches of *shuffled single transitions* (``lax.scan``). Everything is
pure and jittable:

- ``trainer = make_train(cfg, env)``; ``trainer(rng, sdo, env_params)`` is the end-to-end training
  program (all ``cfg.num_updates`` updates in one ``lax.scan``), vmappable over ``rng`` and ``sdo``;
- ``trainer.init(rng, env_params) -> RunnerState`` and ``trainer.chunk(n)(runner, sdo, env_params)``
  run ``n`` updates -- the outer Python loop of :func:`train_many` calls jitted chunks of
  ``cfg.checkpoint_every`` updates, vmapped over N runs, and checkpoints the ``RunnerState`` between.

Details: separate actor and critic MLPs (orthogonal init, gain sqrt(2) hidden, 0.01 actor output, 1.0
critic output, zero biases); a fixed action std (``action_std``, not learned); running observation
normalisation (batched Welford/Chan update with every rollout step's observations, clip +-10); rewards
divided by the running std of the discounted return (``G <- gamma G + r``, reset at episode end); GAE;
clipped surrogate; clipped value loss; Adam with global-norm clipping; per-minibatch advantage
normalisation. Episode ends (termination or truncation) are not bootstrapped.

Metrics per update (``train/*``): ``mimic_return`` / ``sdo_return`` / ``episode_length`` are the means
over the episodes that *ended* during that update's rollout (NaN when none ended; ``episodes`` counts
them); ``mimic_reward`` / ``sdo_bonus`` are per-step means; ``train/reward/<term>`` are per-step means of
each MimicReward term's contribution (``qpos``, ``qvel``, ``rpos``, ``rquat``, ``rvel_ang``, ``rvel_lin``,
``action_penalty`` (negative): ``sdo.control.mimic.MIMIC_TERMS``) and of ``sdo_bonus``, ``c``, ``a``;
``nan_count`` counts env steps whose physics went non-finite; losses are means over all minibatches.
``train/sps`` is added by :func:`train_many`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sdo.config import PPOConfig
from sdo.control.env import REWARD_TERM_KEYS, EnvParams, ImitationEnv, SDOParams

__all__ = ["RunningStats", "RunnerState", "Trainer", "make_train", "actor_mean", "normalize_obs"]


class RunningStats(NamedTuple):
    mean: jax.Array
    var: jax.Array
    count: jax.Array


class RunnerState(NamedTuple):
    params: dict  # {"actor": [...], "critic": [...]}
    opt_state: Any
    obs_stats: RunningStats
    ret_stats: RunningStats
    ret_acc: jax.Array  # (num_envs,) discounted return accumulator
    env_state: Any  # batched env State
    rng: jax.Array
    update: jax.Array  # int32


# --------------------------------------------------------------------------------------- networks
def _init_mlp(key, sizes: Sequence[int], out_gain: float):
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        gain = out_gain if i == len(sizes) - 2 else math.sqrt(2.0)
        w = jax.nn.initializers.orthogonal(gain)(k, (n_in, n_out), jnp.float32)
        layers.append({"w": w, "b": jnp.zeros((n_out,), jnp.float32)})
    return layers


def _mlp(layers, x, act, dtype=None):
    """The MLP; with ``dtype`` (``PPOConfig.compute_dtype`` = bfloat16) its products and hidden
    activations run in that dtype, the products accumulated in float32 and the output float32, while the
    parameters (and so Adam's state and the gradients) stay float32."""
    if dtype is None:
        for layer in layers[:-1]:
            x = act(x @ layer["w"] + layer["b"])
        return x @ layers[-1]["w"] + layers[-1]["b"]
    x = x.astype(dtype)
    for layer in layers[:-1]:
        h = jnp.dot(x, layer["w"].astype(dtype), preferred_element_type=jnp.float32) + layer["b"]
        x = act(h.astype(dtype))
    return jnp.dot(x, layers[-1]["w"].astype(dtype), preferred_element_type=jnp.float32) + layers[-1]["b"]


def _act(cfg: PPOConfig):
    return jnp.tanh if cfg.activation == "tanh" else jax.nn.relu


def _dtype(cfg: PPOConfig):
    """The MLPs' compute dtype: None (float32 throughout, the default) or bfloat16."""
    return jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else None


def actor_mean(cfg: PPOConfig, actor_params, obs):
    """The deterministic (mean) action of the policy for normalised observations."""
    return _mlp(actor_params, obs, _act(cfg), _dtype(cfg))


def _gauss_logp(x, mean, std):
    return jnp.sum(-0.5 * ((x - mean) / std) ** 2 - jnp.log(std) - 0.5 * math.log(2 * math.pi), axis=-1)


# ------------------------------------------------------------------------------------ normalisers
def _stats_init(shape):
    return RunningStats(jnp.zeros(shape, jnp.float32), jnp.ones(shape, jnp.float32), jnp.float32(1e-4))


def _stats_update(s: RunningStats, x) -> RunningStats:
    """Chan et al.'s parallel Welford merge of a batch ``x`` (B, ...) into ``s``."""
    b_mean = jnp.mean(x, axis=0)
    b_var = jnp.var(x, axis=0)
    b_n = jnp.float32(x.shape[0])
    delta = b_mean - s.mean
    tot = s.count + b_n
    mean = s.mean + delta * b_n / tot
    m2 = s.var * s.count + b_var * b_n + delta**2 * s.count * b_n / tot
    return RunningStats(mean, m2 / tot, tot)


def normalize_obs(stats: RunningStats, obs):
    return jnp.clip((obs - stats.mean) / jnp.sqrt(stats.var + 1e-8), -10.0, 10.0)


# --------------------------------------------------------------------------------------- trainer
class _Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    info: dict


_EP_KEYS = ("ep_mimic_return", "ep_sdo_return", "ep_length")
_STEP_KEYS = ("mimic", "sdo_bonus", "c", "a", "nan", "overflow") + REWARD_TERM_KEYS
# ``train/reward/<term>``: per-step means of what the reward is made of (each MimicReward term, the SDO
# bonus) and of the bonus's gate ``c`` and agreement ``a``
_REWARD_METRICS = tuple((k[len("reward_"):], k) for k in REWARD_TERM_KEYS) + (
    ("sdo_bonus", "sdo_bonus"), ("c", "c"), ("a", "a"))


@dataclass
class Trainer:
    cfg: PPOConfig
    env: ImitationEnv
    programs: dict = field(default_factory=dict)  # compiled programs by (kind, updates, batched)

    # ------------------------------------------------------------------ init
    def init(self, rng, env_params: EnvParams | None = None, *, with_env: bool = True) -> RunnerState:
        """A fresh runner; ``with_env=False`` leaves ``env_state`` None (see :meth:`compiled_init`)."""
        cfg, env = self.cfg, self.env
        p = env.params if env_params is None else env_params
        rng, k_a, k_c, k_env = jax.random.split(rng, 4)
        obs_dim, act_dim = env.observation_size, env.action_size
        params = {
            "actor": _init_mlp(k_a, [obs_dim, *cfg.hidden, act_dim], 0.01),
            "critic": _init_mlp(k_c, [obs_dim, *cfg.hidden, 1], 1.0),
        }
        opt_state = self.optimizer.init(params)
        env_state = self._reset_envs(k_env, p) if with_env else None
        return RunnerState(params, opt_state, _stats_init((obs_dim,)), _stats_init(()),
                           jnp.zeros((cfg.num_envs,), jnp.float32), env_state, rng, jnp.int32(0))

    def _reset_envs(self, k_env, p):
        return jax.vmap(self.env.reset, in_axes=(0, None))(jax.random.split(k_env, self.cfg.num_envs), p)

    @property
    def optimizer(self):
        return optax.chain(optax.clip_by_global_norm(self.cfg.max_grad_norm),
                           optax.adam(self.cfg.learning_rate, eps=self.cfg.adam_eps))

    # ------------------------------------------------------------------ one update
    def update(self, runner: RunnerState, sdo: SDOParams, env_params: EnvParams | None = None):
        """One PPO update: :meth:`rollout`, then :meth:`learn` on what it collected."""
        carry, traj = self.rollout(runner, sdo, env_params)
        return self.learn(runner, carry, traj)

    def rollout(self, runner: RunnerState, sdo: SDOParams, env_params: EnvParams | None = None):
        """``num_steps`` env steps of ``num_envs`` envs under the current policy (``lax.scan``):
        ``(carry, traj)`` with ``carry = (params, env_state, obs_stats, ret_stats, ret_acc, rng)``."""
        cfg, env = self.cfg, self.env
        p = env.params if env_params is None else env_params
        act, dt = _act(cfg), _dtype(cfg)
        std = jnp.float32(cfg.action_std)
        v_step = jax.vmap(env.step, in_axes=(0, 0, None, None))

        def env_step(carry, _):
            params, env_state, obs_stats, ret_stats, ret_acc, rng = carry
            obs_raw = env_state.obs
            if cfg.normalize_obs:
                obs_stats = _stats_update(obs_stats, obs_raw)
                obs = normalize_obs(obs_stats, obs_raw)
            else:
                obs = obs_raw
            mean = _mlp(params["actor"], obs, act, dt)
            value = _mlp(params["critic"], obs, act, dt)[:, 0]
            rng, k = jax.random.split(rng)
            action = mean + std * jax.random.normal(k, mean.shape)
            logp = _gauss_logp(action, mean, std)
            nxt = v_step(env_state, action, sdo, p)
            r, done = nxt.reward, nxt.done
            ret_acc = ret_acc * cfg.gamma + r
            if cfg.normalize_reward:
                ret_stats = _stats_update(ret_stats, ret_acc)
                r_train = r / jnp.sqrt(ret_stats.var + 1e-8)
            else:
                r_train = r
            ret_acc = ret_acc * (1.0 - done)
            info = {k: nxt.metrics[k] for k in _EP_KEYS + _STEP_KEYS}
            tr = _Transition(obs, action, logp, value, r_train, done, info)
            return (params, nxt, obs_stats, ret_stats, ret_acc, rng), tr

        carry0 = (runner.params, runner.env_state, runner.obs_stats, runner.ret_stats, runner.ret_acc, runner.rng)
        return jax.lax.scan(env_step, carry0, None, length=cfg.num_steps)

    def learn(self, runner: RunnerState, carry, traj):
        """GAE and ``update_epochs`` x ``num_minibatches`` clipped-surrogate steps on a :meth:`rollout`'s
        ``(carry, traj)``: ``(runner after the update, metrics)``."""
        cfg = self.cfg
        act, dt = _act(cfg), _dtype(cfg)
        std = jnp.float32(cfg.action_std)
        params, env_state, obs_stats, ret_stats, ret_acc, rng = carry
        last_obs = normalize_obs(obs_stats, env_state.obs) if cfg.normalize_obs else env_state.obs
        last_val = _mlp(params["critic"], last_obs, act, dt)[:, 0]

        def gae_step(carry, tr):
            gae, next_value = carry
            nonterm = 1.0 - tr.done
            delta = tr.reward + cfg.gamma * next_value * nonterm - tr.value
            gae = delta + cfg.gamma * cfg.gae_lambda * nonterm * gae
            return (gae, tr.value), gae

        _, adv = jax.lax.scan(gae_step, (jnp.zeros_like(last_val), last_val), traj, reverse=True)
        targets = adv + traj.value

        batch_size = cfg.num_envs * cfg.num_steps
        mb_size = batch_size // cfg.num_minibatches
        flat = jax.tree.map(lambda x: x.reshape((batch_size,) + x.shape[2:]),
                            (traj.obs, traj.action, traj.logp, traj.value, adv, targets))

        def loss_fn(prm, mb):
            obs, action, old_logp, old_v, a, tgt = mb
            mean = _mlp(prm["actor"], obs, act, dt)
            logp = _gauss_logp(action, mean, std)
            ratio = jnp.exp(logp - old_logp)
            a = (a - a.mean()) / (a.std() + 1e-8)
            pg = -jnp.mean(jnp.minimum(ratio * a, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * a))
            v = _mlp(prm["critic"], obs, act, dt)[:, 0]
            if cfg.clip_value:
                v_c = old_v + jnp.clip(v - old_v, -cfg.clip_eps, cfg.clip_eps)
                v_loss = 0.5 * jnp.mean(jnp.maximum((v - tgt) ** 2, (v_c - tgt) ** 2))
            else:
                v_loss = 0.5 * jnp.mean((v - tgt) ** 2)
            entropy = action.shape[-1] * (0.5 + 0.5 * math.log(2 * math.pi) + jnp.log(std))
            total = pg + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
            approx_kl = jnp.mean((ratio - 1) - jnp.log(ratio))
            clip_frac = jnp.mean((jnp.abs(ratio - 1) > cfg.clip_eps).astype(jnp.float32))
            return total, (pg, v_loss, approx_kl, clip_frac)

        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        opt = self.optimizer

        def mb_step(carry, mb):
            prm, opt_state = carry
            (total, aux), grads = grad_fn(prm, mb)
            updates, opt_state = opt.update(grads, opt_state, prm)
            prm = optax.apply_updates(prm, updates)
            return (prm, opt_state), jnp.stack([total, *aux])

        def epoch_step(carry, _):
            prm, opt_state, rng = carry
            rng, k = jax.random.split(rng)
            perm = jax.random.permutation(k, batch_size)
            mbs = jax.tree.map(lambda x: x[perm].reshape((cfg.num_minibatches, mb_size) + x.shape[1:]), flat)
            (prm, opt_state), losses = jax.lax.scan(mb_step, (prm, opt_state), mbs)
            return (prm, opt_state, rng), losses

        (params, opt_state, rng), losses = jax.lax.scan(
            epoch_step, (params, runner.opt_state, rng), None, length=cfg.update_epochs)
        losses = losses.reshape(-1, 5).mean(axis=0)

        done = traj.done
        n_ep = jnp.sum(done)
        ep_mean = lambda x: jnp.where(n_ep > 0, jnp.sum(x * done) / jnp.maximum(n_ep, 1.0), jnp.nan)
        metrics = {
            "train/mimic_return": ep_mean(traj.info["ep_mimic_return"]),
            "train/sdo_return": ep_mean(traj.info["ep_sdo_return"]),
            "train/episode_length": ep_mean(traj.info["ep_length"]),
            "train/episodes": n_ep,
            "train/mimic_reward": jnp.mean(traj.info["mimic"]),
            "train/sdo_bonus": jnp.mean(traj.info["sdo_bonus"]),
            "train/c": jnp.mean(traj.info["c"]),
            "train/a": jnp.mean(traj.info["a"]),
            "train/nan_count": jnp.sum(traj.info["nan"]),
            # env steps whose Warp contact/constraint buffers had overflowed (always 0 on the JAX backend)
            "train/overflow_count": jnp.sum(traj.info["overflow"]),
            "train/loss": losses[0], "train/policy_loss": losses[1], "train/value_loss": losses[2],
            "train/approx_kl": losses[3], "train/clip_frac": losses[4],
        }
        metrics.update({f"train/reward/{name}": jnp.mean(traj.info[k]) for name, k in _REWARD_METRICS})
        new = RunnerState(params, opt_state, obs_stats, ret_stats, ret_acc, env_state, rng, runner.update + 1)
        return new, metrics

    # ------------------------------------------------------------------ chunks / full program
    def chunk(self, n_updates: int) -> Callable:
        """``f(runner, sdo, env_params) -> (runner, metrics (n_updates,))``: ``n_updates`` updates in a scan."""
        def f(runner, sdo, env_params=None):
            def body(r, _):
                return self.update(r, sdo, env_params)
            return jax.lax.scan(body, runner, None, length=n_updates)
        return f

    def __call__(self, rng, sdo: SDOParams, env_params: EnvParams | None = None):
        """End-to-end training: init + ``cfg.num_updates`` updates. Jittable and vmappable."""
        runner = self.init(rng, env_params)
        return self.chunk(self.cfg.num_updates)(runner, sdo, env_params)

    def compiled_chunk(self, n_updates: int, batched: bool):
        key = (n_updates, batched)
        if key not in self.programs:
            f = self.chunk(n_updates)
            if batched:
                f = jax.vmap(f, in_axes=(0, 0, None))
            self.programs[key] = jax.jit(f)
        return self.programs[key]

    def compiled_init(self, batched: bool):
        key = ("init", batched)
        if key not in self.programs:
            # lax.map, not vmap: a vmapped orthogonal init batches QR (LAPACK geqrf), which deadlocks
            # XLA's CPU thread pool on 2 cores (jax 0.10.2); mapping runs one init per run, the same
            # numbers as an unbatched init
            f = (lambda rngs, p: jax.lax.map(lambda k: self.init(k, p), rngs)) if batched else self.init
            if batched and getattr(self.env, "backend", "jax") == "warp":
                # Warp's mjx.Data keeps fields shared by all worlds (contact buffers, counters) out of
                # the vmapped axes; lax.map would stack them per run. The networks are still mapped
                # (same numbers as above), the envs of all runs are reset in one nested vmap.
                def f(rngs, p):
                    base = jax.lax.map(lambda k: self.init(k, p, with_env=False), rngs)
                    k_env = jax.vmap(lambda k: jax.random.split(k, 4)[3])(rngs)
                    return base._replace(env_state=jax.vmap(self._reset_envs, in_axes=(0, None))(k_env, p))
            self.programs[key] = jax.jit(f)
        return self.programs[key]


def make_train(cfg: PPOConfig, env: ImitationEnv) -> Trainer:
    """The PPO program for ``env`` under ``cfg``. See the module docstring."""
    return Trainer(cfg, env)
