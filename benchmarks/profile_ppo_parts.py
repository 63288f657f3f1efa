"""Where a PPO update's time goes beside the physics, on the GPU (issue 17: PPO >= 90 % of the physics rate).

    python benchmarks/profile_ppo_parts.py --dataset data/dataset.npz --backend warp --n-runs 10 \
        --out reports/bench/profile_ppo_parts.jsonl [--only NAME ...] [--budget-s 400]

One process, one env (``bench_ppo.build_setup``: the formal reference, a synthetic prior, Newton
``--solver-iterations`` / ``--ls-iterations``), ``--n-runs`` runs x ``--num-envs`` envs as the study
runs them. Each part below is compiled ahead of time, executed once untimed, then timed ``--repeats``
times (best kept); every row is appended to the JSON-lines file as soon as it exists. Rates are
aggregate env steps (control steps) per second, and ``us_per_1k_steps`` is the wall time per 1,000 of
them, so the parts of an update add up:

- ``physics_unroll``: ``substeps`` x ``mjx.step`` written out + the kinematics refresh, one flat vmap
  over all worlds, ``--k`` control steps in a scan (``bench_ppo.py``'s ``physics_sps``);
- ``physics_scan``: the same with the substeps in a ``lax.scan``, as ``ImitationEnv.step`` runs them;
- ``env`` / ``env_unroll``: the whole ``ImitationEnv.step`` (reward, SDO terms, termination, reset)
  with random actions, substeps scanned / written out (``ImitationEnv.unroll_substeps``);
- ``env_nested`` / ``env_nested_unroll``: the same env steps with the worlds as ``n_runs`` x
  ``num_envs`` under a nested vmap (runs outside, envs inside), the shape the rollout steps them in;
- ``rollout`` / ``rollout_unroll``: ``Trainer.rollout`` (policy + value MLPs, normalisers, env) of
  all runs (nested vmap), ``num_steps`` steps;
- ``learn`` (and ``learn_<precision>`` under ``jax.default_matmul_precision``): ``Trainer.learn`` (GAE,
  ``update_epochs`` x ``num_minibatches`` Adam steps) on one rollout's transitions; ``learn_bf16_arrays``
  the same with ``PPOConfig.compute_dtype = bfloat16`` (the MLPs' arrays, not a precision flag);
- ``shuffle``: the learn step's per-epoch permutation and gather of the observations alone;
- ``update`` / ``update_unroll``: ``Trainer.update`` (rollout + learn), what ``train_many`` runs;
  ``update_bf16_arrays`` with ``compute_dtype = bfloat16``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

PARTS = ("physics_unroll", "physics_scan", "env", "env_unroll", "env_nested", "env_nested_unroll", "rollout", "rollout_unroll", "learn",
         "learn_tensorfloat32", "learn_highest", "learn_bfloat16", "learn_bf16_arrays", "shuffle", "update", "update_unroll",
         "update_bf16_arrays")


def _append(path: Path | None, row: dict) -> None:
    print(json.dumps(row), flush=True)
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:  # one line per part: a call cut short keeps every finished row
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=str, default=None)
    ap.add_argument("--backend", choices=["jax", "warp"], default="warp")
    ap.add_argument("--graph-mode", default=None)
    ap.add_argument("--n-runs", type=int, default=10)
    ap.add_argument("--num-envs", type=int, default=2048)
    ap.add_argument("--num-steps", type=int, default=200)
    ap.add_argument("--num-minibatches", type=int, default=32)
    ap.add_argument("--solver-iterations", type=int, default=4)
    ap.add_argument("--ls-iterations", type=int, default=4)
    ap.add_argument("--k", type=int, default=20, help="control steps in the physics/env scans")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--budget-s", type=float, default=1e9, help="skip parts once this many seconds have passed")
    ap.add_argument("--only", nargs="*", default=None, choices=PARTS)
    ap.add_argument("--tiny", action="store_true", help="CPU smoke test on the tests' tiny sizes")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    if args.tiny:
        args.n_runs, args.num_envs, args.num_steps, args.num_minibatches, args.k, args.repeats = 2, 8, 8, 2, 2, 1

    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    import bench_ppo
    from sdo.config import PPOConfig, SDOConfig
    from sdo.control.env import SDOParams
    from sdo.control.ppo import make_train

    bargs = argparse.Namespace(dataset=args.dataset, episode_steps=1000, ref_frames=1200,
                               solver_iterations=args.solver_iterations, ls_iterations=args.ls_iterations,
                               solver=None, backend=args.backend, n_runs=args.n_runs, num_envs=args.num_envs,
                               graph_mode=args.graph_mode, tiny=False)
    env, env_cfg, source = bench_ppo.build_setup(bargs)
    hidden = [16, 16] if args.tiny else [512, 256]
    pc = PPOConfig(num_envs=args.num_envs, num_steps=args.num_steps, num_minibatches=args.num_minibatches,
                   hidden=hidden, checkpoint_every=1, total_timesteps=args.num_envs * args.num_steps)
    dev = jax.devices()[0]
    common = dict(backend=args.backend, n_runs=args.n_runs, num_envs=args.num_envs, num_steps=args.num_steps,
                  num_minibatches=args.num_minibatches, update_epochs=pc.update_epochs, hidden=hidden,
                  solver_iterations=args.solver_iterations, ls_iterations=args.ls_iterations,
                  device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", model=source,
                  graph_mode=args.graph_mode, jax=jax.__version__)
    worlds = args.n_runs * args.num_envs
    p = env.params
    sdo1 = SDOParams.from_config(SDOConfig())
    sdo = SDOParams.stack([sdo1] * args.n_runs)
    want = set(args.only or PARTS)

    def timed(name: str, fn, xs: tuple, steps: int, **extra) -> None:
        if name not in want:
            return
        if time.perf_counter() - t_start > args.budget_s:
            _append(args.out, dict(common, part=name, skipped=f"budget {args.budget_s} s spent"))
            return
        t0 = time.perf_counter()
        f = jax.jit(fn).lower(*xs).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(f(*xs))
        walls = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*xs))
            walls.append(time.perf_counter() - t0)
        best = min(walls)
        _append(args.out, dict(common, part=name, sps=steps / best, us_per_1k_steps=1e9 * best / steps,
                               wall_s=best, walls_s=walls, compile_s=compile_s, env_steps=steps, **extra))

    # ---- physics alone and the env, one flat vmap over every world
    keys = jax.random.split(jax.random.PRNGKey(0), worlds)
    st = jax.jit(jax.vmap(env.reset))(keys)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (args.k, worlds, env.action_size), minval=-1.0, maxval=1.0)

    def physics(unroll: bool):
        def one(d, a):
            d = d.replace(ctrl=a)
            if unroll:
                for _ in range(env_cfg.substeps):
                    d = mjx.step(env.model, d)
            else:
                d = jax.lax.scan(lambda d, _: (mjx.step(env.model, d), None), d, None, length=env_cfg.substeps)[0]
            return env.refresh(d)

        def run(d, acts):
            return jax.lax.scan(lambda d, a: (jax.vmap(one)(d, a), d.qpos[:, 2].sum()), d, acts)
        return run

    timed("physics_unroll", physics(True), (st.data, acts), worlds * args.k)
    timed("physics_scan", physics(False), (st.data, acts), worlds * args.k)

    def env_run(s, acts):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step, in_axes=(0, 0, None))(s, a, sdo1), s.reward.sum()), s, acts)

    def with_unroll(flag: bool, fn):
        def g(*xs):  # the flag is read while tracing, so each variant is its own program
            env.unroll_substeps = flag
            try:
                return fn(*xs)
            finally:
                env.unroll_substeps = False
        return g

    timed("env", with_unroll(False, env_run), (st, acts), worlds * args.k)
    timed("env_unroll", with_unroll(True, env_run), (st, acts), worlds * args.k)
    if want & {"env_nested", "env_nested_unroll"}:
        # reset under the nested vmap, as train_many does: reshaping the flat state fails on Warp,
        # whose mjx.Data holds leaves without a per-world axis (shape (0,), measured 2026-12-20)
        st_n = jax.jit(jax.vmap(jax.vmap(env.reset)))(keys.reshape((args.n_runs, args.num_envs) + keys.shape[1:]))
        acts_n = acts.reshape((args.k, args.n_runs, args.num_envs, env.action_size))
        step_n = jax.vmap(jax.vmap(env.step, in_axes=(0, 0, None)), in_axes=(0, 0, None))

        def env_nested(s, acts):
            return jax.lax.scan(lambda s, a: (step_n(s, a, sdo1), s.reward.sum()), s, acts)

        timed("env_nested", with_unroll(False, env_nested), (st_n, acts_n), worlds * args.k)
        timed("env_nested_unroll", with_unroll(True, env_nested), (st_n, acts_n), worlds * args.k)
        del st_n, acts_n
    del st, acts

    # ---- the PPO parts, nested vmap over runs as train_many runs them
    trainer = make_train(pc, env)
    rngs = jnp.stack([jax.random.PRNGKey(i) for i in range(args.n_runs)])
    runner = trainer.compiled_init(True)(rngs, p)
    per_update = worlds * args.num_steps
    roll = jax.vmap(trainer.rollout, in_axes=(0, 0, None))
    timed("rollout", with_unroll(False, roll), (runner, sdo, p), per_update)
    timed("rollout_unroll", with_unroll(True, roll), (runner, sdo, p), per_update)
    if want & {"learn", "learn_tensorfloat32", "learn_highest", "learn_bfloat16", "shuffle"}:
        carry, traj = jax.jit(roll)(runner, sdo, p)
        learn = jax.vmap(trainer.learn)
        timed("learn", learn, (runner, carry, traj), per_update, matmul_precision="default")
        for prec in ("tensorfloat32", "highest", "bfloat16"):
            if f"learn_{prec}" in want:
                with jax.default_matmul_precision(prec):
                    timed(f"learn_{prec}", learn, (runner, carry, traj), per_update, matmul_precision=prec)
        batch = args.num_envs * args.num_steps

        def shuffle(obs, rng):
            def epoch(c, k):
                perm = jax.random.permutation(k, batch)
                return c + obs.reshape(batch, -1)[perm][:: batch // args.num_minibatches].sum(), None
            return jax.lax.scan(epoch, jnp.float32(0), jax.random.split(rng, pc.update_epochs))[0]

        timed("shuffle", jax.vmap(shuffle), (traj.obs, rngs), per_update)
        if "learn_bf16_arrays" in want:  # PPOConfig.compute_dtype = bfloat16: the arrays, not a precision flag
            learn_b = jax.vmap(make_train(pc.model_copy(update={"compute_dtype": "bfloat16"}), env).learn)
            timed("learn_bf16_arrays", learn_b, (runner, carry, traj), per_update, compute_dtype="bfloat16")
        del carry, traj
    upd = jax.vmap(trainer.update, in_axes=(0, 0, None))
    timed("update", with_unroll(False, upd), (runner, sdo, p), per_update)
    timed("update_unroll", with_unroll(True, upd), (runner, sdo, p), per_update)
    if "update_bf16_arrays" in want:
        upd_b = jax.vmap(make_train(pc.model_copy(update={"compute_dtype": "bfloat16"}), env).update, in_axes=(0, 0, None))
        timed("update_bf16_arrays", upd_b, (runner, sdo, p), per_update, compute_dtype="bfloat16")


if __name__ == "__main__":
    main()
