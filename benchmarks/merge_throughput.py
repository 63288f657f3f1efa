"""Merge one GPU machine's bench files (scripts/gpu_warp_call.sh) into reports/bench/ppo_throughput.json.

    python benchmarks/merge_throughput.py DIR [--out reports/bench/ppo_throughput.json]

DIR holds ``ppo_warp_i4l4_n10.json`` (the headline: ours on Warp at Newton 4 / 4, 10 runs x 2048 envs),
and, when they were measured, ``ppo_warp_i4l4_n20.json``, ``ppo_jax_i2l2_n10.json`` (the JAX backend
at the former study setting, rerun on the same machine), ``ppo_peer.json`` (Brax's PPO on its MJX
humanoid, its own ``training/sps``) and ``profile_sdo_terms.jsonl`` (the SDO reward's arithmetic
alone). The top-level keys are the Warp 10-run numbers (``baseline_sps``, ``sdo_sps``, ``backend``,
``physics_sps``, ``ppo_share_of_physics``, ``peer_sps``), then the goals of the Warp backend checked
against them, and every source file's content under ``parts``. Nothing is computed that the files
do not hold, except the ratios named ``*_share`` / ``*_ratio``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def _load(p: Path):
    if not p.exists():
        return None
    if p.suffix == ".jsonl":
        rows = [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
        return rows[-1] if rows else None
    return json.loads(p.read_text())


def merge(d: Path) -> dict:
    w10 = _load(d / "ppo_warp_i4l4_n10.json")
    if w10 is None:
        raise SystemExit(f"error: {d}/ppo_warp_i4l4_n10.json: missing (the headline measurement)")
    parts = {k: _load(d / f) for k, f in (("warp_i4l4_n10", "ppo_warp_i4l4_n10.json"),
                                          ("warp_i4l4_n20", "ppo_warp_i4l4_n20.json"),
                                          ("jax_i2l2_n10", "ppo_jax_i2l2_n10.json"),
                                          ("peer", "ppo_peer.json"),
                                          ("sdo_terms", "profile_sdo_terms.jsonl"))}
    peer = parts["peer"] or {}
    jax = parts["jax_i2l2_n10"] or {}
    sdo = parts["sdo_terms"] or {}
    out = {k: w10.get(k) for k in ("baseline_sps", "sdo_sps", "baseline_sps_per_run", "sdo_sps_per_run",
                                   "backend", "physics_sps", "ppo_share_of_physics", "device", "n_runs",
                                   "settings", "versions", "measured_at")}
    out.update(peer_sps=peer.get("peer_sps"), peer_reason=peer.get("peer_reason"), peer=peer.get("peer"),
               peer_device=peer.get("device"),
               jax_baseline_sps=jax.get("baseline_sps"), jax_physics_sps=jax.get("physics_sps"),
               jax_settings=jax.get("settings"))
    if jax.get("baseline_sps"):
        out["warp_over_jax_ratio"] = w10["baseline_sps"] / jax["baseline_sps"]
    if sdo.get("sps"):
        # time of the SDO terms per env step over the time of a whole PPO env step, both on 20,480
        # envs: (1 / sdo_terms_sps) / (1 / baseline_sps)
        out["sdo_terms_share"] = w10["baseline_sps"] / sdo["sps"]
    share = out.get("ppo_share_of_physics")
    out["goals"] = dict(
        ppo_1m_sps_10_runs_4_4=bool(w10["baseline_sps"] >= 1_000_000),
        ppo_share_of_physics_ge_0_9=None if share is None else bool(share >= 0.9),
        sdo_terms_le_3pct=None if out.get("sdo_terms_share") is None else bool(out["sdo_terms_share"] <= 0.03),
    )
    out["parts"] = parts
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path)
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "ppo_throughput.json")
    args = ap.parse_args(argv)
    from bench_ppo import write_json  # noqa: PLC0415

    out = merge(args.dir)
    write_json(args.out, out)
    print(json.dumps({k: out[k] for k in ("backend", "baseline_sps", "sdo_sps", "physics_sps", "ppo_share_of_physics",
                                          "jax_baseline_sps", "peer_sps", "goals")}, indent=1))


if __name__ == "__main__":
    main()
