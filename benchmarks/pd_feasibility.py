"""Is the imitation task feasible with the env's torque limits? A hand-made PD tracker vs zero torque.

    python benchmarks/pd_feasibility.py --dataset data/dataset.npz            # formal reference (walk_turn)
    python benchmarks/pd_feasibility.py --dataset data/dataset.npz --envs 16 --steps 100   # quicker

PPO has to discover a controller from scratch; before reading a short training run's "no better than
zero torque" as a property of PPO or of SDO, check that a controller *exists* under the study's env:
same model, motors (``ctrl`` in [-1, 1] times the gear = the torque limit), solver settings, random
reference-state starts, termination rules and MimicReward. The tracker here is the simplest one:
``a = clip(kp * (q_ref[t+1] - q) - kd * qd, -1, 1)`` on the hinges (gains relative to each motor's
limit, so kp = 5 asks for the full torque at 0.2 rad of error), no feed-forward, no balance control of
the unactuated root. For each gain setting, from the same starts, we report the first episode's length
(capped at ``--steps``) and its MimicReward return, next to zero torque.

Writes ``reports/bench/pd_feasibility_<device>.json`` (atomically).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def pd_action(p, state, kp, kd):
    """The PD tracker's action for one env ``state`` of an env with params ``p``:
    ``clip(kp * (q_ref[t+1] - q) - kd * qd, -1, 1)`` on the hinges (also used by agreement_probe.py)."""
    import jax.numpy as jnp

    q, qd = state.data.qpos, state.data.qvel
    t1 = jnp.minimum(state.info["t"] + 1, p.ref_len[state.info["traj"]] - 1)
    return jnp.clip(kp * (p.ref_qpos[state.info["traj"], t1][7:] - q[7:]) - kd * qd[6:], -1.0, 1.0)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True, help="an exported MotionDataset file (sdo-data export)")
    ap.add_argument("--reference", default=None, help="trajectory to track (default: the formal role's first)")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=300, help="control steps simulated (100 Hz)")
    ap.add_argument("--gains", default="0:0,1:0.02,3:0.02,5:0.02,10:0.2", help="kp:kd pairs; 0:0 is zero torque")
    ap.add_argument("--solver-iterations", type=int, default=4)
    ap.add_argument("--ls-iterations", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", choices=["jax", "warp"], default="jax", help="EnvConfig.backend")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from bench_ppo import synthetic_prior, write_json  # noqa: PLC0415  (the prior is unused: beta = 0)

    from sdo.config import EnvConfig
    from sdo.control.env import ImitationEnv, SDOParams, reference_from_trajectory
    from sdo.data.dataset import MotionDataset

    ds = MotionDataset.load(args.dataset)
    name = args.reference or (ds.roles.get("formal") or tuple(ds.trajectories))[0]
    if name not in ds.trajectories:
        print(f"error: --reference: {name!r} is not in {args.dataset}", file=sys.stderr)
        return {}
    ref = reference_from_trajectory(ds.trajectories[name])
    cfg = EnvConfig(solver_iterations=args.solver_iterations, ls_iterations=args.ls_iterations,
                    backend=None if args.backend == "jax" else args.backend)
    env = ImitationEnv(cfg, ds.model_xml, ds.layout, [ref], [synthetic_prior(ref, ds.layout.nq, ds.layout.nv)],
                       worlds=max(args.envs, ref.qpos.shape[0]))
    p = env.params
    sdo = SDOParams.baseline()
    gains = [tuple(float(x) for x in g.split(":")) for g in args.gains.split(",")]

    def policy(state, kp, kd):
        return pd_action(p, state, kp, kd)

    @jax.jit
    def rollout(keys, kp, kd):
        s0 = jax.vmap(env.reset)(keys)

        def body(carry, _):
            s, alive, length, ret = carry
            a = jax.vmap(policy, in_axes=(0, None, None))(s, kp, kd)
            s = jax.vmap(lambda st, ac: env.step(st, ac, sdo))(s, a)
            ret = ret + jnp.where(alive, s.metrics["mimic"], 0.0)
            length = length + alive.astype(jnp.int32)
            alive = alive & (s.done < 0.5)
            return (s, alive, length, ret), None

        n = keys.shape[0]
        init = (s0, jnp.ones(n, bool), jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.float32))
        (_, alive, length, ret), _ = jax.lax.scan(body, init, None, length=args.steps)
        return length, ret, alive

    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.envs)
    rows = []
    t_compile = time.perf_counter()
    jax.block_until_ready(rollout(keys, 0.0, 0.0))
    compile_s = time.perf_counter() - t_compile
    for kp, kd in gains:
        t0 = time.perf_counter()
        length, ret, alive = jax.block_until_ready(rollout(keys, kp, kd))
        length, ret, alive = np.asarray(length), np.asarray(ret), np.asarray(alive)
        row = dict(kp=kp, kd=kd, policy="zero torque" if kp == kd == 0 else "PD tracker",
                   mean_length=float(length.mean()), median_length=float(np.median(length)),
                   min_length=int(length.min()), max_length=int(length.max()),
                   survived_all_steps=float(alive.mean()), mean_return=float(ret.mean()),
                   mean_reward_per_step=float(ret.sum() / max(length.sum(), 1)), wall_s=time.perf_counter() - t0)
        rows.append(row)
        print(f"kp={kp:5.1f} kd={kd:4.2f}  length mean {row['mean_length']:6.1f} (median {row['median_length']:.0f}, "
              f"{100 * row['survived_all_steps']:.0f}% reach {args.steps})  return {row['mean_return']:7.2f}  "
              f"per step {row['mean_reward_per_step']:.3f}", flush=True)
    # MimicReward of the reference itself, replayed kinematically (state = reference frame, the
    # backend's kinematics refresh, no physics): the reward pipeline's ceiling on this backend
    from sdo.control.mimic import mimic_reward  # noqa: PLC0415

    @jax.jit
    def replay(q, v):
        def one(qi, vi, t):
            d = env.refresh(env.data0.replace(qpos=qi, qvel=vi))
            r, _ = mimic_reward(cfg.mimic, env.sim_state(d), env.ref_state(p, jnp.int32(0), t), env.pos_idx,
                                env.quat_idx, jnp.zeros(env.action_size))
            return r
        return jax.vmap(one)(q, v, jnp.arange(q.shape[0]))

    L = int(p.ref_len[0])
    rr = np.asarray(replay(p.ref_qpos[0, :L], p.ref_qvel[0, :L]))
    replay_row = dict(frames=L, mean_reward=float(rr.mean()), min_reward=float(rr.min()))
    print(f"reference replayed kinematically: MimicReward per step mean {rr.mean():.4f}, min {rr.min():.4f}")
    dev = jax.devices()[0]
    out = dict(reference=name, backend=args.backend, replay_mimic=replay_row, dataset=str(args.dataset), envs=args.envs, steps=args.steps, seed=args.seed,
               solver_iterations=args.solver_iterations, ls_iterations=args.ls_iterations,
               episode_steps=cfg.episode_steps, height_tolerance=cfg.height_tolerance,
               orientation_tolerance=cfg.orientation_tolerance, compile_s=compile_s,
               device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", results=rows,
               measured_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    suffix = dev.platform if args.backend == "jax" else f"{dev.platform}_{args.backend}"
    path = args.out or ROOT / "reports" / "bench" / f"pd_feasibility_{suffix}.json"
    write_json(path, out)
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()
