"""How much do fewer constraint-solver iterations change the physics? (before using them to go faster)

    python benchmarks/solver_accuracy.py --dataset data/dataset.npz [--envs 64] [--steps 30] \
        [--out reports/bench/solver_accuracy_cpu.json]

From the same ``--envs`` reference states (random reference-state initialisation, seed 0) and the same
random torque sequence (N(0, 0.3^2), clipped), the env is stepped ``--steps`` control steps (x 5
physics substeps) under each solver setting, and its joint positions are compared with a converged
solve (JAX backend, Newton, 50 iterations, 50 line-search steps); Newton settings, CG (the other
solver MJX has, cheaper per iteration) and, with ``--backends jax,warp`` on a GPU, MuJoCo Warp's Newton: RMS hinge-angle difference (rad) and root
position difference (m) after 1, 5, 10, 20 and ``--steps`` control steps, the fraction of envs whose state
went non-finite, and the env's own termination rate. Episode resets are switched off (the
comparison follows one trajectory per env). Divergence of a falling body grows with time whatever the
solver, so the 1- and 10-step numbers are the solver's error; the last one shows where it leads.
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

# (backend, solver, iterations, line-search iterations); the key of a JAX Newton setting is i{I}l{L},
# of JAX CG cg_i{I}l{L}, of a Warp setting warp_i{I}l{L} (warp_cg_... for CG). The reference is always
# JAX Newton 50 / 50.
SETTINGS = [("jax", "Newton", 50, 50), ("jax", "Newton", 4, 4), ("jax", "Newton", 2, 2), ("jax", "Newton", 1, 2),
            ("jax", "Newton", 1, 4), ("jax", "CG", 2, 2), ("jax", "CG", 4, 4),
            ("warp", "Newton", 50, 50), ("warp", "Newton", 4, 4), ("warp", "Newton", 2, 2)]


def _key(backend: str, solver: str, i: int, ls: int) -> str:
    k = f"i{i}l{ls}" if solver == "Newton" else f"{solver.lower()}_i{i}l{ls}"
    return k if backend == "jax" else f"{backend}_{k}"


def rollout(dataset: str, solver: str, iters: int, ls: int, n_envs: int, steps: int, seed: int,
            backend: str = "jax"):
    import jax
    import jax.numpy as jnp

    from sdo.config import EnvConfig, SDOConfig
    from sdo.control.env import ImitationEnv, SDOParams, reference_from_trajectory
    from sdo.data.dataset import MotionDataset

    ds = MotionDataset.load(dataset)
    name = (ds.roles.get("formal") or tuple(ds.trajectories))[0]
    ref = reference_from_trajectory(ds.trajectories[name])
    env = ImitationEnv(EnvConfig(solver_iterations=iters, ls_iterations=ls, episode_steps=10**6, solver=solver,
                                 backend=None if backend == "jax" else backend),
                       ds.model_xml, ds.layout, [ref], worlds=n_envs)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), n_envs))
    acts = jnp.clip(0.3 * jax.random.normal(jax.random.PRNGKey(seed + 1), (steps, n_envs, env.action_size)), -1, 1)
    sdo = SDOParams.from_config(SDOConfig())

    def body(s, a):
        nxt = jax.vmap(env.step, in_axes=(0, 0, None))(s, a, sdo)
        return nxt, (nxt.data.qpos, nxt.metrics["nan"], nxt.metrics["terminated"], nxt.done)

    f = jax.jit(lambda s: jax.lax.scan(body, s, acts))
    t0 = time.perf_counter()
    _, (qpos, nan, term, done) = f(states)
    jax.block_until_ready(qpos)
    alive = np.cumsum(np.asarray(done) > 0, axis=0) == 0  # (steps, envs): no reset up to and including t
    return np.asarray(qpos), alive, np.asarray(nan), np.asarray(term), time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default=str(ROOT / "data" / "dataset.npz"))
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backends", default="jax", help="comma-separated: jax, warp (Warp needs a CUDA GPU)")
    ap.add_argument("--only", nargs="*", default=None, help="setting keys to run (the reference i50l50 always runs)")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "solver_accuracy_cpu.json")
    args = ap.parse_args(argv)
    import jax

    backends = set(args.backends.split(","))
    chosen = [(b, sv, i, l) for b, sv, i, l in SETTINGS if b in backends
              and (args.only is None or _key(b, sv, i, l) in args.only or _key(b, sv, i, l) == "i50l50")]
    runs = {}
    for b, sv, i, l in chosen:
        runs[_key(b, sv, i, l)] = rollout(args.dataset, sv, i, l, args.envs, args.steps, args.seed, backend=b)
        print(f"ran {_key(b, sv, i, l)}", flush=True)
    ref_q, ref_alive = runs["i50l50"][0], runs["i50l50"][1]
    out = dict(dataset=args.dataset, envs=args.envs, steps=args.steps, seed=args.seed, reference="i50l50",
               device=str(jax.devices()[0]), jax=jax.__version__, python=platform.python_version(), settings={})
    horizons = sorted(h for h in {1, 5, 10, 20, args.steps} if h <= args.steps)
    for name, (q, alive, nan, term, wall) in runs.items():
        row = dict(wall_s_incl_compile=wall, nonfinite_env_fraction=float(np.mean(np.any(nan > 0, axis=0))),
                   terminated_step_fraction=float(np.mean(term)))
        for h in horizons:
            dq = q[h - 1] - ref_q[h - 1]
            ok = np.all(np.isfinite(dq), axis=-1) & alive[h - 1] & ref_alive[h - 1]
            row[f"envs_compared_at_{h}"] = int(ok.sum())
            row[f"hinge_rms_rad_at_{h}"] = float(np.sqrt(np.mean(dq[ok, 7:] ** 2))) if ok.any() else None
            row[f"root_pos_m_at_{h}"] = float(np.mean(np.linalg.norm(dq[ok, :3], axis=-1))) if ok.any() else None
        out["settings"][name] = row
        print(name, json.dumps(row), flush=True)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_ppo import write_json  # noqa: PLC0415

    write_json(args.out, out)


if __name__ == "__main__":
    main()
