"""Can a validation sweep choose? Its cells against seed noise (Sec. 4.3; issue 19, item 4).

The paper's rule (Sec. 4.3, Fig. 3) locks the cell with the highest mean deterministic validation return
over three seeds. That pick means something only where the cells differ by more than the seeds of one
cell do. :func:`sweep_summary` gives, for one sweep (one validation-kind stage):

* each cell's n, mean, sample sd and (1 - alpha) t interval of the mean (n >= 2);
* the cell the rule picks (highest mean; on an exact tie the first in sorted parameter order, where
  ``sdo.orchestrate.plan.select_best`` takes the first in grid order);
* the pooled within-cell sd (the seed noise) beside the sd of the cell means;
* a one-way ANOVA F test and a Kruskal-Wallis test of "all cells have the same mean return" over the
  cells with at least two seeds (scipy.stats.f_oneway / kruskal);
* the pick's stability: the share of seeded bootstrap resamples (each cell's seeds drawn with
  replacement) in which the rule picks the same cell again. Near 1 the pick is robust to the seeds;
  near 1 / number-of-cells it is a draw.
* that stability under shuffled cells: the same statistic where the seeds' returns are dealt to the
  cells at random (cell sizes kept), so no cell is better than another. Picking the best observed cell
  and resampling its own seeds favours it (the winner's curse; with two seeds a cell a resample has only
  three outcomes), so 1 / number-of-cells is too low a reference: ``null_stability`` is the mean over
  ``n_perm`` shuffles and ``stability_p`` the share of shuffles at least as stable as the real cells
  (with the +1 correction of a permutation p-value).
* where every cell ran the same seeds (each seed one program start, one PRNG stream and, on the lent
  GPUs, often one device), the same test with seed as a block: a two-way F test (cell + seed, no
  interaction) and Friedman's rank test (scipy.stats.friedmanchisquare, three cells or more). A seed
  shifts every cell alike, so removing it sharpens the test of the cells;
* what the sweep can resolve: ``resolvable_gap``, the margin by which one cell must beat every other
  cell (the others level) for the rule to pick it with probability ``power`` (0.8), at the pooled seed
  sd and the smallest cell size. Cell means are normal with variance sd^2 / n, so the pick probability
  is the integral of phi(z) Phi(z + gap sqrt(n) / sd)^(cells - 1) over z; the gap is its root. A
  sweep whose expected differences are smaller than this gap picks by noise however it is read.

Without two seeds in every cell, the intervals, tests and stability that need them are None. This
module imports no JAX, so it runs on any results table.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np
import pandas as pd
from scipy import integrate, optimize, stats


@dataclass(frozen=True)
class CellStats:
    params: dict
    n: int
    mean: float
    sd: float | None
    ci_low: float | None
    ci_high: float | None


@dataclass(frozen=True)
class SweepResult:
    stage: str
    cells: tuple[CellStats, ...]
    picked: dict | None  # the rule's cell (its params)
    picked_mean: float | None
    seed_sd: float | None  # pooled within-cell sd over the cells with n >= 2
    between_sd: float | None  # sd of the cell means (ddof 1)
    anova_f: float | None
    anova_p: float | None
    kruskal_h: float | None
    kruskal_p: float | None
    pick_stability: float | None  # share of resamples picking the same cell
    n_boot: int
    alpha: float
    null_stability: float | None = None  # the same share with the returns dealt to the cells at random
    stability_p: float | None = None  # share of shuffles at least as stable as the real cells
    n_perm: int = 0
    blocked_f: float | None = None  # cell effect with seed as a block (same seeds in every cell)
    blocked_p: float | None = None
    friedman_p: float | None = None
    resolvable_gap: float | None = None  # margin one cell needs over the rest to be picked with `power`
    power: float = 0.8

    @property
    def n_cells(self) -> int:
        return len(self.cells)

    @property
    def n_replicated(self) -> int:
        return sum(c.n >= 2 for c in self.cells)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["n_cells"], d["n_replicated"] = self.n_cells, self.n_replicated
        return d

    def summary(self) -> str:
        """One line: how many cells, the noise against the spread, the test, the stability."""
        seeds = sorted({c.n for c in self.cells})
        parts = [f"{self.n_cells} cells ({'/'.join(map(str, seeds))} seed(s) a cell)"]
        if self.between_sd is not None:
            parts.append(f"sd of cell means {self.between_sd:.3g}")
        if self.seed_sd is not None:
            parts.append(f"seed sd within a cell {self.seed_sd:.3g}")
        if self.anova_p is not None:
            parts.append(f"one-way F p = {self.anova_p:.3g}, Kruskal-Wallis p = {self.kruskal_p:.3g}")
        else:
            parts.append("no test (fewer than two cells with two seeds)")
        if self.blocked_p is not None:
            fr = f", Friedman p = {self.friedman_p:.3g}" if self.friedman_p is not None else ""
            parts.append(f"with seed as a block F p = {self.blocked_p:.3g}{fr}")
        if self.pick_stability is not None:
            ref = (f"{self.null_stability * 100:.0f} % with the cells shuffled, p = {self.stability_p:.2g}"
                   if self.null_stability is not None else f"chance {100 / max(self.n_cells, 1):.0f} %")
            parts.append(f"the pick recurs in {self.pick_stability * 100:.0f} % of seed resamples ({ref})")
        if self.resolvable_gap is not None:
            n_min = min(c.n for c in self.cells)
            grand = float(np.mean([c.mean for c in self.cells]))
            rel = f" ({self.resolvable_gap / abs(grand) * 100:.1f} % of the mean)" if grand else ""
            parts.append(f"the rule picks a cell {self.power * 100:.0f} % of the time once it beats the rest by "
                         f"{self.resolvable_gap:.3g}{rel} at {n_min} seeds a cell")
        return f"validation cells ({self.stage}): " + "; ".join(parts)


def _pick(means: Sequence[float]) -> int:
    """Index of the highest mean; the first such cell on ties (np.argmax keeps the first)."""
    return int(np.argmax(np.asarray(means, dtype=float)))


def _stability(xs: Sequence[np.ndarray], rng: np.random.Generator, n_boot: int) -> float:
    """Share of bootstrap resamples (each cell's values drawn with replacement) whose best cell is the
    best cell of ``xs`` itself."""
    best = _pick([x.mean() for x in xs])
    boot = np.empty((n_boot, len(xs)))
    for j, x in enumerate(xs):
        idx = rng.integers(0, len(x), size=(n_boot, len(x)))
        boot[:, j] = x[idx].mean(axis=1)
    return float(np.mean(np.argmax(boot, axis=1) == best))


def resolvable_gap(seed_sd: float, n: int, cells: int, power: float = 0.8) -> float:
    """The margin by which one cell's true mean must exceed every other cell's (all others equal) for the
    rule (highest mean of ``n`` seeds) to pick it with probability ``power``, at seed sd ``seed_sd``."""
    if not (seed_sd > 0 and math.isfinite(seed_sd)):
        raise ValueError(f"seed_sd {seed_sd}: must be positive and finite")
    if n < 1 or cells < 2:
        raise ValueError(f"n {n}, cells {cells}: need n >= 1 and cells >= 2")
    if not 1 / cells < power < 1:
        raise ValueError(f"power {power}: must be in (1 / cells, 1)")

    def pick_prob(delta: float) -> float:  # delta: the gap in units of a cell mean's sd
        f = lambda z: stats.norm.pdf(z) * stats.norm.cdf(z + delta) ** (cells - 1)
        return float(integrate.quad(f, -12.0, 12.0, limit=200)[0])

    hi = 1.0
    while pick_prob(hi) < power:
        hi *= 2.0
    delta = optimize.brentq(lambda d: pick_prob(d) - power, 0.0, hi, xtol=1e-10)
    return float(delta * seed_sd / math.sqrt(n))


def sweep_summary(rows: pd.DataFrame, params: Sequence[str], *, stage: str, value: str = "eval_return",
                  alpha: float = 0.05, n_boot: int = 10_000, seed: int = 0, n_perm: int = 200,
                  n_boot_perm: int = 2_000) -> SweepResult:
    """Cells of one sweep (``rows``: one row a finished run, ``params`` naming the cell) against seed noise."""
    if not 0 < alpha < 1:
        raise ValueError(f"alpha {alpha}: must be in (0, 1)")
    if n_boot < 1:
        raise ValueError(f"n_boot {n_boot}: must be at least 1")
    if n_perm < 0 or n_boot_perm < 1:
        raise ValueError(f"n_perm {n_perm}, n_boot_perm {n_boot_perm}: need n_perm >= 0 and n_boot_perm >= 1")
    missing = [p for p in (*params, value) if p not in rows.columns]
    if missing:
        raise ValueError(f"sweep {stage}: no column(s) {missing}")
    d = rows.assign(**{value: pd.to_numeric(rows[value], errors="coerce")}).dropna(subset=[value])
    # the store's row order changes nothing: cells in sorted parameter order, seeds in order within one
    d = d.sort_values([*params, *(["seed"] if "seed" in d.columns else []), value], kind="stable")
    groups: list[tuple[dict, np.ndarray]] = []
    for key, g in d.groupby(list(params), sort=True, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        groups.append(({p: (None if (isinstance(v, float) and math.isnan(v)) else v)
                        for p, v in zip(params, key)}, g[value].to_numpy(float)))
    cells = []
    for par, x in groups:
        n = len(x)
        sd = float(np.std(x, ddof=1)) if n >= 2 else None
        if n >= 2:
            half = float(stats.t.ppf(1 - alpha / 2, n - 1)) * sd / math.sqrt(n)
            lo, hi = float(x.mean()) - half, float(x.mean()) + half
        else:
            lo = hi = None
        cells.append(CellStats(par, n, float(x.mean()), sd, lo, hi))
    if not cells:
        return SweepResult(stage, (), None, None, None, None, None, None, None, None, None, n_boot, alpha)
    means = [c.mean for c in cells]
    best = _pick(means)
    rep = [x for _, x in groups if len(x) >= 2]
    seed_sd = None
    if rep:
        ss = sum(float(((x - x.mean()) ** 2).sum()) for x in rep)
        seed_sd = math.sqrt(ss / sum(len(x) - 1 for x in rep))
    between = float(np.std(means, ddof=1)) if len(means) >= 2 else None
    f = fp = h = hp = None
    if len(rep) >= 2:
        if all(np.ptp(x) == 0 for x in rep):  # no within-cell spread: F is undefined
            f = fp = None
        else:
            r = stats.f_oneway(*rep)
            f, fp = float(r.statistic), float(r.pvalue)
        pooled = np.concatenate(rep)
        if np.ptp(pooled) > 0:
            k = stats.kruskal(*rep)
            h, hp = float(k.statistic), float(k.pvalue)
    stability = null = p_stab = None
    if len(groups) >= 2 and all(len(x) >= 2 for _, x in groups):
        xs = [x for _, x in groups]
        stability = _stability(xs, np.random.default_rng(seed), n_boot)
        if n_perm and np.ptp(np.concatenate(xs)) > 0:
            # the reference: the same returns dealt to the same cell sizes at random (no cell better)
            rng = np.random.default_rng([seed, 1])
            pooled, cuts = np.concatenate(xs), np.cumsum([len(x) for x in xs])[:-1]
            shuffled = [_stability(np.split(rng.permutation(pooled), cuts), rng, n_boot_perm)
                        for _ in range(n_perm)]
            null = float(np.mean(shuffled))
            p_stab = (1 + sum(v >= stability for v in shuffled)) / (n_perm + 1)
    bf = bp = frp = None
    if "seed" in d.columns and len(groups) >= 2:
        w = d.pivot_table(index=list(params), columns="seed", values=value, aggfunc="count")
        if w.shape[1] >= 2 and len(w) == len(groups) and bool((w == 1).all().all()):
            y = d.pivot_table(index=list(params), columns="seed", values=value).to_numpy(float)
            k, b = y.shape
            gm = y.mean()
            ss_c = b * float(((y.mean(axis=1) - gm) ** 2).sum())
            ss_s = k * float(((y.mean(axis=0) - gm) ** 2).sum())
            ss_e = float(((y - gm) ** 2).sum()) - ss_c - ss_s
            dfe = (k - 1) * (b - 1)
            if ss_e > 1e-12 * max(1.0, ss_c + ss_s):
                bf = (ss_c / (k - 1)) / (ss_e / dfe)
                bp = float(stats.f.sf(bf, k - 1, dfe))
            if k >= 3 and np.ptp(y) > 0:
                frp = float(stats.friedmanchisquare(*y).pvalue)
    gap = None
    if seed_sd is not None and seed_sd > 0 and len(cells) >= 2:
        gap = resolvable_gap(seed_sd, min(c.n for c in cells), len(cells))
    return SweepResult(stage, tuple(cells), cells[best].params, cells[best].mean, seed_sd, between,
                       f, fp, h, hp, stability, n_boot, alpha, null, p_stab, n_perm if null is not None else 0,
                       bf, bp, frp, gap)


def cells_frame(res: SweepResult) -> pd.DataFrame:
    """One row a cell (its params, n, mean, sd, CI, whether the rule picks it), best first."""
    rows: list[dict[str, Any]] = []
    for c in res.cells:
        rows.append({"stage": res.stage, **c.params, "n": c.n, "mean": c.mean, "sd": c.sd,
                     "ci_low": c.ci_low, "ci_high": c.ci_high, "picked": c.params == res.picked})
    df = pd.DataFrame(rows)
    return df.sort_values("mean", ascending=False, kind="stable").reset_index(drop=True) if len(df) else df
