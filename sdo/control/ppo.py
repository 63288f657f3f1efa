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
from flax import serialization

from sdo.config import PPOConfig
from sdo.control.env import REWARD_TERM_KEYS, EnvParams, ImitationEnv, SDOParams

__all__ = [
    "RunningStats", "RunnerState", "make_train", "train_many", "TrainResult", "serialize_runner",
    "restore_runner", "restore_runners", "serialize_policy", "load_policy", "policy_from_runner", "actor_mean", "normalize_obs", "NAN_FAILURE_FRACTION",
]

NAN_FAILURE_FRACTION = 0.5  # a run fails when more than this fraction of its episodes ended in NaN physics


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


def _mlp(layers, x, act):
    for layer in layers[:-1]:
        x = act(x @ layer["w"] + layer["b"])
    return x @ layers[-1]["w"] + layers[-1]["b"]


def _act(cfg: PPOConfig):
    return jnp.tanh if cfg.activation == "tanh" else jax.nn.relu


def actor_mean(cfg: PPOConfig, actor_params, obs):
    """The deterministic (mean) action of the policy for normalised observations."""
    return _mlp(actor_params, obs, _act(cfg))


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
    _chunks: dict = field(default_factory=dict)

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
        act = _act(cfg)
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
            mean = _mlp(params["actor"], obs, act)
            value = _mlp(params["critic"], obs, act)[:, 0]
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
        act = _act(cfg)
        std = jnp.float32(cfg.action_std)
        params, env_state, obs_stats, ret_stats, ret_acc, rng = carry
        last_obs = normalize_obs(obs_stats, env_state.obs) if cfg.normalize_obs else env_state.obs
        last_val = _mlp(params["critic"], last_obs, act)[:, 0]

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
            mean = _mlp(prm["actor"], obs, act)
            logp = _gauss_logp(action, mean, std)
            ratio = jnp.exp(logp - old_logp)
            a = (a - a.mean()) / (a.std() + 1e-8)
            pg = -jnp.mean(jnp.minimum(ratio * a, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * a))
            v = _mlp(prm["critic"], obs, act)[:, 0]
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
        if key not in self._chunks:
            f = self.chunk(n_updates)
            if batched:
                f = jax.vmap(f, in_axes=(0, 0, None))
            self._chunks[key] = jax.jit(f)
        return self._chunks[key]

    def compiled_init(self, batched: bool):
        key = ("init", batched)
        if key not in self._chunks:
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
            self._chunks[key] = jax.jit(f)
        return self._chunks[key]


def make_train(cfg: PPOConfig, env: ImitationEnv) -> Trainer:
    """The PPO program for ``env`` under ``cfg``. See the module docstring."""
    return Trainer(cfg, env)


# --------------------------------------------------------------------------------- checkpoints
# Fields of mjx.Data that the next ``mjx.step`` reads (integration state and inputs); every other field
# (kinematics, inertia, contacts, constraint arrays: ~97 % of the env state's bytes) is recomputed by
# that step from these before anything reads it, so checkpoints leave them out and a restore fills
# zeros -- the resumed run is bit-identical (tests/test_control_ppo.py checks it).
_DATA_KEEP = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state", "ctrl",
              "qfrc_applied", "xfrc_applied", "eq_active", "mocap_pos", "mocap_quat", "userdata")


def _derived(path) -> bool:
    """True for a leaf of ``env_state.data`` that is not in ``_DATA_KEEP``."""
    names = [getattr(k, "name", getattr(k, "key", None)) for k in path]
    if "env_state" not in names or "data" not in names:
        return False
    i = names.index("data")
    return i + 1 < len(names) and names[i + 1] not in _DATA_KEEP


def serialize_runner(runner: RunnerState, index: int | None = None) -> bytes:
    """The runner pytree (params, optimiser, normalisers, env states, rng, update) as bytes, without
    the env states' derived physics fields (see ``_DATA_KEEP``); ``index`` picks run ``index`` of a
    batched runner (only the kept leaves are sliced: on Warp some derived leaves have no run axis)."""
    flat = jax.tree_util.tree_flatten_with_path(runner)[0]
    pick = (lambda x: x) if index is None else (lambda x: x[index])
    return serialization.msgpack_serialize(
        {str(i): np.asarray(pick(x)) for i, (path, x) in enumerate(flat) if not _derived(path)})


def restore_runners(fresh: RunnerState, blobs: Sequence[bytes]) -> RunnerState:
    """A batched runner from one :func:`serialize_runner` blob per run: the kept leaves are stacked
    from the blobs, the derived physics fields are taken from ``fresh`` (a batched init of the same
    runs). This is how a Warp group resumes: Warp's derived fields include bookkeeping (awake counts)
    that must not be zero, and fields shared by all worlds that have no run axis. Raises ValueError
    on a structure, shape or dtype mismatch."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(fresh)
    expect = sum(not _derived(path) for path, _ in flat)
    ds = [serialization.msgpack_restore(b) for b in blobs]
    for k, d in enumerate(ds):
        if len(d) != expect:
            raise ValueError(f"restore_runners: checkpoint {k} has {len(d)} leaves, expected {expect}")
    out = []
    for i, (path, t) in enumerate(flat):
        if _derived(path):
            out.append(t)
            continue
        xs = []
        for k, d in enumerate(ds):
            if str(i) not in d:
                raise ValueError(f"restore_runners: checkpoint {k}: leaf {i} ({jax.tree_util.keystr(path)}) missing")
            xs.append(np.asarray(d[str(i)]))
        x = np.stack(xs)
        if x.shape != tuple(t.shape) or x.dtype != np.dtype(t.dtype):
            raise ValueError(f"restore_runners: leaf {i} ({jax.tree_util.keystr(path)}) is {x.shape}/{x.dtype}, "
                             f"expected {tuple(t.shape)}/{np.dtype(t.dtype)}")
        out.append(jnp.asarray(x))
    return jax.tree_util.tree_unflatten(treedef, out)


def restore_runner(template: Any, data: bytes) -> RunnerState:
    """Inverse of :func:`serialize_runner`; ``template`` is any pytree of the same structure (e.g.
    ``jax.eval_shape`` of the init). Derived physics fields come back as zeros (recomputed by the next
    step; for a Warp group use :func:`restore_runners`). Raises ValueError on a structure, shape or
    dtype mismatch."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    d = serialization.msgpack_restore(data)
    expect = sum(not _derived(path) for path, _ in flat)
    if len(d) != expect:
        raise ValueError(f"restore_runner: checkpoint has {len(d)} leaves, expected {expect}")
    out = []
    for i, (path, t) in enumerate(flat):
        if _derived(path):
            out.append(jnp.zeros(t.shape, t.dtype))
            continue
        if str(i) not in d:
            raise ValueError(f"restore_runner: leaf {i} ({jax.tree_util.keystr(path)}) missing")
        x = np.asarray(d[str(i)])
        if x.shape != tuple(t.shape) or x.dtype != np.dtype(t.dtype):
            raise ValueError(f"restore_runner: leaf {i} is {x.shape}/{x.dtype}, "
                             f"expected {tuple(t.shape)}/{np.dtype(t.dtype)}")
        out.append(jnp.asarray(x))
    return jax.tree_util.tree_unflatten(treedef, out)


POLICY_FORMAT = "sdo.policy/1"


def serialize_policy(actor_params, obs_stats: RunningStats, cfg: PPOConfig) -> bytes:
    """What the evaluator needs of a trained run: actor parameters, frozen observation statistics and
    the network settings (a few MB, unlike the whole runner)."""
    tree = {"format": POLICY_FORMAT, "hidden": list(cfg.hidden), "activation": cfg.activation,
            "normalize_obs": bool(cfg.normalize_obs),
            "actor": jax.tree.map(np.asarray, actor_params),
            "obs_stats": {"mean": np.asarray(obs_stats.mean), "var": np.asarray(obs_stats.var),
                          "count": np.asarray(obs_stats.count)}}
    return serialization.msgpack_serialize(tree)


def load_policy(data: bytes, where: str = "policy") -> tuple[Any, RunningStats, dict]:
    """Inverse of :func:`serialize_policy`: (actor params, obs stats, settings); ValueError if unreadable."""
    try:
        tree = serialization.msgpack_restore(data)
        fmt = tree["format"]
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{where}: not a readable policy file ({type(e).__name__}: {e})") from None
    if fmt != POLICY_FORMAT:
        raise ValueError(f"{where}: format {fmt!r}, expected {POLICY_FORMAT!r}")
    layers = tree["actor"]
    layers = [layers[k] for k in sorted(layers, key=int)] if isinstance(layers, dict) else list(layers)
    actor = [{"w": jnp.asarray(la["w"]), "b": jnp.asarray(la["b"])} for la in layers]
    st = tree["obs_stats"]
    stats = RunningStats(jnp.asarray(st["mean"]), jnp.asarray(st["var"]), jnp.asarray(st["count"]))
    return actor, stats, {"hidden": list(tree["hidden"]), "activation": tree["activation"],
                          "normalize_obs": bool(tree["normalize_obs"])}


def policy_from_runner(runner: RunnerState, index: int | None = None) -> tuple[Any, RunningStats]:
    """(actor params, frozen observation statistics) of a (possibly batched) runner."""
    actor, stats = runner.params["actor"], runner.obs_stats
    if index is not None:
        actor, stats = jax.tree.map(lambda x: x[index], (actor, stats))
    return actor, stats


# --------------------------------------------------------------------------------- outer loop
@dataclass
class TrainResult:
    runner: RunnerState  # batched over runs (leading axis N)
    metrics: list[list[dict]]  # per run, per update
    failures: list[str | None]  # per run: None or the reason it failed
    compile_s: float  # ahead-of-time compile time of the chunk program(s) in this call
    sps: float  # aggregate env steps/s over all runs (execution only)


def _finite_tree(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x), axis=tuple(range(1, x.ndim))) for x in jax.tree_util.tree_leaves(tree)]
    return jnp.all(jnp.stack(leaves), axis=0)


def train_many(cfg: PPOConfig, env: ImitationEnv, rngs: jax.Array, sdo: SDOParams,
               env_params: EnvParams | None = None, *, num_updates: int | None = None,
               runner: RunnerState | None = None, trainer: Trainer | None = None,
               checkpoint_fn: Callable[[int, RunnerState], None] | None = None,
               metrics_fn: Callable[[int, int, dict], None] | None = None) -> TrainResult:
    """N runs in one vmapped program: ``rngs`` (N keys) and ``sdo`` (leaves of shape (N,)).

    Runs ``num_updates`` (default ``cfg.num_updates``) updates in jitted chunks of
    ``cfg.checkpoint_every``; ``checkpoint_fn(update, runner)`` after each chunk, ``metrics_fn(run,
    update, metrics)`` per run and update. ``runner`` resumes from a restored state (its ``update``
    counter says where). A run whose parameters become non-finite, or whose episodes end in NaN physics
    more often than ``NAN_FAILURE_FRACTION``, is reported in ``failures`` (it does not raise: the
    caller turns a reason into ``RunFailed``). If every run failed the loop stops early.
    """
    trainer = trainer or make_train(cfg, env)
    p = env.params if env_params is None else env_params
    n_runs = int(np.shape(sdo.beta)[0])
    if rngs.shape[0] != n_runs:
        raise ValueError(f"train_many: {rngs.shape[0]} rngs for {n_runs} SDO parameter sets")
    total = cfg.num_updates if num_updates is None else int(num_updates)
    if runner is None:
        runner = trainer.compiled_init(True)(rngs, p)
    done_updates = int(np.asarray(runner.update).reshape(-1)[0])
    metrics: list[list[dict]] = [[] for _ in range(n_runs)]
    failures: list[str | None] = [None] * n_runs
    episodes = np.zeros(n_runs)
    nan_eps = np.zeros(n_runs)
    compile_s = 0.0
    steps_timed, time_timed = 0, 0.0
    while done_updates < total:
        n = min(cfg.checkpoint_every, total - done_updates)
        key = ("aot", n, n_runs)
        if key not in trainer._chunks:  # ahead-of-time compile, so that compile time is measured apart
            t0 = time.perf_counter()
            trainer._chunks[key] = trainer.compiled_chunk(n, True).lower(runner, sdo, p).compile()
            compile_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        runner, m = trainer._chunks[key](runner, sdo, p)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        steps = n_runs * n * cfg.num_envs * cfg.num_steps
        steps_timed += steps
        time_timed += dt
        sps = steps / dt
        finite = np.asarray(_finite_tree(runner.params))
        for i in range(n_runs):
            for u in range(n):
                row = {k: float(v[i, u]) for k, v in m.items()}
                row["train/sps"] = sps
                row["train/update"] = done_updates + u + 1
                row["train/env_steps"] = (done_updates + u + 1) * cfg.num_envs * cfg.num_steps
                metrics[i].append(row)
                if metrics_fn is not None:
                    metrics_fn(i, done_updates + u + 1, row)
            episodes[i] += float(np.sum(m["train/episodes"][i]))
            nan_eps[i] += float(np.sum(m["train/nan_count"][i]))  # a NaN step always ends its episode
            if failures[i] is None and not finite[i]:
                failures[i] = f"non-finite policy/critic parameters by update {done_updates + n}"
            if failures[i] is None and float(np.sum(m["train/overflow_count"][i])) > 0:
                b = env.buffers or {}
                failures[i] = (f"Warp contact/constraint buffers overflowed by update {done_updates + n} "
                               f"(naconmax={b.get('naconmax')}, njmax={b.get('njmax')}; "
                               f"sdo/control/physics.py warp_buffer_sizes)")
        done_updates += n
        if checkpoint_fn is not None:
            checkpoint_fn(done_updates, runner)
        if all(fl is not None for fl in failures):
            break
    for i in range(n_runs):
        if failures[i] is None and episodes[i] > 0 and nan_eps[i] / episodes[i] > NAN_FAILURE_FRACTION:
            failures[i] = (f"physics went non-finite in {int(nan_eps[i])} of {int(episodes[i])} episodes "
                           f"(> {NAN_FAILURE_FRACTION:.0%})")
    agg = steps_timed / time_timed if time_timed > 0 else float("nan")
    return TrainResult(runner, metrics, failures, compile_s, agg)
