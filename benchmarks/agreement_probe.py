"""How far from the prior's targets does a policy's state land? d_state and the agreement it earns.

    python benchmarks/agreement_probe.py --calibration STORE/runs/<calibration run> \
        [--checkpoint STORE/runs/<formal run> ...] [--policy STORE/runs/<finished formal run> ...]
        [--envs 32] [--steps 200] [--out FILE]

The SDO bonus is ``beta * c * exp(-d_state / tau_distance)`` (Eqs. 18-20). Its size in training
depends on how close the states a policy visits come to the prior's targets, in the units of the
calibration's scales. This probe rolls policies out in the formal env of a calibration run (MJX's
JAX backend at the env's solver settings, Eq. 23's SDO values unless ``--sdo`` says otherwise) and,
at every step a policy is still in its episode, splits d_state into Eq. 15's position term, Eq. 16's
velocity term and Eq. 17's rotation term (each with its weight). The policies:

- ``reference replay``: the state is the reference frame itself (no physics), the perfect tracker
  of the calibration's sanity table;
- ``zero torque`` and the ``PD tracker`` (``--gains``, benchmarks/pd_feasibility.py's controller),
  each also with PPO's Gaussian action noise (``--action-std``);
- each ``--checkpoint``: the policy of a control run's newest checkpoint (its actor and observation
  normaliser; the checkpoint may come from either backend), deterministic and sampled as in training;
- each ``--policy``: a finished control run's ``artifacts/policy.msgpack`` (the policy its evaluator
  scored, checked against the sha256 in its ``artifacts.json``; ``scripts/gpu_policy_vault.sh restore``
  puts kept policies back into a store), deterministic and sampled as in training.

For each it reports the median d_state and its parts, the mean agreement at each ``--tau`` and the
``tau_distance`` at which the median step would earn agreement 0.5 (``median d / ln 2``). It also
asks whether the agreement follows the task: the Spearman correlation of d_state with the step's
mimic reward, and per env the mimic return beside the gated agreement's sum (the bonus over beta). It checks
its own d_state against the env's: the agreement the env reports must equal ``exp(-d / tau)``.

``--scale-floor-qd F`` raises the calibration's velocity scales to at least F (in the env as well),
to see what a larger ``CalibrationConfig.scale_floor_qd`` would do to the agreement.

Writes ``reports/bench/agreement_probe.json`` (atomically) unless ``--out`` says otherwise.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _parts(reward, q, qd, q_hat, qd_hat, s_q, s_qd, pos_idx, quat_idx, w):
    """(w_pos d_pos, w_vel d_vel, w_rot d_rot) of Eq. 18, each from sdo.reward.state_distance."""
    return tuple(reward.state_distance(q, qd, q_hat, qd_hat, s_q, s_qd, pos_idx, quat_idx,
                                       tuple(w[i] if j == i else 0.0 for j in range(3))) for i in range(3))


def _policy_file(run_dir: Path) -> tuple[Path, bytes]:
    """(run_dir, the bytes of its artifacts/policy.msgpack), verified against its artifacts.json's sha256;
    a clear error and exit code 2 if anything is missing or does not match."""
    import hashlib  # noqa: PLC0415

    pol, man = run_dir / "artifacts" / "policy.msgpack", run_dir / "artifacts.json"
    for f in (run_dir / "config.json", man, pol):
        if not f.is_file():
            print(f"error: --policy: {f}: no such file", file=sys.stderr)
            raise SystemExit(2)
    try:
        want = json.loads(man.read_text())["policy.msgpack"]["sha256"]
    except (ValueError, KeyError, TypeError):
        print(f"error: --policy: {man}: no sha256 for policy.msgpack", file=sys.stderr)
        raise SystemExit(2)
    blob = pol.read_bytes()
    if hashlib.sha256(blob).hexdigest() != want:
        print(f"error: --policy: {pol}: sha256 is not the one {man} records", file=sys.stderr)
        raise SystemExit(2)
    return run_dir, blob


def summarize(name: str, d_pos, d_vel, d_rot, a_env, taus, tau_run, vel_dof=None, dof_names=None,
              top: int = 8, mimic=None, gate=None, env_id=None, n_envs=None) -> dict:
    """One policy's row. ``vel_dof`` (steps, nv): each velocity's squared normalised error, whose mean
    over the nv velocities is Eq. 16's d_vel; the ``top`` velocities with the largest share of it
    are listed by name.

    With ``mimic`` (each kept step's imitation reward), ``gate`` (its c, Eq. 19) and ``env_id`` (the
    env each step came from, of ``n_envs``), the row also says whether the agreement follows the task:
    the Spearman correlation of d_state with the mimic reward over the kept steps (negative: a state
    nearer the prior's target also imitates better; it is the same at every tau_distance, as the
    agreement is monotone in d), and, per env over the probe's window, the mimic return, the steps
    alive and the sum of c * a at each tau (the bonus return over beta)."""
    d = d_pos + d_vel + d_rot
    med = float(np.median(d))
    row = dict(policy=name, steps=int(d.size), median_d_state=med, mean_d_state=float(d.mean()),
               median_d_pos=float(np.median(d_pos)), median_d_vel=float(np.median(d_vel)),
               median_d_rot=float(np.median(d_rot)),
               share_of_d=dict(pos=float(d_pos.sum() / d.sum()), vel=float(d_vel.sum() / d.sum()),
                               rot=float(d_rot.sum() / d.sum())),
               mean_agreement={str(t): float(np.mean(np.exp(-d / t))) for t in taus},
               tau_for_median_agreement_half=med / math.log(2.0))
    if vel_dof is not None and vel_dof.size:
        share = vel_dof.sum(axis=0) / max(vel_dof.sum(), 1e-30)
        order = np.argsort(-share)[:top]
        names = dof_names or [str(i) for i in range(vel_dof.shape[1])]
        row["d_vel_share_by_velocity"] = {names[i]: float(share[i]) for i in order}
    if mimic is not None:
        from scipy import stats  # noqa: PLC0415

        rho = stats.spearmanr(d, mimic).statistic if d.size > 2 else float("nan")
        row["mean_mimic_reward"] = float(np.mean(mimic)) if mimic.size else float("nan")
        row["spearman_d_state_vs_mimic"] = float(rho)
        if gate is not None:
            row["mean_gate_c"] = float(np.mean(gate)) if gate.size else float("nan")
        if env_id is not None and n_envs:
            per = lambda x: np.bincount(env_id, weights=x, minlength=n_envs)  # noqa: E731
            row["per_env_mimic_return"] = float(per(mimic).mean())
            row["per_env_steps_alive"] = float(np.bincount(env_id, minlength=n_envs).mean())
            c = gate if gate is not None else np.ones_like(d)
            row["per_env_gated_agreement_return"] = {str(t): float(per(c * np.exp(-d / t)).mean())
                                                     for t in taus}
    if a_env is not None:
        mine = np.exp(-d / tau_run)
        row["env_agreement_mean"] = float(np.mean(a_env))
        row["max_abs_diff_to_env_agreement"] = float(np.max(np.abs(mine - a_env)))
    return row


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calibration", required=True, type=Path, help="a calibration run's folder in a run store")
    ap.add_argument("--checkpoint", nargs="*", default=[], type=Path, help="control runs' folders (newest checkpoint)")
    ap.add_argument("--policy", nargs="*", default=[], type=Path,
                    help="finished control runs' folders (their artifacts/policy.msgpack, sha256-checked)")
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gains", default="5:0.02", help="the PD tracker's kp:kd (pd_feasibility.py's)")
    ap.add_argument("--tau", default="0.5,1,2,4,8,16", help="tau_distance values for the mean agreement")
    ap.add_argument("--sdo", nargs="*", default=["tau_distance=0.5"], metavar="KEY=VALUE",
                    help="SDOConfig fields of the env (default: Eq. 23's values)")
    ap.add_argument("--action-std", type=float, default=0.2,
                    help="also run zero torque and the PD tracker with this Gaussian action noise (Table 4's 0.2)")
    ap.add_argument("--checkpoint-std", default="", metavar="STD[,STD]",
                    help="also sample each --checkpoint's policy with these action stds (besides its training std)")
    ap.add_argument("--episode-steps", type=int, default=1000, help="EnvConfig.episode_steps (the studies': 1000)")
    ap.add_argument("--scale-floor-qd", type=float, default=None, metavar="F",
                    help="raise the calibration's velocity scales s_qd (Eq. 16) to at least F rad/s, in the env "
                         "too: the agreement a calibration with CalibrationConfig.scale_floor_qd = F would give "
                         "(the scales enter only d_state; the prior's targets and energies do not use them)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    taus = [float(t) for t in a.tau.split(",")]
    try:
        extra_std = [float(x) for x in a.checkpoint_std.split(",") if x.strip()]
    except ValueError:
        print(f"error: --checkpoint-std: {a.checkpoint_std!r} is not a comma-separated list of numbers", file=sys.stderr)
        raise SystemExit(2)
    if any(not (math.isfinite(x) and x > 0) for x in extra_std):
        print(f"error: --checkpoint-std: {a.checkpoint_std!r}: every std must be a finite number > 0", file=sys.stderr)
        raise SystemExit(2)
    cal = a.calibration
    if a.scale_floor_qd is not None and not (math.isfinite(a.scale_floor_qd) and a.scale_floor_qd >= 0):
        print(f"error: --scale-floor-qd: {a.scale_floor_qd!r} is not a finite number >= 0", file=sys.stderr)
        raise SystemExit(2)
    if not (cal / "config.json").is_file():
        print(f"error: --calibration: {cal}/config.json: no such file", file=sys.stderr)
        raise SystemExit(2)
    policies = [_policy_file(r) for r in a.policy]  # each checked before any rollout

    import jax
    import jax.numpy as jnp

    from sdo import reward as R
    from sdo.config import EnvConfig, PPOConfig, SDOConfig
    from sdo.control.env import SDOParams
    from sdo.control.ppo import actor_mean, make_train, normalize_obs
    from sdo.data.dataset import MotionDataset
    from sdo.orchestrate.store import Checkpoints
    from sdo.stages import build_control_env

    inputs = json.loads((cal / "config.json").read_text())["inputs"]
    ds = MotionDataset.load(cal.parent / inputs["data"][0] / "artifacts" / "dataset.npz")
    sdo_cfg = SDOConfig(**{k: json.loads(v) for k, v in (x.split("=", 1) for x in a.sdo)})
    env_cfg = EnvConfig(episode_steps=a.episode_steps)

    class _Cfg:  # what build_control_env reads of a control run's config
        env, sdo = env_cfg, sdo_cfg

    env, refs = build_control_env(ds, _Cfg, "formal", cal / "artifacts", worlds=a.envs)
    if a.scale_floor_qd is not None:  # the env's own agreement (checked below) then uses the floored scales
        env.params = env.params._replace(s_qd=jnp.maximum(env.params.s_qd, a.scale_floor_qd))
    p = env.params
    w = (sdo_cfg.w_pos, sdo_cfg.w_vel, sdo_cfg.w_rot)
    sdo = SDOParams.from_config(sdo_cfg)
    import mujoco  # noqa: PLC0415

    mj = mujoco.MjModel.from_xml_string(ds.model_xml)
    dof_names = []
    for i in range(mj.nv):  # a free joint's six velocities are <name>_0 .. <name>_5
        j = int(mj.dof_jntid[i])
        n_j = int(np.sum(mj.dof_jntid == j))
        dof_names.append(mj.joint(j).name + (f"_{i - int(mj.jnt_dofadr[j])}" if n_j > 1 else ""))
    rows = []

    # the reference itself, every valid frame of every reference
    dp, dv, dr = [], [], []
    for k in range(len(refs)):
        L = int(p.ref_len[k])
        m = np.asarray(p.valid[k, :L])
        parts = _parts(R, p.ref_qpos[k, :L], p.ref_qvel[k, :L], p.prior_qpos[k, :L], p.prior_qvel[k, :L],
                       p.s_q, p.s_qd, env.pos_idx, env.quat_idx, w)
        for lst, x in zip((dp, dv, dr), parts):
            lst.append(np.asarray(x)[m])
    rows.append(summarize("reference replay", *(np.concatenate(x) for x in (dp, dv, dr)), None, taus,
                          sdo_cfg.tau_distance))

    def rollout(policy, noise_std=0.0):
        keys = jax.random.split(jax.random.PRNGKey(a.seed), a.envs)
        k_noise = jax.random.PRNGKey(a.seed + 1)

        @jax.jit
        def run(keys):
            s0 = jax.vmap(env.reset)(keys)

            def body(carry, i):
                s, alive = carry
                act = jax.vmap(policy)(s)
                # PPO's rollout samples around the mean action (Gaussian, std PPOConfig.action_std)
                act = act + noise_std * jax.random.normal(jax.random.fold_in(k_noise, i), act.shape)
                s = jax.vmap(lambda st, ac: env.step(st, ac, sdo))(s, act)
                traj, t = s.info["traj"], s.info["t"]
                parts = jax.vmap(lambda q, qd, tr, tt: jnp.stack(_parts(
                    R, q, qd, p.prior_qpos[tr, tt], p.prior_qvel[tr, tt], p.s_q, p.s_qd, env.pos_idx,
                    env.quat_idx, w)))(s.data.qpos, s.data.qvel, traj, t)
                e_vel = (s.data.qvel - p.prior_qvel[traj, t]) / (p.s_qd + R.EPS)
                # a step that ended its episode returns the reset state: its parts are not the landed state's
                keep = alive & (s.done < 0.5) & p.valid[traj, t]
                alive = alive & (s.done < 0.5)
                return (s, alive), (parts, s.metrics["a"], keep, w[1] * e_vel**2, s.metrics["mimic"],
                                    s.metrics["c"])

            _, out = jax.lax.scan(body, (s0, jnp.ones(a.envs, bool)), jnp.arange(a.steps))
            return out

        parts, a_env, keep, vel, mimic, gate = (np.asarray(x) for x in jax.block_until_ready(run(keys)))
        env_id = np.broadcast_to(np.arange(a.envs), keep.shape).reshape(-1)
        m = keep.reshape(-1)
        parts = parts.reshape(-1, 3)[m]
        return dict(d_pos=parts[:, 0], d_vel=parts[:, 1], d_rot=parts[:, 2], a_env=a_env.reshape(-1)[m],
                    vel_dof=vel.reshape(-1, vel.shape[-1])[m], mimic=mimic.reshape(-1)[m],
                    gate=gate.reshape(-1)[m], env_id=env_id[m], n_envs=a.envs)

    kp, kd = (float(x) for x in a.gains.split(":"))

    def zero(s):
        return jnp.zeros(env.action_size)

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from pd_feasibility import pd_action  # noqa: PLC0415  (the one PD tracker of both benchmarks)

    def pd(s):
        return pd_action(p, s, kp, kd)

    t0 = time.perf_counter()
    noise = a.action_std
    for name, pol in (("zero torque", zero), (f"PD tracker kp={kp:g} kd={kd:g}", pd)):
        for sd in (0.0, noise) if noise > 0 else (0.0,):
            label = name if sd == 0 else f"{name} + action noise {sd:g}"
            rows.append(summarize(label, **rollout(pol, sd), taus=taus, tau_run=sdo_cfg.tau_distance, dof_names=dof_names))
            print(f"{label}: median d_state {rows[-1]['median_d_state']:.3f}", flush=True)

    learned = []  # (run folder, update, actor, obs stats, PPOConfig) of every --checkpoint and --policy
    for run_dir in a.checkpoint:
        cfg = json.loads((run_dir / "config.json").read_text())["config"]
        ppo = PPOConfig(**cfg["ppo"])
        got = Checkpoints(run_dir / "checkpoints").latest()
        if got is None:
            print(f"error: --checkpoint: {run_dir}/checkpoints: no readable checkpoint", file=sys.stderr)
            raise SystemExit(2)
        step, blob = got
        from flax import serialization  # noqa: PLC0415

        d = serialization.msgpack_restore(blob)
        # the leaves before the env state (params, Adam state, normalisers) are numbered alike on both
        # backends: take the actor and the observation normaliser by their index in a fresh runner
        template = jax.eval_shape(lambda k: make_train(ppo, env).init(k), jax.random.PRNGKey(0))
        flat, _ = jax.tree_util.tree_flatten_with_path(template)
        idx = {jax.tree_util.keystr(path): i for i, (path, _) in enumerate(flat)}

        def leaf(prefix, n):
            ks = [k for k in idx if k.startswith(prefix)]
            if len(ks) != n:
                raise SystemExit(f"error: --checkpoint {run_dir}: {len(ks)} leaves under {prefix}, expected {n}")
            return [jnp.asarray(d[str(idx[k])]) for k in ks]

        actor_t = template.params["actor"]
        n_actor = len(jax.tree.leaves(actor_t))
        actor = jax.tree.unflatten(jax.tree.structure(actor_t), leaf(".params['actor']", n_actor))
        stats_t = template.obs_stats
        stats = jax.tree.unflatten(jax.tree.structure(stats_t), leaf(".obs_stats", 3))
        for x, t in zip(jax.tree.leaves(actor) + jax.tree.leaves(stats),
                        jax.tree.leaves(actor_t) + jax.tree.leaves(stats_t)):
            if x.shape != t.shape:
                raise SystemExit(f"error: --checkpoint {run_dir}: a leaf is {x.shape}, expected {t.shape}")

        learned.append((run_dir, step, actor, stats, ppo))

    from sdo.control.checkpoint import load_policy  # noqa: PLC0415

    for run_dir, blob in policies:
        cfg = json.loads((run_dir / "config.json").read_text())["config"]
        ppo = PPOConfig(**cfg["ppo"])
        try:
            actor, stats, settings = load_policy(blob, str(run_dir / "artifacts" / "policy.msgpack"))
        except ValueError as e:
            print(f"error: --policy: {e}", file=sys.stderr)
            raise SystemExit(2)
        if settings["hidden"] != list(ppo.hidden) or settings["activation"] != ppo.activation:
            print(f"error: --policy {run_dir}: the policy's network ({settings['hidden']}, "
                  f"{settings['activation']}) is not its run's config's", file=sys.stderr)
            raise SystemExit(2)
        # a finished run trained all its updates (PPO trains whole updates of num_envs * num_steps)
        learned.append((run_dir, ppo.total_timesteps // (ppo.num_envs * ppo.num_steps), actor, stats, ppo))

    for run_dir, step, actor, stats, ppo in learned:
        def policy(s, actor=actor, stats=stats, ppo=ppo):
            obs = normalize_obs(stats, s.obs) if ppo.normalize_obs else s.obs
            return actor_mean(ppo, actor, obs)

        meta = json.loads((run_dir / "config.json").read_text())
        base = f"{meta.get('condition', run_dir.name)} seed {meta.get('seed')} at update {step}"
        for sd in (0.0, ppo.action_std, *extra_std):
            label = base if sd == 0 else (f"{base}, sampled (std {sd:g}, as in training)" if sd == ppo.action_std
                                          else f"{base}, sampled (std {sd:g})")
            rows.append(summarize(label, **rollout(policy, sd), taus=taus, tau_run=sdo_cfg.tau_distance,
                                  dof_names=dof_names))
            rows[-1]["run"] = run_dir.name
            print(f"{label}: median d_state {rows[-1]['median_d_state']:.3f}", flush=True)

    dev = jax.devices()[0]
    out = dict(calibration=str(cal), scale_floor_qd=a.scale_floor_qd, references=refs, envs=a.envs, steps=a.steps, seed=a.seed,
               sdo=sdo_cfg.model_dump(), env=env_cfg.model_dump(), taus=taus, rows=rows,
               wall_s=round(time.perf_counter() - t0, 1), device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
               measured_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    from sdo.io import atomic_write  # noqa: PLC0415

    path = a.out or ROOT / "reports" / "bench" / "agreement_probe.json"
    atomic_write(path, json.dumps(out, indent=1))
    for r in rows:
        if "d_vel_share_by_velocity" in r:
            top = ", ".join(f"{k} {v:.0%}" for k, v in list(r["d_vel_share_by_velocity"].items())[:4])
            print(f"  {r['policy']}: d_vel from {top}")
        print(f"{r['policy']:<40s} median d {r['median_d_state']:9.3f} (pos {r['median_d_pos']:.3f}, "
              f"vel {r['median_d_vel']:.3f}, rot {r['median_d_rot']:.3f})  mean a@{taus[0]:g} "
              f"{r['mean_agreement'][str(taus[0])]:.2e}  tau for a=0.5 {r['tau_for_median_agreement_half']:.2f}")
        if "spearman_d_state_vs_mimic" in r:
            g = r["per_env_gated_agreement_return"]
            print(f"{'':<40s} mimic {r['mean_mimic_reward']:.3f} a step, rho(d, mimic) "
                  f"{r['spearman_d_state_vs_mimic']:+.2f}; per env: {r['per_env_steps_alive']:.0f} steps, "
                  f"mimic return {r['per_env_mimic_return']:.1f}, sum c*a " +
                  ", ".join(f"{g[str(t)]:.2g} at tau {t:g}" for t in taus))
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()
