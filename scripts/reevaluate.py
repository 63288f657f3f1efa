"""Re-run the common evaluator (Sec. 4.4) on a stage's trained policies with more envs.

    python scripts/reevaluate.py --store /tmp/st/runs --dataset data/dataset.npz --stage formal \
        --envs 512 --out reports/formal_20m/reeval/formal_e512.json

Why: the study's evaluator (32 envs x 1000 steps, about 190 episodes a policy) has its own sampling
noise, and the paired differences of the formal study are a few return points. This re-evaluates every
finished run of ``--stage`` whose ``policy.msgpack`` is in the store (unpack the policies archive of a
GPU call over the store first) with ``--envs`` envs, the run's own env settings and priors, frozen
observation statistics, deterministic actions and beta_eval = 0 -- the stage's evaluator except for
the number of envs -- and, with ``--zero``, the zero-torque policy on the same starts. ``--backend jax``
steps MJX's JAX physics instead of the run's own (Warp's, for the GPU studies), so a CPU can re-run a
GPU study's evaluator, and a reader sees whether a result holds on the other physics. The starts are drawn from
``PRNGKey(seed + --seed-offset)``, the same for the two conditions of a seed (as in the stage). It
also re-runs the stage's own 32-env evaluation of each policy on this machine (``--check``), so a
reader sees how close this machine's physics comes to the GPU's numbers in the store. The paired
statistics of the re-evaluated numbers come from ``analysis.stats.compare_family``.
The run store is only read; the output JSON is written atomically.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from _code import _fail, use_code  # noqa: E402

use_code(sys.argv[1:] if __name__ == "__main__" else [])  # --code: a pinned study's sdo/
from sdo.io import atomic_write  # noqa: E402


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        _fail(f"{path}: cannot read ({e})")
        raise


def stage_runs(store: Path, stage: str, code_version: str) -> list[dict]:
    """Finished runs of ``stage`` made with engine code ``code_version`` (config, results, policy
    path), sorted by condition and seed. A store may also hold runs of older code (other keys)."""
    runs = []
    for d in sorted(p for p in store.iterdir() if p.is_dir()):
        cfg_p, st_p = d / "config.json", d / "status.json"
        if not (cfg_p.exists() and st_p.exists()):
            continue
        cfg = _read(cfg_p)
        if cfg.get("stage") != stage or cfg.get("code_version") != code_version:
            continue
        if _read(st_p).get("status") != "done":
            continue
        pol = d / "artifacts" / "policy.msgpack"
        runs.append(dict(key=d.name, dir=d, cfg=cfg, results=_read(d / "results.json"), policy=pol))
    return sorted(runs, key=lambda r: (r["cfg"]["condition"], r["cfg"]["seed"]))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, required=True, help="a run store's runs/ folder")
    ap.add_argument("--dataset", type=Path, default=None,
                    help="the exported dataset file (default: the runs' data-stage artifact in the store; "
                         "GPU stores leave it out: give data/dataset.npz)")
    ap.add_argument("--stage", default="formal")
    ap.add_argument("--envs", type=int, default=512)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument("--check", action="store_true", help="also re-run the stage's own evaluator settings")
    ap.add_argument("--zero", action="store_true", help="also evaluate zero torque on the same starts")
    ap.add_argument("--backend", choices=["jax", "warp"], default=None,
                    help="step the physics with this backend instead of each run's own (jax: MJX's JAX "
                         "physics, which runs on a CPU; the same model and solver settings)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--code", default=None,
                    help="a folder holding sdo/, or a sdo-*.tar.gz from scripts/study_code.sh: the study's "
                         "pinned code (its hash is the code version the runs must carry)")
    args = ap.parse_args(argv)
    code_root = use_code(["--code", args.code]) if args.code is not None else None  # fails if sdo came from elsewhere
    if args.envs < 1 or args.steps < 1:
        _fail("--envs and --steps must be positive")
    if not args.store.is_dir():
        _fail(f"--store: {args.store} is not a folder")
    from sdo.orchestrate.plan import _code_version, code_version

    # --code: the hash of that sdo/ (SDO_CODE_VERSION does not override it); else as for sdo-run
    cv = _code_version(str(code_root / "sdo")) if code_root is not None else code_version()
    runs = stage_runs(args.store, args.stage, cv)
    if not runs:
        _fail(f"--store: {args.store} has no finished run of stage '{args.stage}' with code version {cv[:12]}"
              " (give --code with the study's pinned sdo/, or set SDO_CODE_VERSION)")
    seen: dict = {}
    for r in runs:
        cs = (r["cfg"]["condition"], r["cfg"]["seed"])
        if cs in seen:
            _fail(f"--store: runs {seen[cs]} and {r['key']} are both {cs[0]} seed {cs[1]} of stage "
                  f"'{args.stage}' (a store of one study and one spec is expected)")
        seen[cs] = r["key"]
    missing = [r["key"] for r in runs if not r["policy"].exists()]
    if missing:
        _fail(f"--store: no artifacts/policy.msgpack for runs {missing} (unpack the call's policies archive)")

    import jax
    import jax.numpy as jnp

    from analysis.stats import compare_family
    from sdo.config import EvalConfig
    from sdo.control.evaluate import evaluate
    from sdo.control.checkpoint import load_policy
    from sdo.data.dataset import DatasetError, MotionDataset
    from sdo.orchestrate.context import RunFailed
    from sdo.orchestrate.spec import typed_run_config
    from sdo.stages import build_control_env
    from sdo.study import control_references

    if args.dataset is None:
        data_keys = {k for r in runs for k in r["cfg"]["inputs"].get("data", [])}
        if len(data_keys) != 1:
            _fail(f"--dataset: the runs name {len(data_keys)} data runs; give the dataset file")
        args.dataset = args.store / data_keys.pop() / "artifacts" / "dataset.npz"
        if not args.dataset.exists():
            _fail(f"--dataset: {args.dataset} is not in the store; give the exported dataset file")
    try:
        ds = MotionDataset.load(args.dataset)
    except DatasetError as e:
        _fail(str(e))
    envs: dict = {}
    rows = []
    t0 = time.perf_counter()
    for r in runs:
        c = r["cfg"]
        run_cfg = typed_run_config(c["kind"], c["config"])
        if args.backend is not None and (run_cfg.env.backend or "jax") != args.backend:  # None: the JAX physics
            run_cfg = run_cfg.model_copy(update={"env": run_cfg.env.model_copy(update={"backend": args.backend})})
        refs = control_references(run_cfg.env.references, ds.roles, c["kind"])
        cal = args.store / c["inputs"]["calibration"][0] / "artifacts"
        sdo_cfg = run_cfg.sdo
        ekey = (run_cfg.env.model_dump_json(), tuple(refs), str(cal), (sdo_cfg.w_pos, sdo_cfg.w_vel, sdo_cfg.w_rot))
        if ekey not in envs:
            try:
                envs[ekey] = build_control_env(ds, run_cfg, c["kind"], cal)[0]
            except RunFailed as e:
                _fail(f"run {r['key']}: {e}")
        env = envs[ekey]
        try:
            actor, stats, settings = load_policy(r["policy"].read_bytes(), str(r["policy"]))
        except ValueError as e:
            _fail(str(e))
        zero = jax.tree.map(jnp.zeros_like, actor)
        kw = dict(env_params=env.params, activation=settings["activation"], normalize=settings["normalize_obs"])
        big = EvalConfig(num_envs=args.envs, steps=args.steps)
        seed = int(c["seed"]) + args.seed_offset
        ev = evaluate(actor, stats, env, seed=seed, eval_cfg=big, **kw)
        ev0 = evaluate(zero, stats, env, seed=seed, eval_cfg=big, **kw) if args.zero else {}
        row = dict(key=r["key"], condition=c["condition"], seed=int(c["seed"]), eval_seed=seed,
                   backend=run_cfg.env.backend or "jax", trained_backend=c["config"]["env"].get("backend") or "jax",
                   eval_return=ev["eval_return"], eval_episode_length=ev["eval_episode_length"],
                   eval_episodes=ev["eval_episodes"], zero_action_return=ev0.get("eval_return"),
                   zero_action_episode_length=ev0.get("eval_episode_length"),
                   stored_eval_return=r["results"].get("eval_return"),
                   stored_eval_episode_length=r["results"].get("eval_episode_length"),
                   stored_device=r["results"].get("device"))
        if args.check:
            ev_c = evaluate(actor, stats, env, seed=int(c["seed"]), eval_cfg=run_cfg.eval, **kw)
            row.update(check_eval_return=ev_c["eval_return"], check_eval_episode_length=ev_c["eval_episode_length"])
        rows.append(row)
        print(json.dumps({k: row[k] for k in ("condition", "seed", "eval_return", "eval_episode_length",
                                               "stored_eval_return") if k in row}
                         | ({"check_eval_return": row["check_eval_return"]} if args.check else {})), flush=True)

    by = {(r["condition"], r["seed"]): r for r in rows}
    seeds = sorted({s for (cnd, s) in by if cnd == "baseline" and ("sdo", s) in by})
    paired = None
    if len(seeds) >= 2:
        fam = compare_family({
            "return": ([by["baseline", s]["eval_return"] for s in seeds], [by["sdo", s]["eval_return"] for s in seeds]),
            "episode_length": ([by["baseline", s]["eval_episode_length"] for s in seeds],
                               [by["sdo", s]["eval_episode_length"] for s in seeds]),
        })
        paired = dict(fam.to_dict(), seeds=seeds)
    out = dict(stage=args.stage, code_version=cv, envs=args.envs, steps=args.steps, seed_offset=args.seed_offset,
               backend=args.backend or "each run's own",
               device=f"{jax.devices()[0].platform}:{getattr(jax.devices()[0], 'device_kind', '')}",
               jax=jax.__version__, wall_s=time.perf_counter() - t0, runs=rows, paired=paired,
               measured_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out, json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main()
