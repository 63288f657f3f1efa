"""Does the refiner beat the coarse future on windows it did not train on? An ablation on the real corpus.

    python benchmarks/refiner_ablation.py --dataset data/dataset.npz [--size small|full] \
        [--out reports/bench/refiner_ablation_cpu.json]

Trains the predictor on the dataset's pretraining clips (the pretrain stage's windows and leak-free
held-out split) under two refiner set-ups, same seed and steps:

- ``before``: refiner with a randomly initialised head, trained on the same windows as the Transformer
  (``refine_zero_init=False, refine_fraction=0``; the first predictor's set-up, 2026-12-13);
- ``after``: zero-initialised head (starts from the coarse future) and cross-fitting (the refiner
  trains on 30 % of the training windows that stage 1 never saw) at a 10x lower learning rate.

Reports coarse vs refined MSE (normalised state) on the held-out blocks (used for early stopping) and
on every window of the validation clips (never used by either stage), plus a hold-last-frame baseline.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SMALL = dict(d_model=128, heads=4, enc_layers=2, dec_layers=2, ff_dim=256, latent_dim=64, latent_hidden=128,
             refine_steps=20, refine_blocks=2, refine_hidden=256, time_dim=64)


def run(args) -> dict:
    import jax

    from sdo.config import PredictorConfig, PredictorTrainConfig
    from sdo.data.dataset import MotionDataset
    from sdo.model.train import predict_chunked, train_predictor
    from sdo.model.windows import (anchor_of, clip_groups, clip_states, make_windows, refine_split, split_windows,
                                   window_counts, window_state_stats)

    ds = MotionDataset.load(args.dataset)
    base = PredictorConfig(**(SMALL if args.size == "small" else {}))
    clips = ds.role("pretrain")
    states = [clip_states(t, t.name) for t in clips]
    groups = clip_groups([t.name for t in clips])  # a mirrored clip is split like its source
    anchor = anchor_of(base)
    mean, std = window_state_stats(states, base.n_hist, base.n_fut, anchor)
    H, Y = make_windows(states, base.n_hist, base.n_fut, mean, std, anchor=anchor)
    counts = window_counts(states, base.n_hist, base.n_fut)
    tr, ho = split_windows(counts, 0.1, args.seed, base.n_hist, base.n_fut, groups)
    vstates = [clip_states(t, t.name) for t in ds.role("validation")]
    Hv, Yv = make_windows(vstates, base.n_hist, base.n_fut, mean, std, anchor=anchor)
    out = dict(dataset=args.dataset, n_pretrain_clips=len(clips), size=args.size, seed=args.seed, device=str(jax.devices()[0]),
               python=platform.python_version(), jax=jax.__version__, n_windows=int(len(H)),
               n_heldout=int(len(ho)), n_unseen=int(len(Hv)),
               unseen_clips=list(ds.roles.get("validation", ())),
               hold_last=dict(heldout=float(np.mean((Y[ho] - H[ho][:, -1:]) ** 2)),
                              unseen=float(np.mean((Yv - Hv[:, -1:]) ** 2))), variants={})
    variants = {
        "before": (dict(refine_zero_init=False), dict(refine_fraction=0.0, refine_learning_rate=None)),
        "after": (dict(refine_zero_init=True), dict(refine_fraction=0.3, refine_learning_rate=args.lr / 10)),
    }
    for name, (mupd, tupd) in variants.items():
        if args.variants and name not in args.variants:
            continue
        mcfg = base.model_copy(update=mupd)
        tc = PredictorTrainConfig(batch_size=args.batch, learning_rate=args.lr, coarse_steps=args.coarse_steps,
                                  refine_train_steps=args.refine_steps, eval_every=args.eval_every, patience=5,
                                  **tupd)
        t1, t2 = refine_split(counts, tr, tc.refine_fraction, args.seed, base.n_hist, base.n_fut, groups)
        t0 = time.perf_counter()
        params, info = train_predictor(H[t1], Y[t1], H[ho], Y[ho], mcfg, tc, args.seed, H_refine=H[t2], Y_refine=Y[t2])
        pv = predict_chunked(params, mcfg, Hv)
        out["variants"][name] = dict(
            model=mupd, train=tc.model_dump(), n_stage1=int(len(t1)), n_refiner=int(len(t2)),
            heldout_coarse_mse=info["heldout_coarse_mse"], heldout_refined_mse=info["heldout_refined_mse"],
            unseen_coarse_mse=float(np.mean((pv["coarse"] - Yv) ** 2)),
            unseen_refined_mse=float(np.mean((pv["refined"] - Yv) ** 2)),
            coarse_steps_run=info["coarse_steps_run"], refine_steps_run=info["refine_steps_run"],
            wall_s=time.perf_counter() - t0)
        print(name, json.dumps(out["variants"][name]), flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default=str(ROOT / "data" / "dataset.npz"))
    ap.add_argument("--size", choices=("small", "full"), default="small")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--coarse-steps", type=int, default=400)
    ap.add_argument("--refine-steps", type=int, default=300)
    ap.add_argument("--eval-every", type=int, default=25)
    ap.add_argument("--variants", nargs="*", default=None, help="subset of: before after")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "refiner_ablation_cpu.json")
    args = ap.parse_args(argv)
    res = run(args)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_ppo import write_json  # noqa: PLC0415

    write_json(args.out, res)


if __name__ == "__main__":
    main()
