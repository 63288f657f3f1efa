"""Two-stage predictor training (Eq. 7 then Eq. 8), inference, and (de)serialisation.

``train_predictor`` trains the Transformer on the coarse loss (stage 1), freezes it, then trains the
refiner through the unrolled deterministic loop (stage 2). Both stages use AdamW with global-norm
clipping (optax), evaluate every ``eval_every`` steps, and stop early after ``patience`` evaluations
without a held-out improvement, keeping the best parameters.

Determinism and exact resume. Parameters come from ``jax.random.PRNGKey(seed)``; the minibatch of
stage ``k`` at step ``s`` is ``numpy.random.default_rng([seed, k, s]).integers(0, n_train, batch)``,
so the sampling state is a function of (seed, stage, step) and needs no separate RNG in the
checkpoint. A checkpoint holds stage, step, both parameter sets, both optimiser states, the best
parameters, best held-out loss and the evaluations since the last improvement; restoring it and
continuing gives the same result, bit for bit on CPU, as an uninterrupted run.

Training-loss curves are evaluated on a fixed subset of at most ``EVAL_TRAIN_MAX`` training windows
(chosen by the seed), not on the running minibatches, so the logged values are reproducible.
Without held-out windows there is no early stopping and the last parameters are kept.
"""
from __future__ import annotations

import functools
import hashlib
import json
import time
from dataclasses import dataclass
from typing import Any, Callable

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from sdo.config import PredictorConfig, PredictorTrainConfig
from sdo.model.linear import ridge_forecast, ridge_forecast_jnp, select_ridge
from sdo.model.refiner import RefineNet, init_refiner, refine_future, refine_loss
from sdo.model.transformer import CoarsePredictor, check_config, coarse_loss, init_coarse
from sdo.model.windows import nq_of_state_dim

EVAL_TRAIN_MAX = 2048
EVAL_CHUNK = 512
FORMAT = "sdo.predictor/1"


# ------------------------------------------------------------------------------------- inference
@functools.lru_cache(maxsize=16)
def _predict_fn(cfg: PredictorConfig, D: int):
    coarse_net, ref_net = CoarsePredictor(cfg, D), RefineNet(cfg, D)

    def f(params, H):
        sc, base = params.get("res_scale"), residual_base(params, H, cfg)
        C, z = coarse_net.apply({"params": params["coarse"]}, H, sc, base)
        X = refine_future(ref_net, params["refine"], C, z, H, cfg, sc, base)
        return {"z": z, "coarse": C, "refined": X}

    return jax.jit(f)


def predict(params, cfg: PredictorConfig, H) -> dict:
    """Frozen predictor on normalised histories H (B, n_hist, D): ``{z (B, L), coarse, refined (B, M, D)}``.

    Deterministic (no noise anywhere), jitted once per (cfg, D).
    """
    H = jnp.asarray(H, jnp.float32)
    if H.ndim != 3 or H.shape[1] != cfg.n_hist:
        raise ValueError(f"predict: H must be (B, {cfg.n_hist}, D), got {tuple(H.shape)}")
    return _predict_fn(cfg, int(H.shape[-1]))(params, H)


def predict_chunked(params, cfg: PredictorConfig, H, chunk: int = EVAL_CHUNK) -> dict:
    """:func:`predict` over a large batch in fixed-size chunks (the last one padded), as numpy arrays."""
    H = np.asarray(H, np.float32)
    n = len(H)
    outs: dict[str, list] = {"z": [], "coarse": [], "refined": []}
    chunk = max(1, int(chunk))  # one fixed shape (the last chunk padded): one compile, whatever n is
    for i in range(0, n, chunk):
        h = H[i : i + chunk]
        k = len(h)
        if k < chunk:
            h = np.concatenate([h, np.repeat(h[-1:], chunk - k, axis=0)])
        o = predict(params, cfg, h)
        for key in outs:
            outs[key].append(np.asarray(o[key])[:k])
    if not n:
        D = H.shape[-1]
        return {"z": np.zeros((0, cfg.latent_dim), np.float32), "coarse": np.zeros((0, cfg.n_fut, D), np.float32),
                "refined": np.zeros((0, cfg.n_fut, D), np.float32)}
    return {k: np.concatenate(v) for k, v in outs.items()}


def residual_base(fixed: dict, H, cfg: PredictorConfig):
    """What a residual predictor's heads correct, from its fixed (untrained) parameters ``fixed``:
    ``None`` (the last history frame) or the ridge forecast of ``res_base`` (``residual_base = "linear"``)."""
    if cfg.residual and cfg.residual_base == "linear":
        return ridge_forecast_jnp(fixed["res_base"], H, cfg.n_fut)
    return None


# --------------------------------------------------------------------------------------- bundle
def config_fingerprint(cfg: PredictorConfig, state_dim: int) -> str:
    """sha256 of the architecture (the config's JSON and the state dimension)."""
    blob = json.dumps({"cfg": cfg.model_dump(), "state_dim": state_dim}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


@dataclass(frozen=True)
class PredictorBundle:
    """A frozen predictor: parameters, architecture and the model-input normalisation.

    ``state_mean``/``state_std`` are the *pretraining corpus* statistics that normalise every model
    input and de-normalise every output (the calibration artifact's state std is a different thing:
    the reward's state scales s_q, s_qd of Eqs. 15-16).
    """

    cfg: PredictorConfig
    state_dim: int
    state_mean: np.ndarray
    state_std: np.ndarray
    params: Any

    @property
    def fingerprint(self) -> str:
        return config_fingerprint(self.cfg, self.state_dim)

    @functools.cached_property
    def params_sha256(self) -> str:
        """sha256 of the parameter values (leaf paths, shapes and float32 bytes, in tree order)."""
        h = hashlib.sha256()
        for path, leaf in jax.tree_util.tree_flatten_with_path(self.params)[0]:
            a = np.ascontiguousarray(np.asarray(leaf, np.float32))
            h.update(f"{jax.tree_util.keystr(path)}|{a.shape}|".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def predict(self, H) -> dict:
        return predict(self.params, self.cfg, H)

    def to_bytes(self) -> bytes:
        """msgpack (flax.serialization) of format tag, config, fingerprint, normalisation and params."""
        meta = {"format": FORMAT, "cfg": self.cfg.model_dump(), "state_dim": self.state_dim,
                "fingerprint": self.fingerprint}
        tree = {"meta": json.dumps(meta, sort_keys=True),
                "state_mean": np.asarray(self.state_mean, np.float64),
                "state_std": np.asarray(self.state_std, np.float64),
                "params": jax.tree.map(np.asarray, flax.serialization.to_state_dict(self.params))}
        return flax.serialization.msgpack_serialize(tree)

    @classmethod
    def from_bytes(cls, data: bytes, where: str = "predictor") -> "PredictorBundle":
        try:
            tree = flax.serialization.msgpack_restore(data)
            meta = json.loads(tree["meta"])
        except Exception as e:  # noqa: BLE001 - any decoding failure means a corrupt file
            raise ValueError(f"{where}: not a readable predictor file ({type(e).__name__}: {e})") from None
        if meta.get("format") != FORMAT:
            raise ValueError(f"{where}: format {meta.get('format')!r}, expected {FORMAT!r}")
        cfg = PredictorConfig(**meta["cfg"])
        D = int(meta["state_dim"])
        if config_fingerprint(cfg, D) != meta["fingerprint"]:
            raise ValueError(f"{where}: config fingerprint does not match its config")
        params = jax.tree.map(jnp.asarray, tree["params"])
        expect = jax.eval_shape(lambda: init_params(cfg, D, 0))
        got_shapes = jax.tree.map(lambda a: a.shape, params)
        if jax.tree.map(lambda a: a.shape, expect) != got_shapes:
            raise ValueError(f"{where}: parameter shapes do not match the stored config")
        return cls(cfg, D, np.asarray(tree["state_mean"]), np.asarray(tree["state_std"]), params)


def init_params(cfg: PredictorConfig, state_dim: int, seed: int):
    kc, kr = jax.random.split(jax.random.PRNGKey(seed))
    p = {"coarse": init_coarse(cfg, state_dim, kc), "refine": init_refiner(cfg, state_dim, kr)}
    if cfg.residual:  # the residual head's unit per (horizon, dim); train_predictor sets it from data
        p["res_scale"] = jnp.ones((cfg.n_fut, state_dim), jnp.float32)
    if cfg.residual and cfg.residual_base == "linear":  # the ridge base's weights; train_predictor fits them
        p["res_base"] = jnp.zeros((cfg.n_hist * state_dim + 1, cfg.n_fut * state_dim), jnp.float32)
    return p


def param_count(cfg: PredictorConfig, state_dim: int) -> dict:
    """Parameter counts (no allocation): coarse Transformer, refiner, total."""
    shapes = jax.eval_shape(lambda: init_params(cfg, state_dim, 0))
    n = {k: int(sum(np.prod(x.shape) for x in jax.tree.leaves(v))) for k, v in shapes.items()
         if k in ("coarse", "refine")}  # trained parameters (res_scale, res_base are fixed from data)
    n["total"] = n["coarse"] + n["refine"]
    return n


# ------------------------------------------------------------------------------------- training
def _optimizer(tc: PredictorTrainConfig, stage: int = 1):
    lr = tc.learning_rate if stage == 1 or tc.refine_learning_rate is None else tc.refine_learning_rate
    return optax.chain(optax.clip_by_global_norm(tc.max_grad_norm),
                       optax.adamw(lr, weight_decay=tc.weight_decay))


@functools.lru_cache(maxsize=8)
def step_fns(cfg: PredictorConfig, tc: PredictorTrainConfig, D: int):
    coarse_net, ref_net = CoarsePredictor(cfg, D), RefineNet(cfg, D)
    opt, opt2 = _optimizer(tc, 1), _optimizer(tc, 2)

    # ``fx``: the fixed (untrained) parameters, {"res_scale": (M, D)} and with the ridge base "res_base"
    def l1(p, H, Y, fx):
        C, _ = coarse_net.apply({"params": p}, H, fx["res_scale"], residual_base(fx, H, cfg))
        return coarse_loss(C, Y)

    def l2(pr, pc, H, Y, fx):
        base = residual_base(fx, H, cfg)
        C, z = coarse_net.apply({"params": pc}, H, fx["res_scale"], base)
        C, z = jax.lax.stop_gradient(C), jax.lax.stop_gradient(z)
        return refine_loss(refine_future(ref_net, pr, C, z, H, cfg, fx["res_scale"], base), Y)

    @jax.jit
    def step1(p, o, H, Y, fx):
        loss, g = jax.value_and_grad(l1)(p, H, Y, fx)
        u, o = opt.update(g, o, p)
        return optax.apply_updates(p, u), o, loss

    @jax.jit
    def step2(pr, o, pc, H, Y, fx):
        loss, g = jax.value_and_grad(l2)(pr, pc, H, Y, fx)
        u, o = opt2.update(g, o, pr)
        return optax.apply_updates(pr, u), o, loss

    @jax.jit
    def sse(pc, pr, fx, H, Y, w):
        """Per-chunk weighted sums of squared error of coarse and refined futures."""
        base = residual_base(fx, H, cfg)
        C, z = coarse_net.apply({"params": pc}, H, fx["res_scale"], base)
        X = refine_future(ref_net, pr, C, z, H, cfg, fx["res_scale"], base)
        per_c = jnp.mean((C - Y) ** 2, axis=(1, 2))
        per_r = jnp.mean((X - Y) ** 2, axis=(1, 2))
        return jnp.sum(per_c * w), jnp.sum(per_r * w)

    @jax.jit
    def sse_coarse(pc, fx, H, Y, w):
        C, _ = coarse_net.apply({"params": pc}, H, fx["res_scale"], residual_base(fx, H, cfg))
        return jnp.sum(jnp.mean((C - Y) ** 2, axis=(1, 2)) * w)

    return opt, opt2, step1, step2, sse, sse_coarse


def _eval(fn, H, Y, chunk, *params, refined: bool):
    """Mean Eq. 7 (and Eq. 8) loss over all windows, in padded fixed-size chunks."""
    n = len(H)
    chunk = min(chunk, n)
    tot_c = tot_r = 0.0
    for i in range(0, n, chunk):
        h, y = H[i : i + chunk], Y[i : i + chunk]
        k = len(h)
        w = np.zeros(chunk, np.float32)
        w[:k] = 1.0
        if k < chunk:
            h = np.concatenate([h, np.repeat(h[-1:], chunk - k, 0)])
            y = np.concatenate([y, np.repeat(y[-1:], chunk - k, 0)])
        out = fn(*params, h, y, w)
        if refined:
            tot_c += float(out[0]); tot_r += float(out[1])  # noqa: E702
        else:
            tot_c += float(out)
    return (tot_c / n, tot_r / n) if refined else tot_c / n


def _as_windows(H, Y, cfg: PredictorConfig, name: str):
    H, Y = np.asarray(H, np.float32), np.asarray(Y, np.float32)
    if H.ndim != 3 or Y.ndim != 3 or H.shape[1] != cfg.n_hist or Y.shape[1] != cfg.n_fut or len(H) != len(Y) \
            or H.shape[2] != Y.shape[2]:
        raise ValueError(f"train_predictor: {name} windows must be H (B, {cfg.n_hist}, D) and Y (B, {cfg.n_fut}, D),"
                         f" got {H.shape} and {Y.shape}")
    if not (np.all(np.isfinite(H)) and np.all(np.isfinite(Y))):
        raise ValueError(f"train_predictor: {name} windows contain non-finite values")
    return H, Y


def train_predictor(
    H_train, Y_train, H_val, Y_val,
    model_cfg: PredictorConfig, train_cfg: PredictorTrainConfig, seed: int, *,
    H_refine=None, Y_refine=None, H_base=None, Y_base=None,
    checkpoint: Any = None,
    log: Callable[[int, dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
):
    """Train the predictor on normalised windows; returns ``(params, info)``.

    ``checkpoint``: an object with ``save(step, bytes)`` and ``latest() -> (step, bytes) | None``
    (``RunContext.ckpt``); if ``latest()`` has a state, training resumes from it. ``log(step, dict)``
    receives ``pretrain/coarse_train``, ``pretrain/coarse_heldout``, ``pretrain/refine_train``,
    ``pretrain/refine_heldout`` and, in stage 2, ``pretrain/heldout_coarse_mse`` and
    ``pretrain/heldout_refined_mse`` (coarse vs refined on the same held-out windows). Stage-2 steps
    are logged after the stage-1 steps (global step = coarse_steps + step). ``should_stop()`` is polled
    every step; when it returns True the state is checkpointed and ``info["interrupted"]`` is True.
    ``H_refine, Y_refine``: the refiner's own training windows (cross-fitting, see
    ``sdo.model.windows.refine_split``); by default stage 2 trains on ``H_train, Y_train``.
    ``H_base, Y_base``: the windows a ``residual_base = "linear"`` base is refitted on once its
    penalties are chosen (e.g. every training window; default: the stage-1 and refiner windows).
    """
    check_config(model_cfg)
    tc = train_cfg
    H_train, Y_train = _as_windows(H_train, Y_train, model_cfg, "training")
    if len(H_train) == 0:
        raise ValueError("train_predictor: no training windows")
    has_val = H_val is not None and len(H_val) > 0
    if has_val:
        H_val, Y_val = _as_windows(H_val, Y_val, model_cfg, "held-out")
        if H_val.shape[2] != H_train.shape[2]:
            raise ValueError("train_predictor: held-out and training windows differ in state dimension")
    if H_refine is None:
        H_refine, Y_refine = H_train, Y_train
    else:
        H_refine, Y_refine = _as_windows(H_refine, Y_refine, model_cfg, "refiner")
        if len(H_refine) == 0 or H_refine.shape[2] != H_train.shape[2]:
            raise ValueError("train_predictor: refiner windows must be non-empty and match the training windows' D")
    D = int(H_train.shape[2])
    opt, opt2, step1, step2, sse, sse_coarse = step_fns(model_cfg, tc, D)
    log = log or (lambda step, d: None)
    should_stop = should_stop or (lambda: False)

    sub = np.sort(np.random.default_rng([seed, 99]).permutation(len(H_train))[:EVAL_TRAIN_MAX])
    H_tr_eval, Y_tr_eval = H_train[sub], Y_train[sub]
    sub2 = np.sort(np.random.default_rng([seed, 98]).permutation(len(H_refine))[:EVAL_TRAIN_MAX])
    H_rf_eval, Y_rf_eval = H_refine[sub2], Y_refine[sub2]

    p0 = init_params(model_cfg, D, seed)
    # the ridge base's penalties are chosen on the refiner's windows (cross-fitting keeps them out of
    # stage 1) and the base refitted on H_base (default: stage 1's and the refiner's windows), else
    # chosen on the held-out windows (no refit: those windows stay held out)
    if H_refine is not H_train:
        if H_base is None:
            H_base, Y_base = np.concatenate([H_train, H_refine]), np.concatenate([Y_train, Y_refine])
        else:
            H_base, Y_base = _as_windows(H_base, Y_base, model_cfg, "base")
        fx, base_choice = fixed_params(H_train, Y_train, model_cfg, H_refine, Y_refine, (H_base, Y_base))
    else:
        fx, base_choice = fixed_params(H_train, Y_train, model_cfg, *((H_val, Y_val) if has_val else (None, None)))
    state = {
        "stage": 1, "step": 0,
        "coarse": p0["coarse"], "refine": p0["refine"],
        "opt1": opt.init(p0["coarse"]), "opt2": opt2.init(p0["refine"]),
        "best_1": p0["coarse"], "best_2": p0["refine"], "best_loss": np.float64(np.inf), "bad": 0, "stopped_early_1": False,
        "stopped_early_2": False, "steps_1": 0, "steps_2": 0,
        "best_loss_1": np.float64(np.inf), "best_loss_2": np.float64(np.inf),
        "wall_s": np.float64(0.0),  # training seconds of the attempts before this one (checkpointed)
    }
    resumed_from = None
    if checkpoint is not None:
        got = checkpoint.latest()
        if got is not None:
            resumed_from, blob = got
            if not isinstance(blob, (bytes, bytearray)):
                raise ValueError("train_predictor: checkpoint.latest() must return (step, bytes)")
            raw = flax.serialization.msgpack_restore(bytes(blob))
            raw.setdefault("wall_s", np.float64(0.0))  # checkpoints written before it was kept
            state = flax.serialization.from_state_dict(state, raw)
            state["stage"], state["step"], state["bad"] = int(state["stage"]), int(state["step"]), int(state["bad"])

    def gstep():
        return state["step"] if state["stage"] == 1 else tc.coarse_steps + state["step"]

    def save():
        if checkpoint is not None:
            checkpoint.save(gstep(), flax.serialization.to_bytes({**state, "wall_s": np.float64(wall())}))

    def wall():
        """Training seconds so far, over this attempt and those before it (a resumed run's total)."""
        return float(state["wall_s"]) + time.perf_counter() - t0

    def evaluate(stage):
        """Held-out/train losses of the current parameters: (metrics dict, held-out loss or None)."""
        metrics, hv = {}, None
        if stage == 1:
            metrics["pretrain/coarse_train"] = _eval(sse_coarse, H_tr_eval, Y_tr_eval, EVAL_CHUNK,
                                                     state["coarse"], fx, refined=False)
            if has_val:
                hv = _eval(sse_coarse, H_val, Y_val, EVAL_CHUNK, state["coarse"], fx, refined=False)
                metrics["pretrain/coarse_heldout"] = hv
        else:
            metrics["pretrain/refine_train"] = _eval(sse, H_rf_eval, Y_rf_eval, EVAL_CHUNK, state["coarse"],
                                                     state["refine"], fx, refined=True)[1]
            if has_val:
                c, hv = _eval(sse, H_val, Y_val, EVAL_CHUNK, state["coarse"], state["refine"], fx, refined=True)
                metrics.update({"pretrain/refine_heldout": hv, "pretrain/heldout_coarse_mse": c,
                                "pretrain/heldout_refined_mse": hv})
        return metrics, hv

    t0 = time.perf_counter()
    for stage, total in ((1, tc.coarse_steps), (2, tc.refine_train_steps)):
        if state["stage"] > stage:
            continue
        key = "coarse" if stage == 1 else "refine"
        if state["step"] == 0 and total > 0:
            metrics, hv = evaluate(stage)
            log(gstep(), metrics)  # the curve's starting point
            if stage == 1 and model_cfg.residual and has_val:
                # a zero-initialised residual head starts at the base forecast (hold-last or the ridge
                # forecast): a candidate for early stopping, so the coarse future never ends worse than
                # its base on the held-out windows. Not for the refiner: a refiner kept at its start
                # returns the coarse future (E_ref of Eq. 13 would be 0 everywhere).
                state["best_loss"], state[f"best_{stage}"] = np.float64(hv), state[key]
        while state["step"] < total:
            if should_stop():
                save()
                return _params_of(state, fx, model_cfg), {"interrupted": True, "stage": state["stage"], "step": state["step"],
                                           "resumed_from": resumed_from}
            Hs, Ys = (H_train, Y_train) if stage == 1 else (H_refine, Y_refine)
            idx = np.random.default_rng([seed, stage, state["step"]]).integers(0, len(Hs), tc.batch_size)
            H, Y = Hs[idx], Ys[idx]
            if stage == 1:
                state["coarse"], state["opt1"], _ = step1(state["coarse"], state["opt1"], H, Y, fx)
            else:
                state["refine"], state["opt2"], _ = step2(state["refine"], state["opt2"], state["coarse"], H, Y, fx)
            state["step"] += 1
            s = state["step"]
            if s % tc.eval_every == 0 or s == total:
                metrics, hv = evaluate(stage)
                log(gstep(), metrics)
                if has_val:
                    if hv < float(state["best_loss"]):
                        state["best_loss"], state[f"best_{stage}"], state["bad"] = np.float64(hv), state[key], 0
                    else:
                        state["bad"] += 1
                    if state["bad"] >= tc.patience:
                        state[f"stopped_early_{stage}"] = True
                        break
            if s % tc.checkpoint_every == 0:
                save()
        # end of stage: keep the best parameters, reset the early-stopping state for the next stage
        if has_val and np.isfinite(float(state["best_loss"])):
            state[key] = state[f"best_{stage}"]
        state[f"steps_{stage}"] = state["step"]
        state[f"best_loss_{stage}"] = state["best_loss"]
        state["stage"], state["step"] = stage + 1, 0
        state["best_loss"], state["bad"] = np.float64(np.inf), 0
        save()

    info = {"interrupted": False, "resumed_from": resumed_from, "state_dim": D,
            "n_train": int(len(H_train)), "n_refine_train": int(len(H_refine)), "n_heldout": int(len(H_val)) if has_val else 0,
            "coarse_steps_run": int(state["steps_1"]), "refine_steps_run": int(state["steps_2"]),
            "coarse_stopped_early": bool(state["stopped_early_1"]), "refine_stopped_early": bool(state["stopped_early_2"]),
            "wall_s": wall()}
    if base_choice:
        info["residual_base_choice"] = base_choice
    if has_val:
        c, r = _eval(sse, H_val, Y_val, EVAL_CHUNK, state["coarse"], state["refine"], fx, refined=True)
        info.update({"heldout_coarse_mse": c, "heldout_refined_mse": r})
    return _params_of(state, fx, model_cfg), info


def residual_scale(H, Y, base=None) -> np.ndarray:
    """Per (horizon, dimension) std of the future residual ``Y - base`` (``base`` the last history frame
    by default) over training windows (normalised space), floored at 1e-3: the unit of a residual
    predictor's head (its output is ``base + scale * head``), so the one-step correction is as well
    conditioned as the 30-step one."""
    b = np.asarray(H, np.float64)[:, -1:, :] if base is None else np.asarray(base, np.float64)
    R = np.asarray(Y, np.float64) - b
    return np.maximum(R.std(axis=0), 1e-3).astype(np.float32)


def fixed_params(H_train, Y_train, cfg: PredictorConfig, H_sel=None, Y_sel=None, refit_on=None
                 ) -> tuple[dict, list[dict]]:
    """The residual predictor's untrained parameters, set from the windows when training starts
    (deterministic, so a resumed run recomputes them), and the ridge base's per-horizon choice:

    * ``res_base`` (``residual_base = "linear"``): :func:`sdo.model.linear.select_ridge` fitted on the
      training windows, each horizon's penalty (and whether it shrinks towards hold-last or constant
      velocity) chosen on ``(H_sel, Y_sel)``, then refitted on ``refit_on = (H, Y)`` when given
      (without a selection set the training windows choose, which favours the smallest penalty);
    * ``res_scale``: the heads' unit, the spread of what the base leaves (:func:`residual_scale`);
      ones without the residual parameterisation.
    """
    M, D = cfg.n_fut, int(np.shape(H_train)[2])
    if not cfg.residual:
        return {"res_scale": jnp.ones((M, D), jnp.float32)}, []
    fx, base, choice = {}, None, []
    if cfg.residual_base == "linear":
        try:
            nq = nq_of_state_dim(D)  # a free root + hinges state: constant velocity is a candidate
        except ValueError:
            nq = None
        if H_sel is None or len(H_sel) == 0:
            H_sel, Y_sel = H_train, Y_train
        W, choice = select_ridge(H_train, Y_train, H_sel, Y_sel, cfg.residual_ridge_alphas, nq, refit_on)
        base = ridge_forecast(W, H_train, M)
        fx["res_base"] = jnp.asarray(W, jnp.float32)
    fx["res_scale"] = jnp.asarray(residual_scale(H_train, Y_train, base))
    return fx, choice


def _params_of(state, fx=None, cfg=None) -> dict:
    out = {"coarse": state["coarse"], "refine": state["refine"]}
    if cfg is not None and cfg.residual:
        out.update(fx)
    return out
