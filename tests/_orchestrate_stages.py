"""Test-only stage functions for the engine's tests (registered through SDO_STAGE_MODULES).

They behave like real stages: they take real time per step (``SDO_FAKE_STEP_S``, default 0.02 s),
checkpoint every few steps (a numpy pytree), log metrics with steps, write checksummed artifacts,
honour ``should_stop()``, and return results that depend only on the seed, the config and the
inputs - so a resumed run must end bit-identical to an uninterrupted one, and a resume that
restarted from a wrong state would not.

Fault injection (environment): ``SDO_FAKE_CRASH_KIND`` + ``SDO_FAKE_CRASH_STEP`` make the first
attempt of every run of that kind kill its own process (``os._exit``) at that step (worker loss);
a control run with ``sdo.beta >= 1`` raises ``RunFailed`` ("NaN physics").

``SDO_FAKE_GROUP_PROGRAM=1`` makes a control group behave as ``sdo/stages.py::_control_group`` does
where its runs' checkpoints differ and none can roll back: the set with the lowest step trains first,
as its own program, then the next; each program reports phase "compiling" and takes
``SDO_FAKE_COMPILE_S`` (default 0) before its first step, and honours a stop at checkpoints only.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from sdo.orchestrate import Interrupted, RunFailed, register_stage


def _step_s() -> float:
    return float(os.environ.get("SDO_FAKE_STEP_S", "0.02"))


def _maybe_crash(ctx, step: int) -> None:
    if os.environ.get("SDO_FAKE_CRASH_KIND") == ctx.kind and int(os.environ.get("SDO_FAKE_CRASH_STEP", "-1")) == step:
        marker = ctx.run_dir / "crashed-once"
        if not marker.exists():
            marker.write_text("x")
            os._exit(17)


def _record_env(ctxs) -> None:
    """What the executor gave this process (a plain file, not an artifact: results stay executor-free)."""
    seen = {k: os.environ.get(k) for k in ("JAX_PLATFORMS", "XLA_PYTHON_CLIENT_MEM_FRACTION", "CUDA_VISIBLE_DEVICES")}
    seen["pid"] = os.getpid()
    seen["group"] = [c.key for c in ctxs]
    for c in ctxs:
        (c.run_dir / "env-seen.json").write_text(json.dumps(seen))


def _group_program() -> bool:
    return os.environ.get("SDO_FAKE_GROUP_PROGRAM") == "1"


def _loop(ctxs, n_steps: int, every: int, update):
    """Step every ctx in lockstep (as one vmapped program would), resuming from checkpoints."""
    _record_env(ctxs)
    if _group_program():
        for ctx in ctxs:
            ctx.progress((ctx.ckpt.latest_step() or 0), n_steps, phase="compiling")
        time.sleep(float(os.environ.get("SDO_FAKE_COMPILE_S", "0")))
    states = []
    for ctx in ctxs:
        latest = ctx.ckpt.latest()
        states.append((latest[0], latest[1]) if latest else (0, {"acc": np.zeros(3), "hist": np.zeros(0)}))
    start = min(s for s, _ in states)
    for step in range(start + 1, n_steps + 1):
        for i, ctx in enumerate(ctxs):
            done, st = states[i]
            if done >= step:
                continue
            _maybe_crash(ctx, step)
            st = update(ctx, step, st)
            ctx.log_metrics(step, {"loss": float(np.abs(st["acc"]).sum()), "value": float(st["acc"][0])})
            if step % every == 0 or step == n_steps:
                ctx.ckpt.save(step, st)
            states[i] = (step, st)
            ctx.progress(step, n_steps, loss=float(np.abs(st["acc"]).sum()))
        time.sleep(_step_s())
        at_ckpt = step % every == 0 or not _group_program()
        if at_ckpt and any(c.should_stop() for c in ctxs) and step < n_steps:
            for i, ctx in enumerate(ctxs):
                ctx.ckpt.save(states[i][0], states[i][1])
            raise Interrupted(f"stopped at step {step}")
    return [st for _, st in states]


def _noise_update(scale: float):
    def update(ctx, step, st):
        rng = np.random.default_rng([ctx.seed, step, int(scale * 1000)])
        acc = 0.9 * st["acc"] + scale * rng.normal(size=3)
        return {"acc": acc, "hist": np.append(st["hist"], acc[0])}
    return update


@register_stage("dataset")
def fake_dataset(ctx):
    roles = ctx.cfg.data.roles
    (st,) = _loop([ctx], 4, 2, _noise_update(0.1))
    payload = {"roles": roles.model_dump(), "rate_hz": ctx.cfg.data.rate_hz, "acc": st["acc"].round(12).tolist()}
    ctx.write_artifact("dataset.json", json.dumps(payload, sort_keys=True).encode())
    return {"clips": len(roles.pretrain) + len(roles.calibration) + len(roles.validation), "checksum": float(st["acc"].sum())}


@register_stage("pretrain")
def fake_pretrain(ctx):
    data = json.loads((ctx.inputs["data"] / "artifacts" / "dataset.json").read_text())
    tr = ctx.cfg.train
    (st,) = _loop([ctx], tr.coarse_steps + tr.refine_train_steps, tr.checkpoint_every, _noise_update(tr.learning_rate * 1000))
    ctx.write_artifact("params.bin", st["acc"].tobytes())
    ctx.write_artifact("curve.csv", "\n".join(f"{i},{v:.12g}" for i, v in enumerate(st["hist"])), log=True)
    return {"final_loss": float(np.abs(st["acc"]).sum()), "data_acc0": data["acc"][0], "steps": int(len(st["hist"]))}


@register_stage("calibration")
def fake_calibration(ctx):
    pred = json.loads((ctx.inputs["predictor"] / "results.json").read_text())
    (st,) = _loop([ctx], 3, 1, _noise_update(0.05))
    cal = {"z_sigma": 1.0 + abs(pred["final_loss"]) * 0.01, "acc": st["acc"].round(12).tolist()}
    ctx.write_artifact("calibration.json", json.dumps(cal, sort_keys=True).encode(), log=True)
    return {"z_sigma": cal["z_sigma"]}


def _control(ctxs):
    steps = [(c.ckpt.latest_step() or 0) for c in ctxs]
    if _group_program() and len(set(steps)) > 1:  # one program per step, the lowest first
        out: dict[int, object] = {}
        for s in sorted(set(steps)):
            idx = [i for i, x in enumerate(steps) if x == s]
            for i, r in zip(idx, _control([ctxs[i] for i in idx])):
                out[i] = r
        return [out[i] for i in range(len(ctxs))]
    cfg0 = ctxs[0].cfg
    n = cfg0.ppo.num_updates
    out_states = []
    failing = [c.cfg.sdo.beta >= 1.0 for c in ctxs]
    states = _loop(ctxs, n, cfg0.ppo.checkpoint_every, _noise_update(0.2))
    for ctx, st, bad in zip(ctxs, states, failing):
        if bad:
            out_states.append(RunFailed(f"NaN in physics state at update 1 (beta={ctx.cfg.sdo.beta:g})"))
            continue
        s = ctx.cfg.sdo
        base = 20.0 - 100 * (s.beta - 0.05) ** 2 - 0.1 * (s.lambda_ref - 2.0) ** 2 - (s.tau_energy - 1.0) ** 2 \
            - (s.tau_distance - 0.5) ** 2
        if ctx.condition == "baseline":
            base -= 0.3
        elif ctx.condition == "ungated":
            base -= 0.6
        out_states.append({"eval_return": float(base + 0.01 * st["acc"][0]), "eval_episode_length": 1000.0,
                           "updates": int(len(st["hist"])), "references": ["fake_reference"]})
    return out_states


for _kind in ("validation", "diagnostic", "formal"):
    register_stage(_kind, grouped=True)(_control)
