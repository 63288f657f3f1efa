"""Two executions of the same runs, compared: how far a stored result moves when it is run again.

The same run key (same spec, code version, seed and inputs) trained twice, on two machines or two
GPU types, does not give the same numbers on the GPU (MuJoCo Warp is not bitwise deterministic), so a
study that reruns seeds has two results for one key. :func:`compare_executions` puts them side by
side, one row per (condition, seed) present in both runs tables:

* per run: the difference of the endpoint between the executions (mean, sd, largest |diff|) and
  the Pearson correlation of the endpoint across runs (does a seed's rank survive a rerun?);
* per seed: the paired difference (treatment - baseline) in each execution, their correlation and
  the sd of their difference (is a seed's effect a property of the seed or of the execution?);
* the paired test of each execution over the seeds they share (:func:`analysis.stats.paired_compare`).

It reads runs tables (the report's ``runs.csv``) only, so it imports no JAX.

:func:`paired_spread` reads training curves instead: along training, how far apart the two arms of
a seed are (sd over seeds of the paired difference). In a stage whose bonus is numerically zero the
two arms of a seed differ only by execution, so its curve is the yardstick for a stage whose bonus
acts (2026-12-24: Eq. 23's ``formal`` beside ``formal_live``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd

from analysis.stats import paired_compare

__all__ = ["ReplicationResult", "compare_executions", "paired_spread"]


@dataclass(frozen=True)
class ReplicationResult:
    stage: str
    endpoint: str
    label_a: str
    label_b: str
    n_runs: int
    n_seeds: int
    seeds: tuple[int, ...]
    run_diff_mean: float          # mean over runs of (b - a)
    run_diff_sd: float            # sd (ddof=1) over runs of (b - a)
    run_diff_max_abs: float
    run_corr: float | None        # Pearson r of the endpoint across runs, a vs b
    paired_diff_a: tuple[float, ...]
    paired_diff_b: tuple[float, ...]
    paired_diff_corr: float | None  # Pearson r of the per-seed paired differences, a vs b
    paired_diff_change_sd: float    # sd over seeds of (paired diff b - paired diff a)
    mean_diff_a: float
    mean_diff_b: float
    t_pvalue_a: float | None
    t_pvalue_b: float | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _corr(x: np.ndarray, y: np.ndarray) -> float | None:
    if len(x) < 3 or np.std(x) == 0 or np.std(y) == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])


def compare_executions(a: pd.DataFrame, b: pd.DataFrame, *, stage: str, endpoint: str = "eval_return",
                       baseline: str = "baseline", treatment: str = "sdo",
                       label_a: str = "a", label_b: str = "b") -> ReplicationResult:
    """Compare two runs tables' finished runs of ``stage`` on ``endpoint`` (see the module doc).

    Raises ValueError when a table lacks a needed column, holds a (condition, seed) twice, or when
    the two share fewer than two seeds with both arms finished."""
    need = {"stage", "condition", "seed", "status", endpoint}
    for label, t in ((label_a, a), (label_b, b)):
        missing = need - set(t.columns)
        if missing:
            raise ValueError(f"runs table {label}: missing column(s) {sorted(missing)}")
    rows = []
    for label, t in ((label_a, a), (label_b, b)):
        s = t[(t["stage"] == stage) & (t["status"] == "done")
              & t["condition"].isin([baseline, treatment])][["condition", "seed", endpoint]]
        if s[endpoint].isna().any():
            raise ValueError(f"runs table {label}: a finished {stage} run has no {endpoint}")
        dup = s.duplicated(["condition", "seed"])
        if dup.any():
            c, sd = s[dup].iloc[0][["condition", "seed"]]
            raise ValueError(f"runs table {label}: {stage} {c} seed {sd} appears twice")
        rows.append(s.set_index(["condition", "seed"])[endpoint].astype(float))
    both = pd.concat(rows, axis=1, keys=["a", "b"], join="inner").sort_index()
    wide = both.unstack("condition")
    wide = wide.dropna()
    cols_ok = all((side, arm) in wide.columns for side in ("a", "b") for arm in (baseline, treatment))
    if not cols_ok or len(wide) < 2:
        raise ValueError(f"{stage}: the two runs tables share fewer than two seeds with both arms finished")
    seeds = tuple(int(s) for s in wide.index)
    runs = both.loc[[(c, s) for c in (baseline, treatment) for s in seeds]]
    rd = (runs["b"] - runs["a"]).to_numpy()
    da = (wide[("a", treatment)] - wide[("a", baseline)]).to_numpy()
    db = (wide[("b", treatment)] - wide[("b", baseline)]).to_numpy()
    pa = paired_compare(wide[("a", baseline)].to_numpy(), wide[("a", treatment)].to_numpy())
    pb = paired_compare(wide[("b", baseline)].to_numpy(), wide[("b", treatment)].to_numpy())
    return ReplicationResult(
        stage=stage, endpoint=endpoint, label_a=label_a, label_b=label_b,
        n_runs=int(len(runs)), n_seeds=len(seeds), seeds=seeds,
        run_diff_mean=float(rd.mean()), run_diff_sd=float(rd.std(ddof=1)),
        run_diff_max_abs=float(np.abs(rd).max()),
        run_corr=_corr(runs["a"].to_numpy(), runs["b"].to_numpy()),
        paired_diff_a=tuple(float(x) for x in da), paired_diff_b=tuple(float(x) for x in db),
        paired_diff_corr=_corr(da, db), paired_diff_change_sd=float((db - da).std(ddof=1)),
        mean_diff_a=float(da.mean()), mean_diff_b=float(db.mean()),
        t_pvalue_a=pa.t_pvalue, t_pvalue_b=pb.t_pvalue,
    )


def paired_spread(curves: pd.DataFrame, *, metric: str = "train/mimic_return", window: int = 10,
                  baseline: str = "baseline", treatment: str = "sdo") -> pd.DataFrame:
    """Along training: the paired difference (treatment - baseline) of ``metric`` over the seeds that
    logged both arms, each arm's curve first averaged over its last ``window`` logged updates
    (a trailing mean, so one noisy update does not decide it).

    ``curves`` is one stage's long table (``condition, seed, step, metric, value``). Returns one row
    per step both arms of at least two seeds logged: ``step, n`` (seeds), ``mean, sd`` (ddof 1) and
    ``mean_abs`` of the differences. Raises ValueError for a missing column or a window below 1."""
    need = {"condition", "seed", "step", "metric", "value"}
    missing = need - set(curves.columns)
    if missing:
        raise ValueError(f"training curves: missing column(s) {sorted(missing)}")
    if window < 1:
        raise ValueError(f"paired_spread: window {window}: must be at least 1")
    c = curves[(curves["metric"] == metric) & curves["condition"].isin([baseline, treatment])]
    c = c.dropna(subset=["step", "value"])
    diffs = {}
    for seed, g in c.groupby("seed"):
        arms = {}
        for cond, h in g.groupby("condition"):
            series = h.groupby("step")["value"].mean().sort_index().astype(float)
            arms[cond] = series.rolling(window, min_periods=window).mean()
        if baseline in arms and treatment in arms:
            d = (arms[treatment] - arms[baseline]).dropna()
            if len(d):
                diffs[seed] = d
    cols = ["step", "n", "mean", "sd", "mean_abs"]
    if len(diffs) < 2:
        return pd.DataFrame(columns=cols)
    wide = pd.concat(diffs, axis=1).sort_index()
    n = wide.notna().sum(axis=1)
    wide, n = wide[n >= 2], n[n >= 2]
    return pd.DataFrame({"step": wide.index.to_numpy(float), "n": n.to_numpy(int),
                         "mean": wide.mean(axis=1).to_numpy(float), "sd": wide.std(axis=1, ddof=1).to_numpy(float),
                         "mean_abs": wide.abs().mean(axis=1).to_numpy(float)})[cols].reset_index(drop=True)


def main(argv: list[str] | None = None) -> int:
    """``python -m analysis.replication A.csv B.csv --stage S [--out FILE.json]``: compare two runs tables."""
    import argparse
    import json
    import os
    import sys
    import tempfile

    ap = argparse.ArgumentParser(prog="python -m analysis.replication", description=main.__doc__)
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--stage", required=True)
    ap.add_argument("--endpoint", default="eval_return")
    ap.add_argument("--label-a", default="a")
    ap.add_argument("--label-b", default="b")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    tables = []
    for path in (args.a, args.b):
        try:
            tables.append(pd.read_csv(path))
        except (OSError, ValueError) as e:
            print(f"error: {path}: cannot read a runs table ({e})", file=sys.stderr)
            return 2
    try:
        r = compare_executions(*tables, stage=args.stage, endpoint=args.endpoint,
                               label_a=args.label_a, label_b=args.label_b)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    doc = r.to_dict()
    fmt = lambda x: "n/a" if x is None else f"{x:.3g}"  # noqa: E731  (no p when the differences are constant)
    print(f"{r.stage} {r.endpoint}: {r.n_runs} runs, {r.n_seeds} seeds in both; per run {r.label_b} - {r.label_a} "
          f"mean {r.run_diff_mean:+.3f}, sd {r.run_diff_sd:.3f} (max |diff| {r.run_diff_max_abs:.3f}), r = {r.run_corr}; "
          f"paired diff {r.label_a} {r.mean_diff_a:+.3f} (t p {fmt(r.t_pvalue_a)}), {r.label_b} {r.mean_diff_b:+.3f} "
          f"(t p {fmt(r.t_pvalue_b)}), r between them {r.paired_diff_corr}, sd of their change {r.paired_diff_change_sd:.3f}")
    if args.out:
        d = os.path.dirname(os.path.abspath(args.out))
        os.makedirs(d, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=1)
            f.write("\n")
        os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
