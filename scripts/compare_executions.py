"""How far two executions of the same training updates part, run by run.

    python scripts/compare_executions.py --store /tmp/paper/runs \
        --other reports/paper_gpu/call20_metrics.jsonl.gz --out reports/paper_gpu/rerun_621_670.json

``--other`` holds metrics rows ``{"run": KEY, "step": N, ...}`` of an execution that started from the
same checkpoints as the store's runs (2026-12-23: call 20 trained `formal_live`'s updates 621-732 and its
checkpoints were lost; call 21 trained 621-670 again from the same update-620 checkpoints). For each
run, over the updates both hold past ``--from-update``: the first update whose logged numbers differ
(``train/sps`` aside), and the train mimic return of each execution (per update and as the mean of the
last ten shared updates), beside the run's own update-to-update spread. Reads only JSON; no JAX.

``--other`` may also be another run store (its ``runs/`` folder, or a ``.tar.gz`` of one, as
``reports/paper_gpu/call01_store.tar.gz``): its runs are matched to the store's by key. With
``--pair STAGE=OTHER``, runs of stage STAGE in the store are matched instead to runs of stage OTHER in
the other store (which may be the store itself) with the same condition and seed (``--condition``
keeps only those conditions): two stages whose configurations differ only where a condition never
reads them (`formal`'s and `formal_live`'s baselines: τ_distance alone) run the same computation.
``--upto-update N`` compares the updates up to N only (both executions at the same point).
``--as-condition C`` matches each run to the other stage's run of condition C instead (the same
seed): with ``--pair formal=formal --condition sdo --as-condition baseline`` a stage's own paired
differences (sdo - baseline, both arms of a seed in one program) read as the gap between two
executions, beside the gap between two executions of one configuration.

    python scripts/compare_executions.py --store /tmp/paper/runs --other /tmp/paper/runs \
        --pair formal=formal_live --condition baseline --from-update 0 --upto-update 270
"""
from __future__ import annotations

import argparse
import gzip
import json
import statistics
import sys
import tarfile
import tempfile
from pathlib import Path

FIELD = "train/mimic_return"


def _rows(path: Path) -> list[dict]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        return [json.loads(line) for line in f if line.strip()]


def _identity(store: Path) -> dict[str, tuple[str, str, int]]:
    """KEY -> (stage, condition, seed) for every run of a store that has a config.json."""
    out = {}
    for cfg in sorted(store.glob("*/config.json")):
        c = json.loads(cfg.read_text())
        seed = c.get("seed")
        out[cfg.parent.name] = (str(c.get("stage")), str(c.get("condition")), -1 if seed is None else int(seed))
    return out


def _logs_field(run: Path) -> bool:
    """Whether a run's metrics log FIELD (training runs; not a predictor's or a dataset's)."""
    mfile = run / "metrics.jsonl"
    if not mfile.is_file():
        return False
    with open(mfile) as f:
        first = f.readline()
    return bool(first.strip()) and FIELD in json.loads(first)


def _store_rows(other: Path, keys: list[str]) -> dict[str, dict[int, dict]]:
    theirs = {}
    for key in keys:
        mfile = other / key / "metrics.jsonl"
        if mfile.is_file():
            theirs[key] = {int(r["step"]): r for r in _rows(mfile)}
    return theirs


def _matches(store: Path, other: Path, pair: str | None, conditions: list[str] | None,
             as_condition: str | None = None) -> list[tuple[str, str]]:
    """(store key, other key) pairs to compare, for a store as --other."""
    mine, theirs = _identity(store), _identity(other)
    if pair is None:
        keys = sorted(k for k in mine if k in theirs and _logs_field(store / k) and _logs_field(other / k)
                      and (conditions is None or mine[k][1] in conditions))
        return [(k, k) for k in keys]
    if pair.count("=") != 1 or not all(pair.split("=")):
        raise SystemExit(f"error: --pair {pair!r}: expected STAGE=OTHER_STAGE")
    a, b = pair.split("=")
    index = {(cond, seed): k for k, (st, cond, seed) in theirs.items() if st == b}
    out = []
    for k, (st, cond, seed) in sorted(mine.items(), key=lambda kv: (kv[1][1], kv[1][2])):
        if st != a or (conditions is not None and cond not in conditions):
            continue
        want = as_condition or cond
        if (want, seed) not in index:
            raise SystemExit(f"error: run {k} ({a}, {cond}, seed {seed}): no run of stage {b} with condition {want} and that seed in {other}")
        out.append((k, index[(want, seed)]))
    if not out:
        raise SystemExit(f"error: --pair {pair}: no run of stage {a} in {store}" + (f" with condition {', '.join(conditions)}" if conditions else ""))
    return out


def compare(store: Path, other: Path, from_update: int, upto_update: int | None = None,
            pair: str | None = None, conditions: list[str] | None = None, as_condition: str | None = None) -> dict:
    matched: dict[str, str] = {}
    if as_condition is not None and pair is None:
        raise SystemExit("error: --as-condition needs --pair")
    if other.is_dir():
        pairs = _matches(store, other, pair, conditions, as_condition)
        if not pairs:
            raise SystemExit(f"error: {other}: no run of the store's with metrics in both")
        rows = _store_rows(other, [b for _, b in pairs])
        theirs = {a: rows[b] for a, b in pairs}
        matched = {a: b for a, b in pairs}
    else:
        if pair is not None:
            raise SystemExit("error: --pair needs a run store as --other")
        theirs = {}
        for r in _rows(other):
            theirs.setdefault(r.pop("run"), {})[int(r["step"])] = r
    runs = {}
    for key, rows_b in sorted(theirs.items()):
        mfile = store / key / "metrics.jsonl"
        if not mfile.is_file():
            raise SystemExit(f"error: {mfile}: no such file (run {key} of {other} is not in the store)")
        ours = {int(r["step"]): r for r in _rows(mfile)}
        shared = sorted(s for s in rows_b if s in ours and s > from_update and (upto_update is None or s <= upto_update))
        if len(shared) < 10:
            span = f"past {from_update}" + (f" and up to {upto_update}" if upto_update is not None else "")
            raise SystemExit(f"error: run {key}: {len(shared)} updates {span} in both (need 10)")
        strip = lambda r: {k: v for k, v in r.items() if k != "train/sps"}  # noqa: E731
        first = next((s for s in shared if strip(ours[s]) != strip(rows_b[s])), None)
        last10 = shared[-10:]
        a = [ours[s][FIELD] for s in last10]
        b = [rows_b[s][FIELD] for s in last10]
        runs[key] = {"updates": [shared[0], shared[-1]], "first_differing_update": first,
                     "mimic_return_last10_mean": {"store": statistics.fmean(a), "other": statistics.fmean(b)},
                     "mimic_return_last10_diff": statistics.fmean(a) - statistics.fmean(b),
                     "mimic_return_update_sd_within_run": statistics.stdev(a)}
        if key in matched:
            runs[key]["other_run"] = matched[key]
    diffs = [r["mimic_return_last10_diff"] for r in runs.values()]
    return {"store": store.name, "other": other.name, "from_update": from_update, "upto_update": upto_update,
            "pair": pair, "conditions": conditions, "as_condition": as_condition, "field": FIELD,
            "runs": runs,
            "summary": {"n_runs": len(runs), "identical_runs": sum(r["first_differing_update"] is None for r in runs.values()),
                        "last10_diff_sd": statistics.stdev(diffs) if len(diffs) > 1 else None,
                        "last10_diff_mean_abs": statistics.fmean(abs(d) for d in diffs),
                        "update_sd_within_run_mean": statistics.fmean(r["mimic_return_update_sd_within_run"] for r in runs.values())}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, required=True, help="the run store (its runs/ folder)")
    ap.add_argument("--other", type=Path, required=True,
                    help="the other execution: metrics rows (.jsonl or .jsonl.gz), a run store folder, or a .tar.gz of one")
    ap.add_argument("--from-update", type=int, default=620, help="compare updates after this one (the shared checkpoint)")
    ap.add_argument("--upto-update", type=int, default=None, help="compare updates up to this one only")
    ap.add_argument("--pair", default=None, help="STAGE=OTHER_STAGE: match runs by condition and seed across two stages")
    ap.add_argument("--condition", action="append", default=None, help="keep only this condition (repeatable)")
    ap.add_argument("--as-condition", default=None,
                    help="with --pair: match each run to the other stage's run of this condition and the same seed")
    ap.add_argument("--out", type=Path, help="write the JSON here (atomically) as well as printing its summary")
    a = ap.parse_args(argv)
    for p, what in ((a.store, "--store"), (a.other, "--other")):
        if not p.exists():
            print(f"error: {what} {p}: no such file or folder", file=sys.stderr)
            return 2
    if a.upto_update is not None and a.upto_update <= a.from_update:
        print(f"error: --upto-update {a.upto_update}: must be above --from-update {a.from_update}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        other = a.other
        try:
            if other.name.endswith(".tar.gz") and other.is_file():
                with tarfile.open(other) as tf:
                    tf.extractall(tmp, filter="data")
                found = sorted(Path(tmp).glob("**/runs"))
                if not found:
                    print(f"error: --other {a.other}: no runs/ folder in the archive", file=sys.stderr)
                    return 2
                other = found[0]
            res = compare(a.store, other, a.from_update, a.upto_update, a.pair, a.condition, a.as_condition)
        except SystemExit as e:
            print(e, file=sys.stderr)
            return 2
        except (OSError, ValueError, KeyError, tarfile.TarError) as e:
            print(f"error: {a.other}: {e}", file=sys.stderr)
            return 2
        res["other"] = a.other.name
    print(json.dumps(res["summary"]))
    if a.out:
        tmp = a.out.with_name(a.out.name + ".tmp")
        tmp.write_text(json.dumps(res, indent=1) + "\n")
        tmp.replace(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
