"""How far two executions of the same training updates part, run by run.

    python scripts/compare_executions.py --store /tmp/paper/runs \
        --other reports/paper_gpu/call20_metrics.jsonl.gz --out reports/paper_gpu/rerun_621_670.json

``--other`` holds metrics rows ``{"run": KEY, "step": N, ...}`` of an execution that started from the
same checkpoints as the store's runs (2026-12-23: call 20 trained `formal_live`'s updates 621-732 and its
checkpoints were lost; call 21 trained 621-670 again from the same update-620 checkpoints). For each
run, over the updates both hold past ``--from-update``: the first update whose logged numbers differ
(``train/sps`` aside), and the train mimic return of each execution (per update and as the mean of the
last ten shared updates), beside the run's own update-to-update spread. Reads only JSON; no JAX.
"""
from __future__ import annotations

import argparse
import gzip
import json
import statistics
import sys
from pathlib import Path

FIELD = "train/mimic_return"


def _rows(path: Path) -> list[dict]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        return [json.loads(line) for line in f if line.strip()]


def compare(store: Path, other: Path, from_update: int) -> dict:
    theirs: dict[str, dict[int, dict]] = {}
    for r in _rows(other):
        theirs.setdefault(r.pop("run"), {})[int(r["step"])] = r
    runs = {}
    for key, rows_b in sorted(theirs.items()):
        mfile = store / key / "metrics.jsonl"
        if not mfile.is_file():
            raise SystemExit(f"error: {mfile}: no such file (run {key} of {other} is not in the store)")
        ours = {int(r["step"]): r for r in _rows(mfile)}
        shared = sorted(s for s in rows_b if s in ours and s > from_update)
        if len(shared) < 10:
            raise SystemExit(f"error: run {key}: {len(shared)} updates past {from_update} in both (need 10)")
        strip = lambda r: {k: v for k, v in r.items() if k != "train/sps"}  # noqa: E731
        first = next((s for s in shared if strip(ours[s]) != strip(rows_b[s])), None)
        last10 = shared[-10:]
        a = [ours[s][FIELD] for s in last10]
        b = [rows_b[s][FIELD] for s in last10]
        runs[key] = {"updates": [shared[0], shared[-1]], "first_differing_update": first,
                     "mimic_return_last10_mean": {"store": statistics.fmean(a), "other": statistics.fmean(b)},
                     "mimic_return_last10_diff": statistics.fmean(a) - statistics.fmean(b),
                     "mimic_return_update_sd_within_run": statistics.stdev(a)}
    diffs = [r["mimic_return_last10_diff"] for r in runs.values()]
    return {"store": store.name, "other": other.name, "from_update": from_update, "field": FIELD,
            "runs": runs,
            "summary": {"n_runs": len(runs), "identical_runs": sum(r["first_differing_update"] is None for r in runs.values()),
                        "last10_diff_sd": statistics.stdev(diffs) if len(diffs) > 1 else None,
                        "last10_diff_mean_abs": statistics.fmean(abs(d) for d in diffs),
                        "update_sd_within_run_mean": statistics.fmean(r["mimic_return_update_sd_within_run"] for r in runs.values())}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, required=True, help="the run store (its runs/ folder)")
    ap.add_argument("--other", type=Path, required=True, help="the other execution's metrics rows (.jsonl or .jsonl.gz)")
    ap.add_argument("--from-update", type=int, default=620, help="compare updates after this one (the shared checkpoint)")
    ap.add_argument("--out", type=Path, help="write the JSON here (atomically) as well as printing its summary")
    a = ap.parse_args(argv)
    for p, what in ((a.store, "--store"), (a.other, "--other")):
        if not p.exists():
            print(f"error: {what} {p}: no such file or folder", file=sys.stderr)
            return 2
    try:
        res = compare(a.store, a.other, a.from_update)
    except SystemExit as e:
        print(e, file=sys.stderr)
        return 2
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {a.other}: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res["summary"]))
    if a.out:
        tmp = a.out.with_name(a.out.name + ".tmp")
        tmp.write_text(json.dumps(res, indent=1) + "\n")
        tmp.replace(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
