"""Do two stages' runs of the same condition and seed, with the same run settings, agree?

    python scripts/crosscheck.py --store /tmp/st/runs --stages diagnostic formal \
        --out reports/formal_20m/crosscheck_diagnostic_formal.json

Why: ``experiments/gpu.yaml``'s diagnostic runs baseline and sdo with the formal stage's settings, so
its runs of seeds 0-2 repeat formal runs, but in another call, often on another machine and in
another vmapped group (a different batch of runs shares the program). Their run keys differ (the
stage is part of a run's identity), so this is a real repeat: bit-identical numbers say a run does not
depend on the machine or on its group-mates; differences show how large that dependence is next to
the effects the study measures.

A pair is two finished runs (``status.json`` done) of the two stages with equal ``condition``, ``seed``,
``code_version`` and ``config`` (env, PPO, SDO, evaluator settings); runs whose config differs are
listed as unmatched with the fields that differ. For each pair it reports the evaluation results
(``eval_*``, ``zero_action_*``) side by side, whether each is bit-identical, the first training update
at which the curves (``metrics.jsonl``) differ, and the largest relative difference of the training
return over all updates. The store is only read; the JSON is written atomically. Needs no JAX.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sdo.io import atomic_write  # noqa: E402

RESULT_KEYS = ("eval_return", "eval_episode_length", "eval_episodes", "zero_action_return",
               "zero_action_episode_length")
CURVE = "train/mimic_return"
TIMING = ("train/sps",)  # wall-clock rates: never expected to agree


def _fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        _fail(f"{path}: cannot read ({e})")
        raise


def _curves(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except ValueError as e:
                _fail(f"{path}:{i}: not JSON ({e})")
    return rows


def finished_runs(store: Path, stage: str) -> list[dict]:
    runs = []
    for d in sorted(p for p in store.iterdir() if p.is_dir()):
        cfg_p, st_p, res_p = d / "config.json", d / "status.json", d / "results.json"
        if not (cfg_p.exists() and st_p.exists() and res_p.exists()):
            continue
        cfg = _read_json(cfg_p)
        if cfg.get("stage") != stage or _read_json(st_p).get("status") != "done":
            continue
        runs.append(dict(key=d.name, cfg=cfg, results=_read_json(res_p), curves=_curves(d / "metrics.jsonl")))
    return runs


def _diff_fields(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff_fields(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out


def compare_pair(a: dict, b: dict) -> dict:
    res = {}
    for k in RESULT_KEYS:
        va, vb = a["results"].get(k), b["results"].get(k)
        if va is None or vb is None:
            continue
        res[k] = dict(a=va, b=vb, identical=va == vb, diff=vb - va)
    first_diff, max_rel, n = None, 0.0, min(len(a["curves"]), len(b["curves"]))
    for i in range(n):
        ra, rb = a["curves"][i], b["curves"][i]
        keys = (set(ra) | set(rb)) - set(TIMING)
        if first_diff is None and any(ra.get(k) != rb.get(k) for k in keys):
            first_diff = ra.get("step", i + 1)
        ya, yb = ra.get(CURVE), rb.get(CURVE)
        if isinstance(ya, (int, float)) and isinstance(yb, (int, float)) and math.isfinite(ya) and math.isfinite(yb):
            max_rel = max(max_rel, abs(yb - ya) / max(abs(ya), 1e-12))
    return dict(condition=a["cfg"]["condition"], seed=a["cfg"]["seed"], keys=[a["key"], b["key"]],
                devices=[a["results"].get("device"), b["results"].get("device")],
                group_sizes=[a["results"].get("group_size"), b["results"].get("group_size")],
                group_keys=[a["results"].get("group_keys"), b["results"].get("group_keys")],
                results=res, all_results_identical=all(v["identical"] for v in res.values()),
                updates_compared=n, updates_a=len(a["curves"]), updates_b=len(b["curves"]),
                first_differing_update=first_diff, max_rel_diff_train_mimic_return=max_rel)


def crosscheck(store: Path, stage_a: str, stage_b: str) -> dict:
    ra, rb = finished_runs(store, stage_a), finished_runs(store, stage_b)
    pairs, unmatched = [], []
    for a in sorted(ra, key=lambda r: (r["cfg"]["condition"], str(r["cfg"]["seed"]))):
        same = [b for b in rb if b["cfg"]["condition"] == a["cfg"]["condition"]
                and b["cfg"]["seed"] == a["cfg"]["seed"] and b["cfg"].get("code_version") == a["cfg"].get("code_version")]
        if not same:
            continue
        match = [b for b in same if b["cfg"].get("config") == a["cfg"].get("config")]
        if match:
            pairs.append(compare_pair(a, match[0]))
        else:
            unmatched.append(dict(condition=a["cfg"]["condition"], seed=a["cfg"]["seed"], key=a["key"],
                                  differing_fields=_diff_fields(a["cfg"].get("config", {}),
                                                                same[0]["cfg"].get("config", {}))))
    return dict(stages=[stage_a, stage_b], n_pairs=len(pairs),
                n_identical=sum(p["all_results_identical"] for p in pairs), pairs=pairs, unmatched=unmatched)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, required=True, help="a run store's runs/ folder")
    ap.add_argument("--stages", nargs=2, default=["diagnostic", "formal"], metavar=("A", "B"))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if not args.store.is_dir():
        _fail(f"--store: {args.store} is not a folder")
    out = crosscheck(args.store, *args.stages)
    if out["n_pairs"] == 0 and not out["unmatched"]:
        _fail(f"--stages: no finished runs of '{args.stages[0]}' and '{args.stages[1]}' share a condition and seed "
              f"in {args.store}")
    for p in out["pairs"]:
        r = p["results"].get("eval_return", {})
        print(f"{p['condition']:9s} seed {p['seed']}: eval_return {r.get('a')} vs {r.get('b')} "
              f"({'identical' if p['all_results_identical'] else 'differs'}); curves first differ at update "
              f"{p['first_differing_update']}, max rel diff {p['max_rel_diff_train_mimic_return']:.2e}")
    for u in out["unmatched"]:
        print(f"{u['condition']:9s} seed {u['seed']}: settings differ ({', '.join(u['differing_fields'])})")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(args.out, json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
