"""The real stage functions: each one glues the layers (data -> model -> prior -> control) to the engine.

The engine (``sdo.orchestrate``) imports this module lazily and calls the functions registered here
with a :class:`~sdo.orchestrate.context.RunContext`; they read their inputs from upstream run
directories, checkpoint through ``ctx.ckpt``, log metrics through ``ctx.log_metrics`` and store
their outputs with ``ctx.write_artifact``. Nothing here re-implements science: it only wires.

Artifacts (under ``<run>/artifacts/``):
  dataset      dataset.npz                         (sdo.data.MotionDataset)
  pretrain     predictor.msgpack                   (sdo.model.train.PredictorBundle)
  calibration  calibration.npz, prior_<ref>.npz, spearman.csv, roles.csv
  control      policy.msgpack, rollout.png, eval.json
"""
from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from sdo.orchestrate.context import Interrupted, RunContext, RunFailed
from sdo.orchestrate.registry import register_stage


# ------------------------------------------------------------------------------------------ helpers
def _one(path: Any) -> Path:
    if isinstance(path, list):
        if len(path) != 1:
            raise RunFailed(f"expected one upstream run, got {len(path)}")
        path = path[0]
    return Path(path)


def _artifact(run_dir: Any, name: str) -> Path:
    p = _one(run_dir) / "artifacts" / name
    if not p.is_file():
        raise RunFailed(f"upstream artifact missing: {p}")
    return p


_DATASETS: dict[str, Any] = {}


def load_dataset(ctx: RunContext):
    """The dataset of the ``data`` input (cached per process: grouped runs share it)."""
    from sdo.data.dataset import MotionDataset

    p = _artifact(ctx.inputs["data"], "dataset.npz")
    key = str(p.resolve())
    if key not in _DATASETS:
        _DATASETS[key] = MotionDataset.load(p)
    return _DATASETS[key]


def _write_file_artifact(ctx: RunContext, name: str, writer, *, log: bool = False) -> Path:
    """Let ``writer(path)`` write a file in a temp dir, then store it atomically as an artifact."""
    with tempfile.TemporaryDirectory(dir=ctx.run_dir) as d:
        tmp = Path(d) / name
        writer(tmp)
        return ctx.write_artifact(name, tmp, log=log)


# ------------------------------------------------------------------------------------------ dataset
@register_stage("dataset")
def run_dataset(ctx: RunContext) -> dict:
    """Build the corpus (pybullet's DeepMimic clips, or an exported file) and store it as one file."""
    from sdo.data.dataset import build_dataset

    ds = build_dataset(ctx.cfg.data)
    sha = ds.sha256()
    _write_file_artifact(ctx, "dataset.npz", ds.save)
    roles = {r: list(v) for r, v in ds.roles.items()}
    clips = {n: {"collection": t.collection, "frames": int(t.frames), "duration_s": float(t.duration_s)}
             for n, t in ds.trajectories.items()}
    return {"dataset_sha256": sha, "n_trajectories": len(ds.trajectories), "roles": roles,
            "nq": int(ds.layout.nq), "nv": int(ds.layout.nv), "trajectories": clips}


# ----------------------------------------------------------------------------------------- pretrain
@register_stage("pretrain")
def run_pretrain(ctx: RunContext) -> dict:
    """Two-stage predictor pretraining (Eqs. 7-8) on the pretraining role's windows."""
    from sdo.model.train import PredictorBundle, param_count, train_predictor
    from sdo.model.windows import clip_states, make_windows, split_windows, state_stats, window_counts

    ds = load_dataset(ctx)
    mcfg, tcfg = ctx.cfg.model, ctx.cfg.train
    clips = ds.role("pretrain")
    states = [clip_states(t, t.name) for t in clips]
    mean, std = state_stats(states)
    H, Y = make_windows(states, mcfg.n_hist, mcfg.n_fut, mean, std)
    counts = window_counts(states, mcfg.n_hist, mcfg.n_fut)
    tr, ho = split_windows(counts, tcfg.heldout_fraction, ctx.seed, mcfg.n_hist, mcfg.n_fut)
    if len(tr) == 0:
        raise RunFailed("pretraining corpus gives no training windows")

    def log(step, d):
        ctx.log_metrics(step, d)
        ctx.progress(step, tcfg.coarse_steps + tcfg.refine_train_steps)

    params, info = train_predictor(H[tr], Y[tr], H[ho], Y[ho], mcfg, tcfg, ctx.seed,
                                   checkpoint=ctx.ckpt, log=log, should_stop=ctx.should_stop)
    if info.get("interrupted"):
        raise Interrupted()
    bundle = PredictorBundle(mcfg, int(H.shape[2]), mean, std, params)
    ctx.write_artifact("predictor.msgpack", bundle.to_bytes())
    out = {k: v for k, v in info.items() if isinstance(v, (int, float, bool, str)) or v is None}
    out.update(n_windows=int(len(H)), n_clips=len(clips), params=param_count(mcfg, int(H.shape[2])),
               predictor_params_sha256=bundle.params_sha256)
    return out


def load_bundle(ctx: RunContext):
    from sdo.model.train import PredictorBundle

    p = _artifact(ctx.inputs["predictor"], "predictor.msgpack")
    return PredictorBundle.from_bytes(p.read_bytes(), where=str(p))


# -------------------------------------------------------------------------------------- calibration
def control_references(ds, stage_role: str) -> list[str]:
    return list(ds.roles.get(stage_role, ()))


@register_stage("calibration")
def run_calibration(ctx: RunContext) -> dict:
    """Sec. 3.6 calibration, the trajectory-bound priors (Alg. 1) and the energy-error table (Sec. 4.5)."""
    import pandas as pd

    from sdo.model.windows import window_counts
    from sdo.prior.analysis import energy_error_table
    from sdo.prior.build import build_prior, save_prior
    from sdo.prior.calibrate import calibrate_dataset, save_calibration

    ds = load_dataset(ctx)
    bundle = load_bundle(ctx)
    ccfg = ctx.cfg.calibration
    cal = calibrate_dataset(ds, bundle, ccfg)
    shas = {}
    _write_file_artifact(ctx, "calibration.npz", lambda p: shas.setdefault("cal", save_calibration(cal, p)))
    ctx.progress(1, 4)
    # priors for every trajectory a control stage may track: validation clips and formal references
    priors = {}
    for role in ("validation", "formal"):
        for name in ds.roles.get(role, ()):
            if name in priors:
                continue
            pr = build_prior(ds.trajectories[name], ds.layout, bundle, cal, name=name)
            _write_file_artifact(ctx, prior_filename(name), lambda p, pr=pr: save_prior(pr, p))
            priors[name] = {"n_valid": int(pr.valid.sum()), "T": int(pr.T),
                            "mean_E_lat": float(np.mean(pr.E_lat[pr.valid])) if pr.valid.any() else None,
                            "mean_E_ref": float(np.mean(pr.E_ref[pr.valid])) if pr.valid.any() else None}
    ctx.progress(2, 4)
    # energy-error analysis on the validation subset (Fig. 4); lambda_ref of the paper's Eq. 23 for E_SDO
    val = ds.role("validation")
    table = energy_error_table(val, ds.layout, bundle, cal, 2.0, ccfg)
    ctx.write_artifact("spearman.csv", table.to_csv(index=False), log=True)
    ctx.progress(3, 4)
    c = bundle.cfg
    rows = []
    for role in ("pretrain", "calibration", "validation", "formal"):
        trajs = ds.role(role)
        rows.append({"role": role, "clips": " ".join(t.name for t in trajs),
                     "windows": int(sum(window_counts([t for t in trajs], c.n_hist, c.n_fut)))})
    ctx.write_artifact("roles.csv", pd.DataFrame(rows).to_csv(index=False))
    ctx.progress(4, 4)
    return {"n_windows": int(cal.n_windows), "lat_q50": float(cal.lat_q50), "lat_q95": float(cal.lat_q95),
            "ref_q50": float(cal.ref_q50), "ref_q95": float(cal.ref_q95), "priors": priors,
            "calibration_sha256": shas["cal"],
            "spearman": json.loads(table.to_json(orient="records"))}


def prior_filename(name: str) -> str:
    return "prior_" + name.replace("/", "__") + ".npz"
