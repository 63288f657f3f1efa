"""Checkpoints and policy files of :mod:`sdo.control.ppo`'s runners.

- :func:`serialize_runner` / :func:`restore_runner` / :func:`restore_runners`: the whole runner pytree
  (networks, optimiser, normalisers, env states, rng, update counter) without the env states' derived
  physics fields (:func:`is_derived`), so a resumed run continues bit-identically on the same machine;
- :func:`serialize_policy` / :func:`load_policy` / :func:`policy_from_runner`: what the evaluator needs
  (actor parameters and observation statistics), a versioned msgpack file.
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from sdo.config import PPOConfig
from sdo.control.ppo import RunnerState, RunningStats

__all__ = ["is_derived", "serialize_runner", "restore_runner", "restore_runners", "POLICY_FORMAT",
           "serialize_policy", "load_policy", "policy_from_runner"]


# Fields of mjx.Data that the next ``mjx.step`` reads (integration state and inputs); every other field
# (kinematics, inertia, contacts, constraint arrays: ~97 % of the env state's bytes) is recomputed by
# that step from these before anything reads it, so checkpoints leave them out and a restore fills
# zeros -- the resumed run is bit-identical (tests/test_control_ppo.py checks it).
_DATA_KEEP = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state", "ctrl",
              "qfrc_applied", "xfrc_applied", "eq_active", "mocap_pos", "mocap_quat", "userdata")


def is_derived(path) -> bool:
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
        {str(i): np.asarray(pick(x)) for i, (path, x) in enumerate(flat) if not is_derived(path)})


def restore_runners(fresh: RunnerState, blobs: Sequence[bytes]) -> RunnerState:
    """A batched runner from one :func:`serialize_runner` blob per run: the kept leaves are stacked
    from the blobs, the derived physics fields are taken from ``fresh`` (a batched init of the same
    runs). This is how a Warp group resumes: Warp's derived fields include bookkeeping (awake counts)
    that must not be zero, and fields shared by all worlds that have no run axis. Raises ValueError
    on a structure, shape or dtype mismatch."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(fresh)
    expect = sum(not is_derived(path) for path, _ in flat)
    ds = [serialization.msgpack_restore(b) for b in blobs]
    for k, d in enumerate(ds):
        if len(d) != expect:
            raise ValueError(f"restore_runners: checkpoint {k} has {len(d)} leaves, expected {expect}")
    out = []
    for i, (path, t) in enumerate(flat):
        if is_derived(path):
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
    expect = sum(not is_derived(path) for path, _ in flat)
    if len(d) != expect:
        raise ValueError(f"restore_runner: checkpoint has {len(d)} leaves, expected {expect}")
    out = []
    for i, (path, t) in enumerate(flat):
        if is_derived(path):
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
