"""PPO throughput: env-steps/s of baseline and SDO training with N vmapped runs, plus the Brax peer.

    python benchmarks/bench_ppo.py                       # the paper's per-run config: 2048 envs x 200 steps
    python benchmarks/bench_ppo.py --n-runs 10 --updates 3 --dataset data/dataset.npz
    python benchmarks/bench_ppo.py --tiny                # CPU smoke test (tiny sizes, not a measurement)
    python benchmarks/bench_ppo.py --backend warp --n-runs 10 --dataset data/dataset.npz   # MuJoCo Warp (GPU)

Writes ``reports/bench/ppo_throughput.json`` (atomically) with ``baseline_sps``, ``sdo_sps`` (aggregate
env steps/s over the N runs, execution only, compile excluded), ``peer_sps`` (Brax PPO on Brax's MJX
``humanoid`` at 2048 envs, measured in the same call; ``null`` with ``peer_reason`` when brax is not
installed or fails; Brax's own ``training/sps``, which excludes its evaluation rollouts, when it reports
one), ``backend`` (``EnvConfig.backend``), ``physics_sps`` (the physics alone in the same process:
``substeps`` x ``mjx.step`` + the kinematics refresh on ``n_runs x num_envs`` worlds, random torques,
one flat vmap), ``ppo_share_of_physics`` (``baseline_sps / physics_sps``), ``device``, ``n_runs`` and
``settings``.

The model is the corpus humanoid: from ``--dataset`` (an exported ``MotionDataset`` file; its formal
reference is tracked) or else built with ``sdo.data.humanoid.build_humanoid_xml`` (needs pybullet's
data) with a synthetic kinematic reference. The prior is synthetic but has the real shapes, so the
SDO reward path costs what it costs in the study. Baseline and SDO runs execute the *same* compiled
program (beta is a traced input; beta = 0 selects the MimicReward), so the SDO overhead measured
here is the cost of the bonus's arithmetic being live vs. selected away -- which is the same program.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from sdo.io import atomic_write

ROOT = Path(__file__).resolve().parents[1]


def write_json(path: Path, obj: dict) -> None:
    atomic_write(path, json.dumps(obj, indent=2, sort_keys=True))


def synthetic_reference(mj_model, T: int, site_names, rate_hz: float = 100.0):
    """A standing humanoid swaying its hinges (kinematic, feet near the floor), for throughput only."""
    import mujoco

    from sdo.control.env import kinematic_reference

    d = mujoco.MjData(mj_model)
    q0 = mj_model.qpos0.copy()
    d.qpos[:] = q0
    mujoco.mj_kinematics(mj_model, d)
    lowest = min(float(d.site_xpos[i, 2]) for i in range(mj_model.nsite) if "foot" in mj_model.site(i).name) \
        if any("foot" in mj_model.site(i).name for i in range(mj_model.nsite)) else float(np.min(d.xpos[1:, 2]))
    q0[2] += 0.05 - lowest
    t = np.arange(T) / rate_hz
    q = np.repeat(q0[None], T, 0)
    n_h = mj_model.nq - 7
    for j in range(n_h):
        lo, hi = mj_model.jnt_range[1 + j] if mj_model.jnt_limited[1 + j] else (-0.3, 0.3)
        amp = 0.1 * min(1.0, (hi - lo) / 2)
        q[:, 7 + j] = np.clip(q0[7 + j] + amp * np.sin(2 * np.pi * 0.8 * t + j), lo, hi)
    q[:, 0] = 0.3 * t  # slow forward drift
    return kinematic_reference(mj_model, q, 1.0 / rate_hz, site_names)


def synthetic_prior(ref, nq: int, nv: int):
    from sdo.prior.types import Prior

    T = ref.qpos.shape[0]
    tq = np.concatenate([ref.qpos[1:], ref.qpos[-1:]])
    tv = np.concatenate([ref.qvel[1:], ref.qvel[-1:]])
    ph = np.arange(T) / 50.0
    return Prior(tq, tv, 0.5 + 0.5 * np.sin(ph), 0.3 + 0.3 * np.cos(ph), np.ones(T, bool),
                       np.full(nq, 0.2), np.full(nv, 1.0))


def build_setup(args):
    import mujoco

    from sdo.config import EnvConfig, MimicConfig
    from sdo.control.env import ImitationEnv, reference_from_trajectory

    if args.tiny:
        sys.path.insert(0, str(ROOT / "tests"))
        from control_fixtures import SITES, TINY_XML, tiny_layout, tiny_qpos  # noqa: PLC0415

        from sdo.control.env import kinematic_reference

        xml, layout = TINY_XML, tiny_layout()
        ref = kinematic_reference(mujoco.MjModel.from_xml_string(xml), tiny_qpos(300), 0.01, SITES)
        cfg = EnvConfig(episode_steps=args.episode_steps,
                        mimic=MimicConfig(sites=["upper_body", "right_foot", "left_foot", "head"]))
        source = "tests/control_fixtures.py tiny walker"
    elif args.dataset:
        from sdo.data.dataset import MotionDataset

        ds = MotionDataset.load(args.dataset)
        name = (ds.roles.get("formal") or tuple(ds.trajectories))[0]
        xml, layout = ds.model_xml, ds.layout
        ref = reference_from_trajectory(ds.trajectories[name])
        cfg = EnvConfig(episode_steps=args.episode_steps)
        source = f"{args.dataset}:{name}"
    else:
        from sdo.data.humanoid import build_humanoid_xml, layout_from_model

        xml = build_humanoid_xml()
        m = mujoco.MjModel.from_xml_string(xml)
        layout = layout_from_model(m)
        ref = synthetic_reference(m, args.ref_frames, layout.site_names)
        cfg = EnvConfig(episode_steps=args.episode_steps)
        source = "build_humanoid_xml + synthetic reference"
    cfg = cfg.model_copy(update=dict(solver_iterations=args.solver_iterations, ls_iterations=args.ls_iterations,
                                     solver=args.solver, backend=None if args.backend == "jax" else args.backend))
    prior = synthetic_prior(ref, layout.nq, layout.nv)
    env = ImitationEnv(cfg, xml, layout, [ref], [prior], worlds=args.n_runs * args.num_envs,
                       graph_mode=args.graph_mode)
    return env, cfg, source


def measure_ours(args) -> dict:
    import jax
    import jax.numpy as jnp

    from sdo.config import PPOConfig, SDOConfig
    from sdo.control.env import SDOParams
    from sdo.control.ppo import make_train
    from sdo.control.train_loop import train_many

    env, env_cfg, source = build_setup(args)
    env.unroll_substeps = bool(getattr(args, "unroll_substeps", False))  # read when the program is traced
    hidden = [16, 16] if args.tiny else [512, 256]
    pc = PPOConfig(num_envs=args.num_envs, num_steps=args.num_steps, num_minibatches=args.num_minibatches,
                   hidden=hidden, checkpoint_every=args.updates, total_timesteps=args.num_envs * args.num_steps * args.updates,
                   compute_dtype=getattr(args, "compute_dtype", None))
    trainer = make_train(pc, env)
    rngs = jnp.stack([jax.random.PRNGKey(i) for i in range(args.n_runs)])
    out = {}
    conds = (("baseline", SDOParams.baseline()), ("sdo", SDOParams.from_config(SDOConfig())))
    # one untimed warm-up execution (first-run allocations), then the conditions alternate `repeats`
    # times; each condition reports its best execution rate (compile excluded: ahead-of-time)
    warm = train_many(pc, env, rngs, SDOParams.stack([conds[0][1]] * args.n_runs), num_updates=args.updates,
                      trainer=trainer)
    for rep in range(args.repeats):
        for name, sp in conds:
            sdo = SDOParams.stack([sp] * args.n_runs)
            t0 = time.perf_counter()
            res = train_many(pc, env, rngs, sdo, num_updates=args.updates, trainer=trainer)
            wall = time.perf_counter() - t0
            prev = out.get(name)
            row = dict(sps=res.sps, compile_s=warm.compile_s, wall_s=wall, failures=res.failures,
                       all_sps=(prev["all_sps"] if prev else []) + [res.sps],
                       final_mimic_reward=[r[-1]["train/mimic_reward"] for r in res.metrics])
            row["sps"] = max(row["all_sps"])
            out[name] = row
    settings = dict(num_envs=pc.num_envs, num_steps=pc.num_steps, num_minibatches=pc.num_minibatches,
                    update_epochs=pc.update_epochs, hidden=hidden, updates_timed=args.updates,
                    episode_steps=env_cfg.episode_steps, physics_dt=env_cfg.physics_dt, substeps=env_cfg.substeps,
                    solver_iterations=env_cfg.solver_iterations, ls_iterations=env_cfg.ls_iterations,
                    solver=env_cfg.solver or "model's (Newton)",
                    model=source, nq=env.layout.nq, nv=env.layout.nv, nu=env.action_size,
                    ncon_pairs=int(env.mj_model.npair), ngeom=int(env.mj_model.ngeom),
                    unroll_substeps=env.unroll_substeps, matmul_precision=getattr(args, "matmul_precision", None),
                    compute_dtype=pc.compute_dtype)
    return dict(out=out, settings=settings, env=env, buffers=env.buffers)


def measure_physics(env, worlds: int, k: int = 20, repeats: int = 3) -> dict:
    """The physics alone, as the env runs it: ``substeps`` x ``mjx.step`` (and, like the env step, the
    kinematics refresh) on ``worlds`` reference starts with random torques in [-1, 1], ``k`` control
    steps in a ``lax.scan``, one flat ``vmap``; control steps/s, compile excluded (best of ``repeats``)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), worlds))
    acts = jax.random.uniform(jax.random.PRNGKey(1), (k, worlds, env.action_size), minval=-1.0, maxval=1.0)

    def one(d, a):
        d = d.replace(ctrl=a)
        for _ in range(env.cfg.substeps):
            d = mjx.step(env.model, d)
        return env.refresh(d)

    def run(d, acts):
        def body(d, a):
            d = jax.vmap(one)(d, a)
            return d, d.qpos[:, 2].sum()
        return jax.lax.scan(body, d, acts)

    t0 = time.perf_counter()
    f = jax.jit(run).lower(st.data, acts).compile()
    compile_s = time.perf_counter() - t0
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(st.data, acts))
        best = max(best, worlds * k / (time.perf_counter() - t0))
    return dict(physics_sps=best, physics_worlds=worlds, physics_k=k, physics_compile_s=compile_s)


def measure_peer(args) -> tuple[float | None, str | None, dict]:
    """Brax PPO on Brax's MJX humanoid; returns (sps, reason-if-none, details)."""
    try:
        import jax
        import jax.numpy as jnp

        if not hasattr(jax, "device_put_replicated"):  # removed in jax 0.10; brax 0.14.2 still calls it
            def _replicated(x, devices):
                return jax.tree.map(lambda a: jax.device_put(jnp.stack([a] * len(devices))), x)
            jax.device_put_replicated = _replicated  # type: ignore[attr-defined]
        from brax import envs  # noqa: PLC0415
        from brax.training.agents.ppo import train as brax_ppo  # noqa: PLC0415
    except Exception as e:  # ImportError when brax is absent
        return None, f"brax unavailable: {type(e).__name__}: {e}", {}
    try:
        env = envs.get_environment("humanoid", backend="mjx")
        times, steps, brax_sps = [], [], []

        def progress(num_steps, metrics):
            times.append(time.perf_counter())
            steps.append(num_steps)
            if "training/sps" in metrics:
                brax_sps.append(float(metrics["training/sps"]))

        # Brax's own humanoid PPO settings (its training examples): unroll 10, 32 minibatches x 8
        # updates, 2048 envs, batch 1024
        kw = dict(num_timesteps=args.peer_steps, num_evals=args.peer_evals, reward_scaling=0.1, episode_length=1000,
                  normalize_observations=True, action_repeat=1, unroll_length=10, num_minibatches=32,
                  num_updates_per_batch=8, discounting=0.97, learning_rate=3e-4, entropy_cost=1e-3,
                  num_envs=args.peer_envs, batch_size=args.peer_batch, seed=0)
        t0 = time.perf_counter()
        brax_ppo.train(environment=env, progress_fn=progress, **kw)
        total = time.perf_counter() - t0
        if len(times) < 3:
            return None, f"peer ran but reported {len(times)} progress points", dict(wall_s=total)
        wall_sps = (steps[-1] - steps[1]) / (times[-1] - times[1])  # after the first (compiling) interval
        info = dict(wall_s=total, settings=kw, first_interval_s=times[1] - times[0], steps=steps,
                    training_sps_reports=brax_sps, wall_sps_incl_eval=float(wall_sps))
        if brax_sps:
            # Brax's `training/sps`: its training steps over its training time (its evaluation rollouts
            # excluded); the last report, after compilation
            return float(brax_sps[-1]), None, dict(info, measure="brax training/sps (last report)")
        return float(wall_sps), None, dict(info, measure="wall clock between progress reports (eval included)")
    except Exception as e:
        return None, f"brax peer failed: {type(e).__name__}: {str(e)[:300]}", {}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, default=2048)
    ap.add_argument("--num-steps", type=int, default=200)
    ap.add_argument("--num-minibatches", type=int, default=32)
    ap.add_argument("--n-runs", type=int, default=1)
    ap.add_argument("--updates", type=int, default=3, help="updates timed (one chunk, compiled ahead of time)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--episode-steps", type=int, default=1000)
    ap.add_argument("--ref-frames", type=int, default=1200)
    ap.add_argument("--solver-iterations", type=int, default=4)
    ap.add_argument("--ls-iterations", type=int, default=4)
    ap.add_argument("--solver", choices=["Newton", "CG"], default=None, help="EnvConfig.solver (default: the model's)")
    ap.add_argument("--backend", choices=["jax", "warp"], default="jax", help="EnvConfig.backend")
    ap.add_argument("--graph-mode", default=None, help="Warp's CUDA graph mode (WARP, WARP_STAGED, WARP_STAGED_EX, NONE)")
    ap.add_argument("--no-physics", action="store_true", help="skip the physics-alone measurement")
    ap.add_argument("--unroll-substeps", action="store_true",
                    help="the env's physics substeps written out instead of a lax.scan (ImitationEnv.unroll_substeps)")
    ap.add_argument("--matmul-precision", default=None, choices=["default", "tensorfloat32", "float32", "bfloat16", "highest"],
                    help="jax.default_matmul_precision for the PPO program (default: JAX's own)")
    ap.add_argument("--compute-dtype", default=None, choices=["float32", "bfloat16"],
                    help="PPOConfig.compute_dtype: the MLPs' arrays in bfloat16 (default: float32)")
    ap.add_argument("--peer-evals", type=int, default=5)
    ap.add_argument("--dataset", type=str, default=None)
    ap.add_argument("--tiny", action="store_true", help="CPU smoke test on the tests' tiny model")
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--physics-k", type=int, default=20, help="control steps timed in the physics-alone scan")
    ap.add_argument("--peer-steps", type=int, default=10_000_000)
    ap.add_argument("--peer-envs", type=int, default=2048, help="the peer's envs (2048 as in Brax's humanoid config)")
    ap.add_argument("--peer-batch", type=int, default=1024, help="the peer's minibatch size")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "ppo_throughput.json")
    args = ap.parse_args(argv)
    if args.tiny and args.num_envs == 2048:
        args.num_envs, args.num_steps, args.num_minibatches, args.updates = 8, 16, 4, 2
    if (args.num_envs * args.num_steps) % args.num_minibatches:
        ap.error("--num-envs x --num-steps must be divisible by --num-minibatches")

    import jax

    dev = jax.devices()[0]
    if args.matmul_precision:
        with jax.default_matmul_precision(args.matmul_precision):
            ours = measure_ours(args)
    else:
        ours = measure_ours(args)
    b, s = ours["out"]["baseline"], ours["out"]["sdo"]
    result = dict(
        baseline_sps=b["sps"], sdo_sps=s["sps"],
        baseline_sps_per_run=b["sps"] / args.n_runs, sdo_sps_per_run=s["sps"] / args.n_runs,
        sdo_overhead=(b["sps"] / s["sps"] - 1.0) if s["sps"] else None,
        peer_sps=None, peer_reason="not measured yet (the peer runs after ours)", peer={},
        device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", n_runs=args.n_runs,
        backend=args.backend, physics_sps=None, ppo_share_of_physics=None,
        settings=dict(ours["settings"], tiny=args.tiny, backend=args.backend, graph_mode=args.graph_mode,
                      warp_buffers=ours.get("buffers")), details=ours["out"],
        versions=dict(jax=jax.__version__, python=platform.python_version()),
        measured_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )
    write_json(args.out, result)  # ours first: a call that ends during the peer keeps it
    print(json.dumps({k: result[k] for k in ("backend", "baseline_sps", "sdo_sps", "device", "n_runs")}), flush=True)
    if not args.no_physics:
        phys = measure_physics(ours["env"], args.n_runs * args.num_envs, k=args.physics_k)
        result.update(phys, ppo_share_of_physics=b["sps"] / phys["physics_sps"])
        write_json(args.out, result)
        print(json.dumps({k: result[k] for k in ("backend", "physics_sps", "ppo_share_of_physics")}), flush=True)
    if args.no_peer:
        peer, reason, peer_info = None, "skipped (--no-peer)", {}
    else:
        peer, reason, peer_info = measure_peer(args)
    result.update(peer_sps=peer, peer_reason=reason, peer=peer_info)
    write_json(args.out, result)
    print(json.dumps({k: result[k] for k in ("backend", "baseline_sps", "sdo_sps", "physics_sps", "peer_sps",
                                             "device", "n_runs")}, indent=1))
    return result


if __name__ == "__main__":
    main()
