"""The real stage functions: each one glues the layers (data -> model -> prior -> control) to the engine.

The engine (``sdo.orchestrate``) imports this module lazily and calls the functions registered here
with a :class:`~sdo.orchestrate.context.RunContext`; they read their inputs from upstream run
directories, checkpoint through ``ctx.ckpt``, log metrics through ``ctx.log_metrics`` and store
their outputs with ``ctx.write_artifact``. Nothing here re-implements science: it only wires.
The driver imports this module too (to register the stages), so JAX, MuJoCo and pandas are imported
inside the stage functions that use them.

Artifacts (under ``<run>/artifacts/``):
  dataset      dataset.npz                         (sdo.data.MotionDataset)
  pretrain     predictor.msgpack                   (sdo.model.train.PredictorBundle)
  calibration  calibration.npz, prior_<ref>.npz, spearman.csv, roles.csv
  control      policy.msgpack, rollout.png, eval.json
"""
from __future__ import annotations

import json
import logging
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from sdo.config import SDOConfig
from sdo.data.dataset import MotionDataset
from sdo.orchestrate.context import Interrupted, RunContext, RunFailed
from sdo.orchestrate.registry import register_stage
from sdo.study import ROLES, control_references, control_role, prior_filename, resolve_sdo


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
    from sdo.data.build import build_dataset  # local: keeps MuJoCo out of the driver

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
    from sdo.model.train import PredictorBundle, param_count, train_predictor  # local: keeps JAX out of the driver
    from sdo.model.windows import (  # local: keeps JAX out of the driver
                                   anchor_of, clip_groups, clip_states, heading_of, make_windows, refine_split,
                                   split_windows, window_counts, window_state_stats)

    ds = load_dataset(ctx)
    mcfg, tcfg = ctx.cfg.model, ctx.cfg.train
    clips = ds.role("pretrain")
    states = [clip_states(t, t.name) for t in clips]
    anchor = anchor_of(mcfg)
    hnq = heading_of(mcfg, int(states[0].shape[1]))
    mean, std = window_state_stats(states, mcfg.n_hist, mcfg.n_fut, anchor, hnq)
    H, Y = make_windows(states, mcfg.n_hist, mcfg.n_fut, mean, std, anchor=anchor, heading_nq=hnq)
    counts = window_counts(states, mcfg.n_hist, mcfg.n_fut)
    groups = clip_groups([t.name for t in clips])  # a mirrored clip is split like its source
    tr, ho = split_windows(counts, tcfg.heldout_fraction, ctx.seed, mcfg.n_hist, mcfg.n_fut, groups)
    if len(tr) == 0:
        raise RunFailed("pretraining corpus gives no training windows")
    tr1, tr2 = refine_split(counts, tr, tcfg.refine_fraction, ctx.seed, mcfg.n_hist, mcfg.n_fut, groups)
    if len(tr1) == 0 or len(tr2) == 0:
        raise RunFailed(f"train.refine_fraction={tcfg.refine_fraction} leaves {len(tr1)} stage-1 and {len(tr2)} "
                        "refiner windows; both must be non-empty")

    def log(step, d):
        ctx.log_metrics(step, d)
        ctx.progress(step, tcfg.coarse_steps + tcfg.refine_train_steps)

    params, info = train_predictor(H[tr1], Y[tr1], H[ho], Y[ho], mcfg, tcfg, ctx.seed,
                                   H_refine=H[tr2], Y_refine=Y[tr2], H_base=H[tr], Y_base=Y[tr],
                                   checkpoint=ctx.ckpt, log=log, should_stop=ctx.should_stop)
    if info.get("interrupted"):
        raise Interrupted()
    bundle = PredictorBundle(mcfg, int(H.shape[2]), mean, std, params)
    ctx.write_artifact("predictor.msgpack", bundle.to_bytes())
    # what the calibration stage needs to re-derive the held-out blocks (forecast baselines, issue 18)
    ctx.write_artifact("split.json", json.dumps({"seed": int(ctx.seed), "heldout_fraction": float(tcfg.heldout_fraction),
                                                 "clips": [t.name for t in clips], "n_hist": mcfg.n_hist,
                                                 "n_fut": mcfg.n_fut}, sort_keys=True))
    out = {k: v for k, v in info.items() if isinstance(v, (int, float, bool, str)) or v is None}
    if info.get("residual_base_choice"):  # the ridge base's penalty per horizon (PredictorConfig.residual_base)
        out["residual_base_choice"] = info["residual_base_choice"]
    out.update(n_windows=int(len(H)), n_clips=len(clips), params=param_count(mcfg, int(H.shape[2])),
               predictor_params_sha256=bundle.params_sha256)
    return out


def load_bundle(ctx: RunContext):
    from sdo.model.train import PredictorBundle  # local: keeps JAX out of the driver

    p = _artifact(ctx.inputs["predictor"], "predictor.msgpack")
    return PredictorBundle.from_bytes(p.read_bytes(), where=str(p))


# -------------------------------------------------------------------------------------- calibration
@register_stage("calibration")
def run_calibration(ctx: RunContext) -> dict:
    """Sec. 3.6 calibration, the trajectory-bound priors (Alg. 1), prior sanity, the forecast baselines
    and the energy-error tables (Sec. 4.5, pooled and within clip)."""
    import pandas as pd  # local: pandas is slow to import

    from sdo.model.forecast import forecast_summary, forecast_table, model_label  # local: keeps JAX out of the driver
    from sdo.model.windows import clip_groups, window_counts  # local: keeps JAX out of the driver
    from sdo.prior.analysis import bootstrap_warning, energy_error_tables  # local: keeps JAX out of the driver
    from sdo.prior.build import build_prior, save_prior  # local: keeps JAX out of the driver
    from sdo.prior.calibrate import calibrate_dataset, save_calibration  # local: keeps JAX out of the driver
    from sdo.prior.sanity import (  # local: keeps JAX out of the driver
                                  SANITY_COLUMNS, distribution_rows, perfect_tracker_distances, sanity_rows,
                                  sanity_verdict)

    ds = load_dataset(ctx)
    bundle = load_bundle(ctx)
    ccfg = ctx.cfg.calibration
    label = model_label(bundle.cfg, bundle.state_dim)
    cal = calibrate_dataset(ds, bundle, ccfg)
    shas = {}
    _write_file_artifact(ctx, "calibration.npz", lambda p: shas.setdefault("cal", save_calibration(cal, p)))
    ctx.progress(1, 5)
    # priors for every trajectory a control stage may track: validation clips and formal references,
    # each with its sanity check (sdo.prior.sanity): the distance of a perfect tracker to the targets
    priors, sanity, dist, warnings = {}, [], [], []
    for role in ("validation", "formal"):
        for name in ds.roles.get(role, ()):
            if name in priors:
                continue
            pr = build_prior(ds.trajectories[name], ds.layout, bundle, cal, name=name)
            _write_file_artifact(ctx, prior_filename(name), lambda p, pr=pr: save_prior(pr, p))
            _, d_prior, d_hold = perfect_tracker_distances(ds.trajectories[name], pr, ds.layout)
            rows = sanity_rows(label, name, role, d_prior, d_hold, ccfg.sanity_tau_distance)
            sanity += rows
            dist += distribution_rows(label, name, role, d_prior, d_hold)
            verdict = sanity_verdict(rows + sanity_rows(label, name, role, d_prior, d_hold, [ccfg.sanity_goal_tau]),
                                     ccfg.sanity_goal_tau, ccfg.sanity_min_agreement)
            if verdict and role == "formal":
                warnings.append(verdict)
                logging.getLogger("sdo").warning("calibration: %s", verdict)
            priors[name] = {"n_valid": int(pr.valid.sum()), "T": int(pr.T),
                            "mean_E_lat": float(np.mean(pr.E_lat[pr.valid])) if pr.valid.any() else None,
                            "mean_E_ref": float(np.mean(pr.E_ref[pr.valid])) if pr.valid.any() else None,
                            "median_d_prior": float(np.median(d_prior)), "median_d_hold_last": float(np.median(d_hold)),
                            "sanity_ok": verdict is None}
    ctx.write_artifact("prior_sanity.csv", pd.DataFrame(sanity, columns=SANITY_COLUMNS).to_csv(index=False), log=True)
    ctx.write_artifact("prior_sanity_dist.csv", pd.DataFrame(dist).to_csv(index=False))
    ctx.progress(2, 5)
    # energy-error analysis on the validation subset (Fig. 4), pooled and within each clip, block
    # bootstrap; E_SDO with the spec's calibration.lambda_ref (default: the paper's Eq. 23 value)
    val = ds.role("validation")
    table, within = energy_error_tables(val, ds.layout, bundle, cal, ccfg.lambda_ref, ccfg,
                                        names=list(ds.roles["validation"]))
    energy_warnings = [w for w in (bootstrap_warning(table, "energy table (pooled)"),
                                   bootstrap_warning(within, "energy table (within clip)")) if w]
    for w in energy_warnings:
        logging.getLogger("sdo").warning("calibration: %s", w)
    ctx.write_artifact("spearman.csv", table.to_csv(index=False), log=True)
    ctx.write_artifact("spearman_within.csv", within.to_csv(index=False), log=True)
    ctx.progress(3, 5)
    # forecast baselines (issue 18): never-seen clips and the pretraining's held-out blocks
    pre = ds.role("pretrain")
    seen = set(clip_groups(list(ds.roles["pretrain"])))
    unseen_names = [n for r in ("calibration", "validation") for n in ds.roles.get(r, ())
                    if clip_groups([n])[0] not in seen]
    unseen_names = list(dict.fromkeys(unseen_names))
    split = _pretrain_split(ctx)
    fc = forecast_table(pre, [ds.trajectories[n] for n in unseen_names], bundle, horizons=ccfg.horizons,
                        nq=int(ds.layout.nq), quat_blocks=ds.layout.quat_blocks,
                        heldout_fraction=split.get("heldout_fraction"), split_seed=split.get("seed"),
                        groups=clip_groups(list(ds.roles["pretrain"])), alpha=ccfg.forecast_ridge_alpha, model=label)
    whole = fc[fc["part"] == "all"][["model", "split", "horizon", "forecast", "mse"]]
    ctx.write_artifact("forecast_baselines.csv", whole.to_csv(index=False), log=True)
    ctx.write_artifact("forecast_baselines_parts.csv", fc.to_csv(index=False), log=True)
    summary = forecast_summary(fc)
    ctx.progress(4, 5)
    c = bundle.cfg
    rows = []
    for role in ROLES:
        trajs = ds.role(role)
        rows.append({"role": role, "clips": " ".join(t.name for t in trajs),
                     "windows": int(sum(window_counts([t for t in trajs], c.n_hist, c.n_fut)))})
    ctx.write_artifact("roles.csv", pd.DataFrame(rows).to_csv(index=False))
    ctx.progress(5, 5)
    unseen = {f"unseen_{r['forecast']}_mse_h{r['horizon']}": float(r["mse"])
              for r in whole[whole["split"] == "unseen"].to_dict("records")}
    return {"n_windows": int(cal.n_windows), "lat_q50": float(cal.lat_q50), "lat_q95": float(cal.lat_q95),
            "ref_q50": float(cal.ref_q50), "ref_q95": float(cal.ref_q95), "priors": priors,
            "calibration_sha256": shas["cal"], "model": label, "unseen_clips": unseen_names, **unseen,
            "forecast_summary": summary, "prior_warnings": warnings, "energy_warnings": energy_warnings,
            "scale_floor_q": float(ccfg.scale_floor_q), "scale_floor_qd": float(ccfg.scale_floor_qd),
            "prior_sanity": sanity,
            "spearman": json.loads(table.to_json(orient="records")),
            "spearman_within": json.loads(within.to_json(orient="records"))}


def _pretrain_split(ctx: RunContext) -> dict:
    """The pretraining's held-out split settings: its split.json artifact, else its stored config."""
    run = _one(ctx.inputs["predictor"])
    p = run / "artifacts" / "split.json"
    if p.is_file():
        return json.loads(p.read_text())
    c = run / "config.json"
    if c.is_file():
        cfg = json.loads(c.read_text())
        train = (cfg.get("config") or cfg).get("train") or {}
        if "heldout_fraction" in train and cfg.get("seed") is not None:
            return {"seed": int(cfg["seed"]), "heldout_fraction": float(train["heldout_fraction"])}
    return {}


# ------------------------------------------------------------------------------------------ control
_ENVS: dict[tuple, Any] = {}


def build_control_env(ds, cfg, kind: str, calibration: Path, *, worlds: int | None = None):
    """The imitation env of a control run of ``kind`` and the reference names it tracks.

    ``ds`` is the run's ``MotionDataset``, ``cfg`` its control config (``env``, ``sdo``; a
    ``ControlRunConfig`` or a stage model), ``calibration`` the calibration run's artifacts folder
    (its ``prior_*.npz`` files, ``sdo.study.prior_filename``). The stages and
    ``scripts/reevaluate.py`` build their envs here. Raises ``RunFailed`` naming what is missing."""
    from sdo.control.env import ImitationEnv  # local: keeps JAX out of the driver
    from sdo.prior.artifacts import ArtifactError  # local: keeps JAX out of the driver
    from sdo.prior.build import load_prior  # local: keeps JAX out of the driver

    refs = control_references(cfg.env.references, ds.roles, kind)
    if not refs:
        raise RunFailed(f"no reference trajectories: env.references is empty and the dataset role "
                        f"{control_role(kind)!r} is empty")
    unknown = [r for r in refs if r not in ds.trajectories]
    if unknown:
        raise RunFailed(f"env.references: {unknown} not in the dataset")
    priors = []
    for r in refs:
        path = Path(calibration) / prior_filename(r)
        if not path.is_file():
            raise RunFailed(f"upstream artifact missing: {path}")
        try:
            priors.append(load_prior(path, ds.layout))
        except ArtifactError as e:
            raise RunFailed(str(e)) from None
    env = ImitationEnv(cfg.env, ds.model_xml, ds.layout, [ds.trajectories[r] for r in refs], priors,
                       distance_weights=(cfg.sdo.w_pos, cfg.sdo.w_vel, cfg.sdo.w_rot), worlds=worlds)
    return env, refs


def control_env(ctx: RunContext, group_size: int = 1):
    """The imitation env (and its PPO trainer) for a control run; cached so that runs and stages
    that share references and settings share one compiled program. ``group_size`` runs are stepped
    at once (the Warp backend sizes its contact buffers for all their envs)."""
    from sdo.control.ppo import make_train  # local: keeps JAX out of the driver

    ds = load_dataset(ctx)
    cfg = ctx.cfg
    refs = control_references(cfg.env.references, ds.roles, ctx.kind)
    cal = _artifact(ctx.inputs["calibration"], "calibration.npz")
    worlds = max(group_size * cfg.ppo.num_envs, cfg.eval.num_envs) if cfg.env.backend == "warp" else None
    key = (ds.sha256(), tuple(refs), cfg.env.model_dump_json(), cfg.ppo.model_dump_json(), str(cal.resolve()),
           (cfg.sdo.w_pos, cfg.sdo.w_vel, cfg.sdo.w_rot), worlds)
    if key not in _ENVS:
        env, refs = build_control_env(ds, cfg, ctx.kind, cal.parent, worlds=worlds)
        _ENVS.clear()  # one env at a time per process keeps memory flat
        _ENVS[key] = (env, make_train(cfg.ppo, env), refs)
    return _ENVS[key]


def sdo_params_for(ctx: RunContext):
    """Eq. 20's parameters of a run: the stage's (locked) SDO values, the swept cell, the condition
    (``sdo.study.resolve_sdo``, the rule the plan resolved the run's config with; it is idempotent)."""
    from sdo.control.env import SDOParams  # local: keeps JAX out of the driver

    vals = resolve_sdo(ctx.cfg.sdo.model_dump(), ctx.condition, cell=ctx.params)
    return SDOParams.from_config(SDOConfig(**vals)), vals


def _last_logged(c) -> dict:
    """The metrics the run logged at its highest update ({} if none)."""
    rows = c.rundir.read_metrics() if c.rundir is not None else []
    return max(rows, key=lambda m: m.get("step", -1)) if rows else {}


def _device() -> str:
    import jax  # local: keeps JAX out of the driver

    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d.platform)}"


def _attempts_summary(history: list[dict], device: str, wall_s: float, sps: float | None = None) -> dict:
    """What a run's results say of all its processes, not only the last (``device``, ``wall_s``,
    ``sps_aggregate`` are this process's): ``devices``, every device an attempt trained or evaluated
    on, in order; ``attempts``; ``wall_s_total``, this process's wall time plus the earlier attempts'
    (started to ended, as status.json's history has them; a killed one to its last progress report);
    ``sps_by_attempt``, one run's env-steps/s in each attempt (an earlier one's from its last progress
    report, None where it reported none; the last is ``sps``, this process's)."""
    earlier = history[:-1]
    devices: list[str] = []
    for d in [h.get("device") for h in earlier] + [device]:
        if d and d not in devices:
            devices.append(str(d))
    before = sum(max(0.0, float(h["ended"]) - float(h["started"])) for h in earlier
                 if isinstance(h.get("ended"), (int, float)) and isinstance(h.get("started"), (int, float)))
    rates = [float(h["sps"]) if isinstance(h.get("sps"), (int, float)) else None for h in earlier]
    return {"devices": devices, "attempts": max(1, len(history)), "wall_s_total": float(before + wall_s),
            "sps_by_attempt": rates + [None if sps is None else float(sps)]}


def _control_group(ctxs: list[RunContext]) -> list:
    """Train the runs of one group as one vmapped PPO program, then evaluate each (Sec. 4.4)."""
    # A group resumes together from one common checkpoint step, so that the vmapped program (and its
    # numbers) is the same as in an uninterrupted run. A kill while the group's checkpoints were being
    # written leaves some runs one checkpoint ahead: roll those back to the common step (their older
    # checkpoint, or a fresh start at step 0) and drop their metrics past it.
    steps = [(c.ckpt.latest_step() or 0) for c in ctxs]
    if len(set(steps)) > 1:
        common = min(steps)
        ok = all(s == common or common == 0 or any(st == common for st, _ in c.ckpt.files())
                 for c, s in zip(ctxs, steps))
        if ok:
            for c, s in zip(ctxs, steps):
                if s > common:
                    for st, path in c.ckpt.files():
                        if st > common:
                            path.unlink(missing_ok=True)
                    c.truncate_metrics(common)
            steps = [(c.ckpt.latest_step() or 0) for c in ctxs]
    if len(set(steps)) > 1:
        out: dict[int, Any] = {}
        for s in sorted(set(steps)):
            idx = [i for i, x in enumerate(steps) if x == s]
            for i, r in zip(idx, _control_group([ctxs[i] for i in idx])):
                out[i] = r
        return [out[i] for i in range(len(ctxs))]

    import jax  # local: keeps JAX out of the driver
    import jax.numpy as jnp  # local: keeps JAX out of the driver

    from sdo.control.env import SDOParams  # local: keeps JAX out of the driver
    from sdo.control.evaluate import evaluate  # local: keeps JAX out of the driver
    from sdo.control.checkpoint import (  # local: keeps JAX out of the driver
                                        policy_from_runner, restore_runner, restore_runners, serialize_policy,
                                        serialize_runner)
    from sdo.control.train_loop import train_many  # local: keeps JAX out of the driver

    t_start = time.perf_counter()
    c0 = ctxs[0]
    for c in ctxs[1:]:
        for f in ("ppo", "env", "eval"):
            if getattr(c.cfg, f) != getattr(c0.cfg, f):
                raise RunFailed(f"runs grouped into one task differ in {f!r} settings")
    env, trainer, refs = control_env(c0, len(ctxs))
    ppo = c0.cfg.ppo
    sdo_list, sdo_vals = zip(*[sdo_params_for(c) for c in ctxs])
    sdo = SDOParams.stack(list(sdo_list))
    rngs = jnp.stack([jax.random.PRNGKey(c.seed) for c in ctxs])

    runner = None
    if steps[0] > 0:
        if env.backend == "warp":
            # Warp keeps bookkeeping among the derived physics fields (awake counts) and fields shared
            # by all worlds: those come from a fresh init of the same runs, the rest from the checkpoints
            runner = restore_runners(trainer.compiled_init(True)(rngs, env.params),
                                     [c.ckpt.latest()[1] for c in ctxs])
        else:
            template = jax.eval_shape(lambda k: trainer.init(k, env.params), rngs[0])
            singles = [restore_runner(template, c.ckpt.latest()[1]) for c in ctxs]
            runner = jax.tree.map(lambda *xs: jnp.stack(xs), *singles)
    device = _device()
    for c in ctxs:  # which device this attempt ran on, kept in the run's history across resumes
        c.note_attempt(device=device)
    total = ppo.num_updates
    per_update = ppo.num_envs * ppo.num_steps  # env-steps a run takes per PPO update
    rate = [None]  # the last chunk's measured env-steps/s of one run (train_many's timing, no compile)
    for c in ctxs:  # train_many builds (or loads from the cache) its XLA programs first
        c.progress(steps[0] * per_update, total * per_update, phase="compiling", unit="env-steps")

    def checkpoint_fn(update, r):
        for i, c in enumerate(ctxs):
            c.ckpt.save(update, serialize_runner(r, index=i))
            c.progress(update * per_update, total * per_update, phase="training", unit="env-steps",
                       **({"sps": rate[0]} if rate[0] else {}))
        if any(c.should_stop() for c in ctxs):
            raise Interrupted()

    def metrics_fn(i, update, row):
        ctxs[i].log_metrics(update, row)
        if row.get("train/sps"):
            rate[0] = float(row["train/sps"]) / len(ctxs)

    res = train_many(ppo, env, rngs, sdo, runner=runner, trainer=trainer,
                     checkpoint_fn=checkpoint_fn, metrics_fn=metrics_fn)
    for c in ctxs:
        c.progress(total * per_update, total * per_update, phase="evaluating", unit="env-steps")
    results: list = []
    for i, c in enumerate(ctxs):
        if res.failures[i] is not None:
            results.append(RunFailed(res.failures[i]))
            continue
        actor, stats = policy_from_runner(res.runner, i)
        ev = evaluate(actor, stats, env, env_params=env.params, seed=c.seed, activation=ppo.activation,
                      normalize=ppo.normalize_obs, eval_cfg=c.cfg.eval)
        if not all(math.isfinite(v) for v in ev.values()):
            results.append(RunFailed(f"evaluation produced non-finite values: {ev}"))
            continue
        if ev.get("eval_overflow_steps", 0.0) > 0:
            b = env.buffers or {}
            results.append(RunFailed(f"evaluation: Warp contact/constraint buffers overflowed in "
                                     f"{int(ev['eval_overflow_steps'])} env steps (naconmax={b.get('naconmax')}, "
                                     f"njmax={b.get('njmax')})"))
            continue
        # the same evaluator (same seed, same starts) on a policy that always outputs zero torque: the
        # floor a trained policy must clear
        zero_actor = jax.tree.map(jnp.zeros_like, actor)
        ev0 = evaluate(zero_actor, stats, env, env_params=env.params, seed=c.seed, activation=ppo.activation,
                       normalize=ppo.normalize_obs, eval_cfg=c.cfg.eval)
        c.write_artifact("policy.msgpack", serialize_policy(actor, stats, ppo))
        # the last update's training metrics; a run resumed at its last update trained none in this
        # process, so they are the last ones its earlier process logged
        last = res.metrics[i][-1] if res.metrics[i] else _last_logged(c)
        out = dict(ev)
        out.update(zero_action_return=ev0["eval_return"], zero_action_episode_length=ev0["eval_episode_length"])
        out.update(total_timesteps=int(total * ppo.num_envs * ppo.num_steps), updates=int(total),
                   references=refs, sdo=sdo_vals[i], device=device, group_size=len(ctxs),
                   # the runs that shared this vmapped program, in order: a run's floats depend on
                   # its group (XLA batches differently), so this belongs to its provenance
                   group_keys=[x.key for x in ctxs],
                   backend=env.backend, warp_buffers=env.buffers,
                   sps_aggregate=float(res.sps), compile_s=float(res.compile_s),
                   wall_s=float(time.perf_counter() - t_start),
                   **_attempts_summary(c.attempts(), device, float(time.perf_counter() - t_start),
                                       float(res.sps) / len(ctxs) if res.sps and math.isfinite(res.sps) else None),
                   train_mimic_return_final=last.get("train/mimic_return"),
                   train_episode_length_final=last.get("train/episode_length"),
                   train_sdo_bonus_final=last.get("train/sdo_bonus"))
        results.append(out)
    # a picture of one rollout beside its reference, for a person to look at (formal stage, first seed)
    if c0.kind == "formal":
        _rollout_pictures(ctxs, res, env, ppo, results)
    return results


def _rollout_pictures(ctxs, res, env, ppo, results) -> None:
    from sdo.control.checkpoint import policy_from_runner  # local: keeps JAX out of the driver
    from sdo.control.rollout_plot import plot_rollout, rollout  # local: keeps JAX, matplotlib out of the driver

    first_seed = min(c.seed for c in ctxs)
    for i, c in enumerate(ctxs):
        if c.seed != first_seed or isinstance(results[i], Exception):
            continue
        actor, stats = policy_from_runner(res.runner, i)
        ro = rollout(actor, stats, env, activation=ppo.activation, normalize=ppo.normalize_obs)
        _write_file_artifact(c, "rollout.png", lambda p: plot_rollout(ro, p, env.layout.joint_names), log=True)


@register_stage("validation", grouped=True)
def run_validation(ctxs: list[RunContext]) -> list:
    """Sec. 4.3's sweep cells on the validation subset (the engine selects and locks)."""
    return _control_group(ctxs)


@register_stage("diagnostic", grouped=True)
def run_diagnostic(ctxs: list[RunContext]) -> list:
    """Sec. 4.6: baseline / ungated (Eq. 22) / sdo (Eq. 20) on the formal reference."""
    return _control_group(ctxs)


@register_stage("formal", grouped=True)
def run_formal(ctxs: list[RunContext]) -> list:
    """Sec. 4.4 / 5.3: paired seeds, baseline vs sdo on the formal reference."""
    return _control_group(ctxs)
