"""The outer training loop: N vmapped PPO runs in jitted chunks, with checkpoints, metrics and failures."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from sdo.config import PPOConfig
from sdo.control.env import EnvParams, ImitationEnv, SDOParams
from sdo.control.ppo import RunnerState, Trainer, make_train

__all__ = ["train_many", "TrainResult", "NAN_FAILURE_FRACTION"]

NAN_FAILURE_FRACTION = 0.5  # a run fails when more than this fraction of its episodes ended in NaN physics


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
        if key not in trainer.programs:  # ahead-of-time compile, so that compile time is measured apart
            t0 = time.perf_counter()
            trainer.programs[key] = trainer.compiled_chunk(n, True).lower(runner, sdo, p).compile()
            compile_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        runner, m = trainer.programs[key](runner, sdo, p)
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
