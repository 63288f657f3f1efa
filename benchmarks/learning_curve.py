"""How fast does PPO beat a zero-torque policy? A learning curve of one PPO setting, on this machine.

    python benchmarks/learning_curve.py --calibration runs/<calibration run> --updates 120 --eval-every 20 \
        --ppo num_envs=32 num_steps=32 learning_rate=1e-3 --label lr1e-3

Trains ``--seeds`` runs of each ``--conditions`` arm (baseline: beta = 0; sdo: the SDO values given
by ``--sdo``) in one vmapped program, the way a control stage does (``sdo.control.train_loop``), on the
formal reference of the calibration run's dataset, and every ``--eval-every`` updates scores every
run with the common evaluator (Sec. 4.4, beta_eval = 0) beside a zero-torque policy from the same
starts. It answers the quickstart's question (issue 22): how many env-steps, and how many seconds of
these cores, until every formal policy earns ``--goal`` times zero torque's return, for a given PPO
setting. The training's mean SDO bonus per step is reported too (0 for the baseline).

Writes ``reports/bench/learning_curve_<label>.json`` (atomically) unless ``--out`` says otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _kv(items: list[str], where: str) -> dict:
    out = {}
    for it in items:
        if "=" not in it:
            raise SystemExit(f"error: {where}: expected KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calibration", required=True, help="a calibration run's folder in a run store")
    ap.add_argument("--ppo", nargs="*", default=[], metavar="KEY=VALUE", help="PPOConfig fields")
    ap.add_argument("--env", nargs="*", default=["episode_steps=200"], metavar="KEY=VALUE", help="EnvConfig fields")
    ap.add_argument("--sdo", nargs="*", default=["tau_distance=0.5"], metavar="KEY=VALUE",
                    help="SDOConfig fields of the sdo arm (default: Eq. 23's values)")
    ap.add_argument("--conditions", default="baseline,sdo")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--updates", type=int, required=True, help="PPO updates in all")
    ap.add_argument("--eval-every", type=int, required=True, help="updates between evaluations")
    ap.add_argument("--eval-envs", type=int, default=8)
    ap.add_argument("--eval-steps", type=int, default=200)
    ap.add_argument("--goal", type=float, default=1.3, help="return ratio to zero torque to reach")
    ap.add_argument("--label", required=True)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from sdo.config import EnvConfig, EvalConfig, PPOConfig, SDOConfig
    from sdo.control.checkpoint import policy_from_runner
    from sdo.control.env import SDOParams
    from sdo.control.evaluate import evaluate
    from sdo.control.ppo import make_train
    from sdo.control.train_loop import train_many
    from sdo.data.dataset import MotionDataset
    from sdo.stages import build_control_env

    cal = Path(a.calibration)
    inputs = json.loads((cal / "config.json").read_text())["inputs"]
    data_run = cal.parent / inputs["data"][0]
    ds = MotionDataset.load(data_run / "artifacts" / "dataset.npz")
    ppo = PPOConfig(**{"checkpoint_every": a.eval_every, **_kv(a.ppo, "--ppo")})
    env_cfg = EnvConfig(**_kv(a.env, "--env"))
    sdo_cfg = SDOConfig(**_kv(a.sdo, "--sdo"))
    ev_cfg = EvalConfig(num_envs=a.eval_envs, steps=a.eval_steps)

    class _Cfg:  # what build_control_env reads of a control run's config
        env, sdo = env_cfg, sdo_cfg

    env, refs = build_control_env(ds, _Cfg, "formal", cal / "artifacts")
    trainer = make_train(ppo, env)
    conds = a.conditions.split(",")
    runs = [(c, s) for c in conds for s in range(a.seeds)]
    sdo = SDOParams.stack([SDOParams.baseline() if c == "baseline" else SDOParams.from_config(sdo_cfg)
                           for c, _ in runs])
    rngs = jnp.stack([jax.random.PRNGKey(s) for _, s in runs])
    per_update = ppo.num_envs * ppo.num_steps

    bonus: list[list[float]] = [[] for _ in runs]
    train: list[list[tuple[float, float]]] = [[] for _ in runs]

    def metrics_fn(i, update, row):
        if "train/sdo_bonus" in row:
            bonus[i].append(float(row["train/sdo_bonus"]))
        train[i].append((float(row.get("train/mimic_return", float("nan"))),
                         float(row.get("train/episode_length", float("nan")))))

    curve, runner, t_train, t_first = [], None, 0.0, None
    t0 = time.perf_counter()
    for target in range(a.eval_every, a.updates + 1, a.eval_every):
        t = time.perf_counter()
        res = train_many(ppo, env, rngs, sdo, runner=runner, trainer=trainer, num_updates=target,
                         metrics_fn=metrics_fn)
        runner = res.runner
        dt = time.perf_counter() - t
        t_train += dt
        t_first = dt if t_first is None else t_first
        ratios, rets, zeros, lens = [], [], [], []
        for i, (c, s) in enumerate(runs):
            actor, stats = policy_from_runner(runner, i)
            ev = evaluate(actor, stats, env, seed=s, activation=ppo.activation, normalize=ppo.normalize_obs,
                          eval_cfg=ev_cfg)
            ev0 = evaluate(jax.tree.map(jnp.zeros_like, actor), stats, env, seed=s, activation=ppo.activation,
                           normalize=ppo.normalize_obs, eval_cfg=ev_cfg)
            rets.append(ev["eval_return"])
            zeros.append(ev0["eval_return"])
            lens.append(ev["eval_episode_length"])
            ratios.append(ev["eval_return"] / ev0["eval_return"])
        row = dict(updates=target, env_steps_per_run=target * per_update, train_wall_s=round(t_train, 1),
                   wall_s=round(time.perf_counter() - t0, 1), ratio=[round(r, 3) for r in ratios],
                   eval_return=[round(r, 2) for r in rets], zero_return=[round(r, 2) for r in zeros],
                   eval_episode_length=[round(x, 1) for x in lens],
                   train_mimic_return=[round(float(np.nanmean([x[0] for x in t[-a.eval_every:]])), 2) for t in train],
                   train_episode_length=[round(float(np.nanmean([x[1] for x in t[-a.eval_every:]])), 1) for t in train],
                   sdo_bonus_mean=[float(np.mean(b[-a.eval_every:])) if b else 0.0 for b in bonus])
        curve.append(row)
        print(f"[{a.label}] {target:4d} updates  {row['env_steps_per_run']:8d} steps/run  "
              f"{row['wall_s']:6.0f} s  ratio min {min(ratios):.2f} mean {np.mean(ratios):.2f}  "
              f"bonus {max(row['sdo_bonus_mean']):.2e}", flush=True)
    reached = next((r for r in curve if min(r["ratio"]) >= a.goal), None)
    out = dict(label=a.label, runs=[f"{c}/seed{s}" for c, s in runs], reference=refs, ppo=ppo.model_dump(),
               env=env_cfg.model_dump(), sdo=sdo_cfg.model_dump(), eval=ev_cfg.model_dump(), goal=a.goal,
               reached_goal_at=reached and dict(updates=reached["updates"], env_steps_per_run=reached["env_steps_per_run"],
                                                wall_s=reached["wall_s"]),
               first_chunk_s=round(t_first or 0.0, 1), curve=curve,
               machine=dict(host=platform.node(), cpus=os.cpu_count(), device=str(jax.devices()[0])),
               date=time.strftime("%Y-%m-%d"))
    path = Path(a.out or ROOT / "reports" / "bench" / f"learning_curve_{a.label}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1) + "\n")
    os.replace(tmp, path)
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()
