"""Predictor benchmark at full Table-1 size: training throughput and prior construction time.

    python benchmarks/bench_predictor.py --device cpu --steps 3 --batch 32
    python benchmarks/bench_predictor.py --device gpu --steps 50 --batch 256

Synthetic smooth windows of the default humanoid's state dimension (69 = 35 qpos + 34 qvel) stand in
for the corpus (throughput does not depend on the values). Measures, after one compile step each:
stage-1 (coarse, Eq. 7) and stage-2 (refiner through 20 unrolled steps, Eq. 8) training steps in
windows/s, and the time to build a prior (batched inference over every timestep) for a reference of
``--ref-frames`` frames. Writes ``reports/bench/predictor_<device>.json`` atomically.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from sdo.io import atomic_write


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", choices=["cpu", "gpu"], required=True)
    ap.add_argument("--steps", type=int, default=None, help="timed training steps per stage (default cpu 3, gpu 50)")
    ap.add_argument("--batch", type=int, default=None, help="batch size (default cpu 32, gpu 256 = Table 1 training)")
    ap.add_argument("--ref-frames", type=int, default=None, help="reference length for the prior (default cpu 200, gpu 1000)")
    ap.add_argument("--state-dim", type=int, default=69)
    ap.add_argument("--out", default=None, help="output JSON (default reports/bench/predictor_<device>.json)")
    a = ap.parse_args(argv)
    if a.device == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
    steps = a.steps or (3 if a.device == "cpu" else 50)
    batch = a.batch or (32 if a.device == "cpu" else 256)
    ref_frames = a.ref_frames or (200 if a.device == "cpu" else 1000)

    import jax
    import numpy as np

    from sdo.config import PredictorConfig, PredictorTrainConfig
    from sdo.model.train import PredictorBundle, fixed_params, init_params, param_count, predict_chunked, step_fns

    platform_ = jax.devices()[0].platform
    if a.device == "gpu" and platform_ != "gpu":
        print(f"bench_predictor: --device gpu but JAX sees {jax.devices()}", file=sys.stderr)
        return 2
    cfg, D = PredictorConfig(), a.state_dim
    tc = PredictorTrainConfig(batch_size=batch)
    counts = param_count(cfg, D)
    print(f"full-size parameters: {counts}")

    rng = np.random.default_rng(0)
    t = np.arange(cfg.n_hist + cfg.n_fut)[None, :, None] / 100.0
    ph = rng.uniform(0, 6.28, (batch, 1, D))
    X = np.sin(2 * np.pi * (1.0 + rng.uniform(0, 1, (1, 1, D))) * t + ph).astype(np.float32)
    H, Y = X[:, : cfg.n_hist], X[:, cfg.n_hist :]

    params = init_params(cfg, D, 0)
    opt, opt2, step1, step2, _, _ = step_fns(cfg, tc, D)
    fx = fixed_params(H, Y, cfg)  # the untrained parameters (the residual heads' unit and base)
    res = {"device": a.device, "jax_device": str(jax.devices()[0]), "jax": jax.__version__,
           "python": platform.python_version(), "state_dim": D, "batch": batch, "timed_steps": steps,
           "param_count": counts, "config": cfg.model_dump()}

    def timed(fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        jax.block_until_ready(out)
        return out, time.perf_counter() - t0

    pc, o1 = params["coarse"], opt.init(params["coarse"])
    (pc, o1, _), compile1 = timed(step1, pc, o1, H, Y, fx)
    t0 = time.perf_counter()
    for _ in range(steps):
        pc, o1, loss = step1(pc, o1, H, Y, fx)
    jax.block_until_ready(loss)
    dt1 = time.perf_counter() - t0
    res["coarse"] = {"first_step_s": compile1, "step_s": dt1 / steps, "windows_per_s": batch * steps / dt1}
    print(f"coarse: first step {compile1:.1f}s, {dt1 / steps * 1e3:.1f} ms/step, {batch * steps / dt1:.1f} windows/s")

    pr, o2 = params["refine"], opt2.init(params["refine"])
    (pr, o2, _), compile2 = timed(step2, pr, o2, pc, H, Y, fx)
    t0 = time.perf_counter()
    for _ in range(steps):
        pr, o2, loss = step2(pr, o2, pc, H, Y, fx)
    jax.block_until_ready(loss)
    dt2 = time.perf_counter() - t0
    res["refine"] = {"first_step_s": compile2, "step_s": dt2 / steps, "windows_per_s": batch * steps / dt2}
    print(f"refine: first step {compile2:.1f}s, {dt2 / steps * 1e3:.1f} ms/step, {batch * steps / dt2:.1f} windows/s")

    # prior construction: batched inference over all timesteps of a reference (the model part of Alg. 1)
    bundle = PredictorBundle(cfg, D, np.zeros(D), np.ones(D), {"coarse": pc, "refine": pr, **(fx if cfg.residual else {})})
    Hs = np.sin(np.arange(ref_frames)[:, None, None] / 50.0 + np.arange(cfg.n_hist)[None, :, None] / 100.0
                + np.arange(D)[None, None, :]).astype(np.float32)
    _, first = timed(lambda: predict_chunked(bundle.params, cfg, Hs))
    _, again = timed(lambda: predict_chunked(bundle.params, cfg, Hs))
    res["prior"] = {"frames": ref_frames, "first_call_s": first, "build_s": again, "frames_per_s": ref_frames / again}
    print(f"prior: {ref_frames} frames, first call {first:.1f}s, then {again:.2f}s ({ref_frames / again:.0f} frames/s)")

    out = Path(a.out or f"reports/bench/predictor_{a.device}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
