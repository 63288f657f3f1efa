"""Profile where PPO's time goes on the GPU: physics, the env around it, and a whole PPO update.

    python benchmarks/profile_env.py --dataset data/dataset.npz --out reports/bench/profile_gpu.jsonl \
        [--budget-s 400] [--only NAME ...]

Each configuration runs in its own subprocess (``XLA_FLAGS`` is read once per process), in the order
listed in ``CONFIGS``; every result is appended to the JSON-lines file as soon as it exists, so a call
that runs out of time still returns what it measured. A configuration that would not start before the
budget ends is recorded as skipped. Modes:

- ``physics``: ``substeps`` x ``mjx.step`` only, vmapped over ``batch`` envs, ``--k`` control steps in
  a ``lax.scan``;
- ``env``: the full ``ImitationEnv.step`` (physics + kinematics refresh + MimicReward + SDO reward +
  termination + reset selection) under the same conditions;
- ``sdo_terms``: only the SDO reward's part of ``ImitationEnv.step`` (``ImitationEnv.sdo_terms``: the prior
  lookup at the reference frame, Eqs. 14-20, the ungated switch and the agreement metric) on the
  states of ``batch`` reset envs, ``--k`` times in a ``lax.scan`` (each pass feeds its bonus back
  into qpos by 1e-7 so XLA cannot hoist it); with ``env`` at the same batch it bounds what the SDO
  terms cost inside a step (baseline and sdo runs execute the same program, so
  ``bench_ppo.py``'s ``sdo_overhead`` cannot show it);
- ``stages``: each part of ``mjx.step`` (``STAGES``, in the order MJX runs them) jitted alone, ``--k``
  applications on ``batch`` envs whose data come from one full step, and the whole ``mjx.step`` the
  same way: ns per env and call, each part's share of their sum, and the sum over the whole step;
- ``ppo``: ``n_runs`` vmapped PPO updates of the paper's per-run config (2048 envs x 200 steps,
  4 x 32 minibatches), one update timed after a compiled warm-up.

Rates are env steps (control steps, each ``substeps`` physics steps) per second, aggregate over the
batch; compile time is excluded (measured separately).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRITON = "--xla_gpu_triton_gemm_any=true"

# name: (mode, batch, solver_iterations, ls_iterations, xla_flags, extra)
CONFIGS = {
    "env_b20480_i4l4": ("env", 20480, 4, 4, "", {}),
    "env_b20480_i2l2": ("env", 20480, 2, 2, "", {}),
    "phys_b20480_i4l4": ("physics", 20480, 4, 4, "", {}),
    "ppo_n10_i4l4": ("ppo", 2048, 4, 4, "", {"n_runs": 10}),
    "peer_brax_humanoid": ("peer", 2048, 0, 0, "", {}),
    "env_b20480_i4l4_triton": ("env", 20480, 4, 4, TRITON, {}),
    "env_b20480_i1l2": ("env", 20480, 1, 2, "", {}),
    "env_b2048_i4l4": ("env", 2048, 4, 4, "", {}),
    "env_b40960_i4l4": ("env", 40960, 4, 4, "", {}),
    "ppo_n10_i2l2": ("ppo", 2048, 2, 2, "", {"n_runs": 10}),
    "sdo_terms_b20480": ("sdo_terms", 20480, 2, 2, "", {}),
    "phys_b20480_i2l2": ("physics", 20480, 2, 2, "", {}),
    # 2026-12-15: where inside mjx.step the time goes, then the knobs that keep the physics
    # (batch size, XLA flags) and one that changes it (the solver), each labelled in the row
    "stages_b20480_i2l2": ("stages", 20480, 2, 2, "", {}),
    "phys_b10240_i2l2": ("physics", 10240, 2, 2, "", {}),
    "phys_b40960_i2l2": ("physics", 40960, 2, 2, "", {}),
    "phys_b81920_i2l2": ("physics", 81920, 2, 2, "", {}),
    "phys_b20480_i2l2_triton": ("physics", 20480, 2, 2, TRITON, {}),
    "phys_b20480_i2l2_cg": ("physics", 20480, 2, 2, "", {"solver": "CG"}),
    # CG 4 / 4 is as close to a converged solve as Newton 2 / 2 (solver_accuracy_cpu.json)
    "phys_b20480_i4l4_cg": ("physics", 20480, 4, 4, "", {"solver": "CG"}),
}

# mjx.step's parts in the order it runs them (mujoco.mjx._src.forward.forward / fwd_position / euler);
# fwd_velocity, fwd_actuation and fwd_acceleration are each timed whole
STAGES = ("kinematics", "com_pos", "crb", "factor_m", "collision", "make_constraint", "transmission",
          "fwd_velocity", "fwd_actuation", "fwd_acceleration", "solve", "euler")


def _env(dataset: str, iters: int, ls: int, solver: str | None = None):
    from sdo.config import EnvConfig
    from sdo.control.env import ImitationEnv, reference_from_trajectory
    from sdo.data.dataset import MotionDataset

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_ppo import synthetic_prior  # noqa: PLC0415

    ds = MotionDataset.load(dataset)
    name = (ds.roles.get("formal") or tuple(ds.trajectories))[0]
    ref = reference_from_trajectory(ds.trajectories[name])
    # solver: a physics-changing knob (EnvConfig.solver); the row says so (``physics_changed``)
    cfg = EnvConfig(solver_iterations=iters, ls_iterations=ls, solver=solver)
    prior = synthetic_prior(ref, ds.layout.nq, ds.layout.nv)
    return ImitationEnv(cfg, ds.model_xml, ds.layout, [ref], [prior]), cfg


def worker(args) -> dict:
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from sdo.config import PPOConfig, SDOConfig
    from sdo.control.env import SDOParams

    mode, batch, iters, ls, flags, extra = CONFIGS[args.name]
    batch = max(1, batch // args.scale)
    if mode == "peer":  # Brax PPO on Brax's MJX humanoid (benchmarks/bench_ppo.py's peer), 2048 envs
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from bench_ppo import measure_peer  # noqa: PLC0415

        sps, reason, info = measure_peer(argparse.Namespace(peer_steps=args.peer_steps, peer_envs=2048,
                                                            peer_batch=1024))
        return dict(name=args.name, mode=mode, batch=2048, sps=sps, reason=reason, peer=info,
                    device=str(jax.devices()[0].device_kind))
    env, cfg = _env(args.dataset, iters, ls, extra.get("solver"))
    out = dict(name=args.name, mode=mode, batch=batch, solver_iterations=iters, ls_iterations=ls,
               xla_flags=flags, device=str(jax.devices()[0].device_kind), substeps=cfg.substeps,
               solver=int(env.mj_model.opt.solver),  # mjtSolver: 1 CG, 2 Newton
               physics_changed=sorted(k for k in ("solver",) if k in extra))
    if mode == "stages":
        out.update(_stages(env, batch, args.k, args.repeats))
        return out
    if mode in ("env", "physics", "sdo_terms"):
        keys = jax.random.split(jax.random.PRNGKey(0), batch)
        states = jax.jit(jax.vmap(env.reset))(keys)
        act = 0.3 * jax.random.normal(jax.random.PRNGKey(1), (batch, env.action_size))
        sdo = SDOParams.from_config(SDOConfig())
        K = args.k

        if mode == "env":
            def run(s):
                def body(s, _):
                    return jax.vmap(env.step, in_axes=(0, 0, None))(s, act, sdo), None
                return jax.lax.scan(body, s, None, length=K)[0]
            x0 = states
        elif mode == "sdo_terms":
            p = env.params
            ok = jnp.bool_(True)

            def terms(qpos, qvel, traj, t):  # ImitationEnv.step's SDO part, the frame the step lands on
                t1 = jnp.minimum(t + 1, p.ref_len[traj] - 1)
                bonus, _, agree = env.sdo_terms(p, qpos, qvel, traj, t1, ok, sdo)
                return bonus + 1e-9 * agree  # keeps the agreement metric live

            traj_b, t_b = states.info["traj"], states.info["t"]

            def run(x):
                def body(x, _):
                    qpos, qvel = x
                    b = jax.vmap(terms)(qpos, qvel, traj_b, t_b)
                    return (qpos + 1e-7 * b[:, None], qvel), None
                return jax.lax.scan(body, x, None, length=K)[0]
            x0 = (states.data.qpos, states.data.qvel)
        else:
            def run(d):
                def one(d):
                    d = d.replace(ctrl=jnp.zeros_like(d.ctrl) + 0.1)
                    def sub(d, _):
                        return mjx.step(env.model, d), None
                    return jax.lax.scan(sub, d, None, length=cfg.substeps)[0]
                def body(d, _):
                    return jax.vmap(one)(d), None
                return jax.lax.scan(body, d, None, length=K)[0]
            x0 = states.data
        t0 = time.perf_counter()
        f = jax.jit(run).lower(x0).compile()
        out["compile_s"] = time.perf_counter() - t0
        y = f(x0)
        jax.block_until_ready(y)
        walls = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            y = f(y)
            jax.block_until_ready(y)
            walls.append(time.perf_counter() - t0)
        out["sps"] = batch * K / min(walls)
        out["walls_s"] = walls
        if mode == "env":  # physics health under random actions: the last step's NaN / termination rate
            out["nan_rate"] = float(jnp.mean(y.metrics["nan"]))
            out["terminated_rate"] = float(jnp.mean(y.metrics["terminated"]))
            out["mimic_reward_mean"] = float(jnp.mean(y.metrics["mimic"]))
        out["k"] = K
    else:
        from sdo.control.ppo import make_train
        from sdo.control.train_loop import train_many

        n = int(extra.get("n_runs", 1))
        steps = 200 if args.scale == 1 else 8
        pc = PPOConfig(num_envs=batch, num_steps=steps, num_minibatches=32 if args.scale == 1 else 4,
                       checkpoint_every=1, total_timesteps=batch * steps * 2)
        trainer = make_train(pc, env)
        rngs = jnp.stack([jax.random.PRNGKey(i) for i in range(n)])
        sp = SDOParams.stack([SDOParams.from_config(SDOConfig())] * n)
        r1 = train_many(pc, env, rngs, sp, num_updates=1, trainer=trainer)
        t0 = time.perf_counter()
        r2 = train_many(pc, env, rngs, sp, num_updates=2, runner=r1.runner, trainer=trainer)
        out.update(sps=r2.sps, compile_s=r1.compile_s, wall_s=time.perf_counter() - t0, n_runs=n,
                   sps_per_run=r2.sps / n, failures=r2.failures)
    return out


def _stages(env, batch: int, K: int, repeats: int) -> dict:
    """Time each part of ``mjx.step`` alone: ``K`` applications in a ``lax.scan`` on ``batch`` envs whose
    data come from one full step (every field the part reads is set). Also the whole ``mjx.step``
    under the same conditions, so the parts' sum can be checked against it."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    m = env.model
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    d0 = jax.jit(jax.vmap(env.reset))(keys).data
    d0 = jax.jit(jax.vmap(lambda d: mjx.step(m, d.replace(ctrl=jnp.zeros_like(d.ctrl) + 0.1))))(d0)
    jax.block_until_ready(d0)
    fns = {name: getattr(mjx, name) for name in STAGES}
    fns["step"] = mjx.step
    rows, total = {}, 0.0
    for name, fn in fns.items():
        def run(d, fn=fn):
            return jax.lax.scan(lambda d, _: (jax.vmap(lambda x: fn(m, x))(d), None), d, None, length=K)[0]
        t0 = time.perf_counter()
        f = jax.jit(run).lower(d0).compile()
        c = time.perf_counter() - t0
        jax.block_until_ready(f(d0))
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(d0))
            walls.append(time.perf_counter() - t0)
        ns = 1e9 * min(walls) / (K * batch)  # per env and call
        rows[name] = dict(ns_per_env=ns, compile_s=c)
        if name != "step":
            total += ns
    for name in STAGES:
        rows[name]["share_of_parts"] = rows[name]["ns_per_env"] / total
    step_ns = rows["step"]["ns_per_env"]
    return dict(stages=rows, parts_sum_ns=total, step_ns=step_ns, parts_over_step=total / step_ns,
                sps=1e9 / (step_ns * env.cfg.substeps), k=K)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="data/dataset.npz")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "profile_gpu.jsonl")
    ap.add_argument("--budget-s", type=float, default=400.0)
    ap.add_argument("--per-config-s", type=float, default=150.0)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--k", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--peer-steps", type=int, default=5_000_000)
    ap.add_argument("--scale", type=int, default=1, help="divide every batch by this (CPU smoke test)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        args.name = args.worker
        print("RESULT " + json.dumps(worker(args)), flush=True)
        return
    names = args.only or list(CONFIGS)
    unknown = [n for n in names if n not in CONFIGS]
    if unknown:
        ap.error(f"--only: unknown configuration(s) {unknown}; known: {list(CONFIGS)}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    for name in names:
        left = args.budget_s - (time.perf_counter() - t_start)
        row: dict
        if left < 30:
            row = dict(name=name, skipped=f"budget ({args.budget_s:.0f} s) spent")
        else:
            env = dict(os.environ)
            flags = CONFIGS[name][4]
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flags).strip()
            cmd = [sys.executable, __file__, "--worker", name, "--dataset", args.dataset, "--k", str(args.k),
                   "--repeats", str(args.repeats), "--scale", str(args.scale), "--peer-steps", str(args.peer_steps)]
            t0 = time.perf_counter()
            try:
                p = subprocess.run(cmd, env=env, capture_output=True, text=True,
                                   timeout=min(args.per_config_s, left))
                lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
                row = json.loads(lines[-1][7:]) if lines else dict(
                    name=name, error=(p.stderr or p.stdout)[-600:], rc=p.returncode)
            except subprocess.TimeoutExpired:
                row = dict(name=name, error=f"timed out after {min(args.per_config_s, left):.0f} s")
            row["process_s"] = time.perf_counter() - t0
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps({k: row.get(k) for k in ("name", "sps", "compile_s", "process_s", "error", "skipped")}),
              flush=True)


if __name__ == "__main__":
    main()
