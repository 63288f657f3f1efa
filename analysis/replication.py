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

:func:`contrast_stages` compares two stages' paired effects at their endpoint: are the sdo - baseline
differences of one stage (say, one whose bonus acts) drawn from the same distribution as another's
(say, one whose bonus is ~0, so that its differences are execution noise alone)? Welch's t and an
exact permutation test on the means, Brown-Forsythe on the spreads. :func:`stage_contrasts` makes one
row per pair of formal-kind stages that trained the same env-steps a run.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd

from analysis.stats import paired_compare

__all__ = ["ReplicationResult", "StageContrast", "compare_executions", "contrast_stages", "paired_spread",
           "stage_contrasts"]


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


@dataclass(frozen=True)
class StageContrast:
    """Two stages' paired effects (treatment - baseline per seed) on one endpoint, side by side."""
    stage_a: str
    stage_b: str
    endpoint: str
    n_a: int
    n_b: int
    mean_a: float
    mean_b: float
    sd_a: float
    sd_b: float
    mean_diff: float             # mean_b - mean_a
    welch_t: float
    welch_pvalue: float
    perm_pvalue: float           # two-sided, on mean_b - mean_a, over splits of the pooled differences
    perm_method: str             # "exact" (every split) or "monte carlo (N)"
    spread_pvalue: float         # Brown-Forsythe (Levene about the median), two-sided
    bonus_a: float | None        # mean final sdo bonus a step of the stage's treatment runs, if logged
    bonus_b: float | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _stage_effects(runs: pd.DataFrame, stage: str, endpoint: str, baseline: str, treatment: str) -> np.ndarray:
    s = runs[(runs["stage"].astype(str) == stage) & (runs["status"] == "done")
             & runs["condition"].isin([baseline, treatment])]
    if s[endpoint].isna().any():
        raise ValueError(f"{stage}: a finished run has no {endpoint}")
    if s.duplicated(["condition", "seed"]).any():
        raise ValueError(f"{stage}: a (condition, seed) appears twice")
    wide = s.pivot(index="seed", columns="condition", values=endpoint).dropna()
    if baseline not in wide or treatment not in wide:
        return np.zeros(0)
    return (wide[treatment] - wide[baseline]).to_numpy(float)


def _bonus(runs: pd.DataFrame, stage: str, treatment: str) -> float | None:
    if "train_sdo_bonus_final" not in runs:
        return None
    v = pd.to_numeric(runs[(runs["stage"].astype(str) == stage) & (runs["status"] == "done")
                           & (runs["condition"] == treatment)]["train_sdo_bonus_final"], errors="coerce").dropna()
    return float(v.mean()) if len(v) else None


def contrast_stages(runs: pd.DataFrame, stage_a: str, stage_b: str, *, endpoint: str = "eval_return",
                    baseline: str = "baseline", treatment: str = "sdo", n_mc: int = 100_000,
                    seed: int = 0) -> StageContrast:
    """Compare the per-seed paired differences of ``stage_a`` and ``stage_b`` (finished runs of a runs
    table). The permutation test is exact (every split of the pooled differences into groups of n_a and
    n_b) up to 200,000 splits, else ``n_mc`` seeded random splits. Raises ValueError for a missing
    column, a duplicated run, or a stage with fewer than three paired seeds."""
    from math import comb

    from scipy import stats as sps

    need = {"stage", "condition", "seed", "status", endpoint}
    missing = need - set(runs.columns)
    if missing:
        raise ValueError(f"runs table: missing column(s) {sorted(missing)}")
    da = _stage_effects(runs, stage_a, endpoint, baseline, treatment)
    db = _stage_effects(runs, stage_b, endpoint, baseline, treatment)
    for st, d in ((stage_a, da), (stage_b, db)):
        if len(d) < 3:
            raise ValueError(f"{st}: {len(d)} paired seed(s) with both arms finished; a contrast needs 3")
    w = sps.ttest_ind(db, da, equal_var=False)
    if comb(len(da) + len(db), len(da)) <= 200_000:
        n_res, how = np.inf, "exact"
    else:
        n_res, how = n_mc, f"monte carlo ({n_mc})"
    perm = sps.permutation_test((db, da), lambda x, y, axis: np.mean(x, axis=axis) - np.mean(y, axis=axis),
                                permutation_type="independent", n_resamples=n_res, alternative="two-sided",
                                vectorized=True, rng=np.random.default_rng(seed))
    lev = sps.levene(da, db, center="median")
    return StageContrast(
        stage_a=stage_a, stage_b=stage_b, endpoint=endpoint, n_a=int(len(da)), n_b=int(len(db)),
        mean_a=float(da.mean()), mean_b=float(db.mean()), sd_a=float(da.std(ddof=1)), sd_b=float(db.std(ddof=1)),
        mean_diff=float(db.mean() - da.mean()), welch_t=float(w.statistic), welch_pvalue=float(w.pvalue),
        perm_pvalue=float(perm.pvalue), perm_method=how, spread_pvalue=float(lev.pvalue),
        bonus_a=_bonus(runs, stage_a, treatment), bonus_b=_bonus(runs, stage_b, treatment))


def stage_contrasts(runs: pd.DataFrame, stages: list[str], *,
                    endpoints: tuple[str, ...] = ("eval_return", "eval_episode_length")) -> pd.DataFrame:
    """One row per pair of ``stages`` (in the order given) and endpoint, where both stages have at least
    three paired seeds finished and their runs trained the same ``total_timesteps``: the columns of
    :class:`StageContrast`. Stages that trained other budgets are not compared (a 20M effect beside a
    300M one measures the budget)."""
    rows = []
    done = runs[runs["status"] == "done"] if "status" in runs else runs.iloc[0:0]
    budget = {}
    for st in stages:
        t = pd.to_numeric(done[done["stage"].astype(str) == st].get("total_timesteps", pd.Series(dtype=float)),
                          errors="coerce").dropna().unique()
        budget[st] = float(t[0]) if len(t) == 1 else None
    for i, a in enumerate(stages):
        for b in stages[i + 1:]:
            if budget[a] is None or budget[a] != budget[b]:
                continue
            for ep in endpoints:
                if ep not in runs:
                    continue
                try:
                    rows.append(contrast_stages(runs, a, b, endpoint=ep).to_dict())
                except ValueError:
                    continue
    cols = list(StageContrast.__dataclass_fields__)
    return pd.DataFrame(rows, columns=cols)
