"""Paired-seed statistics for the SDO study (Sec. 5.3, Table 5), plus what the paper leaves out.

The training seed is the statistical unit (Sec. 4.4): each seed gives one baseline and one treatment
number, and every test here works on the paired differences ``d_i = treatment_i - baseline_i``.

What :func:`paired_compare` reports
-----------------------------------
* descriptive: n, means and sample sds (ddof=1) of both arms, mean and sd of ``d``;
* ``dz = mean(d) / sd(d)`` (Cohen's d_z, the paper's "standardized effect size");
* paired t test (statistic, two-sided p, (1-alpha) CI of the mean difference) via ``scipy.stats.ttest_rel``;
* two-sided Wilcoxon signed-rank test.  Without zeros or ties scipy's exact null is used
  (``wilcoxon_method = "exact"``).  With zeros or tied |d| scipy falls back differently across versions
  (permutation, normal approximation, or a rounded "exact"), so for ``n <= 25`` we compute the exact
  conditional null ourselves by enumerating all sign patterns of the (average) ranks with a
  generating-function recursion (``"exact-enumeration (zeros: wilcox)"``, ``"... (ties)"`` ...); above
  that we use the tie-corrected normal approximation (``"approx"``);
* counts of positive / negative / zero differences, mean relative difference ``mean((t-b)/|b|) * 100``
  (``mean_relative_diff_pct``, the mean of Table 5's per-seed column: 2.916 % on the paper's data) and
  the relative difference of the means ``mean(d) / |mean(b)| * 100`` (``relative_mean_diff_pct``: 2.917 %,
  the figure printed in Table 5's mean row);
* ``min_exact_pvalue = 2 / 2**n``: the smallest two-sided p any sign-based exact test can reach at this n
  (warned about when it exceeds alpha, e.g. n = 5 gives 0.0625 > 0.05);
* beyond the paper: a seeded BCa paired bootstrap CI of the mean difference, an exact sign-flip
  permutation p for the mean difference (all ``2**n`` sign patterns for n <= 20, seeded Monte Carlo
  beyond), the Hodges-Lehmann estimate (median of Walsh averages) with its signed-rank CI, Hedges' g,
  and power of the paired t test (minimum detectable d_z at this n, seeds needed for the observed d_z).

Family-wise corrections :func:`holm` and :func:`benjamini_hochberg` and :func:`compare_family` apply
them across a declared family of comparisons (e.g. return and episode length).
"""
from __future__ import annotations

import math
import warnings as _warnings
from dataclasses import asdict, dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from scipy import optimize, special, stats

__all__ = [
    "MIN_BOOTSTRAP_BLOCKS",
    "bootstrap_warning",
    "PairedResult",
    "FamilyResult",
    "paired_compare",
    "compare_family",
    "holm",
    "benjamini_hochberg",
    "signed_rank_test",
    "signed_rank_null",
    "sign_flip_pvalue",
    "hodges_lehmann",
    "hedges_correction",
    "paired_t_power",
    "min_detectable_dz",
    "n_required",
]

EXACT_ENUMERATION_MAX_N = 25
PERMUTATION_EXACT_MAX_N = 20


def _clean(x: float | np.floating | None) -> float | None:
    """Plain float (or None) so results serialise to JSON without numpy types; NaN/inf -> None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# ------------------------------------------------------------------------------------- corrections
def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm (1979) step-down family-wise adjusted p-values, in the input order.

    Sorted ascending p_(1..m): adj_(i) = max_{j<=i} min(1, (m - j + 1) p_(j)).  NaN entries are kept
    as NaN and do not count towards m.
    """
    p = np.asarray(pvalues, dtype=float)
    if p.ndim != 1:
        raise ValueError(f"holm: pvalues must be 1-D, got shape {p.shape}")
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(~np.isnan(p))
    if ok.size == 0:
        return out
    if np.any((p[ok] < 0) | (p[ok] > 1)):
        raise ValueError("holm: p-values must lie in [0, 1]")
    m = ok.size
    order = ok[np.argsort(p[ok], kind="stable")]
    adj = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(adj)
    return out


def benjamini_hochberg(pvalues: Sequence[float]) -> np.ndarray:
    """Benjamini-Hochberg (1995) false-discovery-rate adjusted p-values (q-values), input order kept.

    Sorted ascending p_(1..m): adj_(i) = min_{j>=i} min(1, m p_(j) / j).  NaN entries stay NaN.
    """
    p = np.asarray(pvalues, dtype=float)
    if p.ndim != 1:
        raise ValueError(f"benjamini_hochberg: pvalues must be 1-D, got shape {p.shape}")
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(~np.isnan(p))
    if ok.size == 0:
        return out
    if np.any((p[ok] < 0) | (p[ok] > 1)):
        raise ValueError("benjamini_hochberg: p-values must lie in [0, 1]")
    m = ok.size
    order = ok[np.argsort(p[ok], kind="stable")]
    raw = m * p[order] / np.arange(1, m + 1)
    adj = np.minimum.accumulate(raw[::-1])[::-1]
    out[order] = np.minimum(1.0, adj)
    return out


# ------------------------------------------------------------------------------ signed-rank engine
def signed_rank_null(ranks: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Exact null distribution of T+ = sum of ranks carrying a positive sign.

    Under H0 each rank's sign is + or - with probability 1/2 independently, so the distribution of T+
    is the generating function prod_i (1 + x^{r_i}) / 2.  Ranks may be averages (multiples of 1/2),
    so they are doubled to integers and convolved.  Returns (support values of T+, probabilities).
    """
    r2 = np.rint(2.0 * np.asarray(ranks, dtype=float)).astype(np.int64)
    if np.any(np.abs(r2 - 2.0 * np.asarray(ranks, dtype=float)) > 1e-9):
        raise ValueError("signed_rank_null: ranks must be multiples of 1/2")
    counts = np.zeros(int(r2.sum()) + 1)
    counts[0] = 1.0
    for r in r2:
        if r == 0:
            counts = counts * 2.0
            continue
        shifted = np.zeros_like(counts)
        shifted[r:] = counts[:-r] if r > 0 else counts
        counts = counts + shifted
    probs = counts / counts.sum()
    support = np.arange(counts.size) / 2.0
    keep = probs > 0
    return support[keep], probs[keep]


def signed_rank_test(d: Sequence[float], *, zero_method: str = "wilcox") -> tuple[float, float, str]:
    """Two-sided Wilcoxon signed-rank test of H0: d symmetric about 0.

    Returns (statistic = min(T+, T-), p-value, method actually used).  ``zero_method`` is "wilcox"
    (drop zeros before ranking) or "pratt" (rank zeros, then drop them).  See the module docstring for
    how the method is chosen; the enumeration is conditional on the observed (tied) ranks.
    """
    d = np.asarray(d, dtype=float)
    if zero_method not in ("wilcox", "pratt"):
        raise ValueError(f"signed_rank_test: zero_method must be 'wilcox' or 'pratt', got {zero_method!r}")
    nz = d != 0
    n_zero = int((~nz).sum())
    if not nz.any():
        return 0.0, 1.0, "degenerate (all differences zero)"
    if zero_method == "wilcox":
        ranks_all = stats.rankdata(np.abs(d[nz]))
        ranks = ranks_all
        dn = d[nz]
    else:
        ranks_all = stats.rankdata(np.abs(d))
        ranks = ranks_all[nz]
        dn = d[nz]
    r_plus = float(ranks[dn > 0].sum())
    r_minus = float(ranks[dn < 0].sum())
    statistic = min(r_plus, r_minus)
    has_ties = np.unique(np.abs(dn)).size < dn.size
    if n_zero == 0 and not has_ties:
        res = stats.wilcoxon(dn, method="exact", alternative="two-sided")
        return float(res.statistic), float(res.pvalue), "exact"
    notes = []
    if n_zero:
        notes.append(f"zeros: {zero_method}")
    if has_ties:
        notes.append("ties")
    tag = ", ".join(notes)
    if dn.size <= EXACT_ENUMERATION_MAX_N:
        support, probs = signed_rank_null(ranks)
        eps = 1e-9
        p_le = probs[support <= r_plus + eps].sum()
        p_ge = probs[support >= r_plus - eps].sum()
        p = float(min(1.0, 2.0 * min(p_le, p_ge)))
        return statistic, p, f"exact-enumeration ({tag})"
    # normal approximation with tie correction (and Pratt's zero correction)
    n = float(ranks.size) if zero_method == "wilcox" else float(d.size)
    mn = n * (n + 1) / 4.0
    var = n * (n + 1) * (2 * n + 1) / 24.0
    if zero_method == "pratt":
        mn -= n_zero * (n_zero + 1) / 4.0
        var -= n_zero * (n_zero + 1) * (2 * n_zero + 1) / 24.0
    _, tie_counts = np.unique(ranks, return_counts=True)
    var -= float(np.sum(tie_counts**3 - tie_counts)) / 48.0
    z = (r_plus - mn) / math.sqrt(var)
    p = float(min(1.0, 2.0 * stats.norm.sf(abs(z))))
    return statistic, p, f"approx (normal, {tag})"


# ------------------------------------------------------------------------------------- permutation
def sign_flip_pvalue(d: Sequence[float], *, n_mc: int = 100_000, seed: int = 0) -> tuple[float, str]:
    """Two-sided sign-flip permutation p-value for the mean of paired differences.

    Under H0 (d symmetric about 0) every sign pattern is equally likely.  For n <= 20 all 2**n patterns
    are enumerated (exact); beyond, ``n_mc`` seeded random patterns give (hits + 1) / (n_mc + 1).
    Returns (p, method).
    """
    d = np.asarray(d, dtype=float)
    n = d.size
    obs = abs(d.sum())
    tol = 1e-12 * max(1.0, float(np.abs(d).sum()))
    if n <= PERMUTATION_EXACT_MAX_N:
        total = 1 << n
        hits = 0
        chunk = 1 << min(n, 16)
        bits = np.arange(n, dtype=np.int64)
        for start in range(0, total, chunk):
            idx = np.arange(start, min(total, start + chunk), dtype=np.int64)
            signs = 1.0 - 2.0 * ((idx[:, None] >> bits[None, :]) & 1)
            hits += int(np.count_nonzero(np.abs(signs @ d) >= obs - tol))
        return hits / total, "exact"
    rng = np.random.default_rng(seed)
    hits = 0
    done = 0
    while done < n_mc:
        m = min(20_000, n_mc - done)
        signs = rng.choice(np.array([-1.0, 1.0]), size=(m, n))
        hits += int(np.count_nonzero(np.abs(signs @ d) >= obs - tol))
        done += m
    return (hits + 1) / (n_mc + 1), f"monte-carlo ({n_mc})"


# ---------------------------------------------------------------------------------- Hodges-Lehmann
def hodges_lehmann(d: Sequence[float], *, alpha: float = 0.05) -> tuple[float, float, float, float]:
    """Hodges-Lehmann one-sample estimate (median of the Walsh averages (d_i + d_j)/2, i <= j).

    CI (Hollander & Wolfe): with M = n(n+1)/2 sorted Walsh averages W_(1..M) and k the largest integer
    with P(T+ <= k - 1) <= alpha/2 under the exact signed-rank null of n (no ties), the interval is
    [W_(k), W_(M-k+1)] with coverage 1 - 2 P(T+ <= k-1).  When even k = 1 is too wide for the nominal
    level (small n, e.g. n = 5 at alpha = 0.05) the interval [min W, max W] is returned with its actual
    coverage.  Returns (estimate, ci_low, ci_high, achieved coverage).
    """
    d = np.asarray(d, dtype=float)
    n = d.size
    i, j = np.triu_indices(n)
    walsh = np.sort((d[i] + d[j]) / 2.0)
    est = float(np.median(walsh))
    m = walsh.size
    support, probs = signed_rank_null(np.arange(1, n + 1))
    cdf = np.cumsum(probs)  # cdf[v] = P(T+ <= v), support = 0..M integers
    # largest k with P(T+ <= k-1) <= alpha/2
    k = int(np.searchsorted(cdf, alpha / 2.0 + 1e-12, side="right"))  # number of v with cdf<=a/2
    if k < 1:
        k = 1
    coverage = 1.0 - 2.0 * float(cdf[k - 1])
    return est, float(walsh[k - 1]), float(walsh[m - k]), float(coverage)


# --------------------------------------------------------------------------------- effect + power
def hedges_correction(df: float) -> float:
    """Exact small-sample bias correction J(df) = Gamma(df/2) / (sqrt(df/2) Gamma((df-1)/2)).

    Hedges' g = J(df) * d; for a paired d_z the degrees of freedom are n - 1.
    """
    if df <= 1:
        return float("nan")
    return float(math.exp(special.gammaln(df / 2.0) - special.gammaln((df - 1) / 2.0)) / math.sqrt(df / 2.0))


def paired_t_power(dz: float, n: int, *, alpha: float = 0.05) -> float:
    """Power of the two-sided paired t test at effect d_z with n pairs (noncentral t, df = n - 1,
    noncentrality d_z sqrt(n))."""
    if n < 2:
        return float("nan")
    df = n - 1
    tcrit = stats.t.ppf(1 - alpha / 2.0, df)
    ncp = dz * math.sqrt(n)
    p = stats.nct.sf(tcrit, df, ncp) + stats.nct.cdf(-tcrit, df, ncp)
    if not math.isfinite(p):  # scipy's nct loses precision at df = 1 and a large ncp: integrate over chi2
        from scipy import integrate  # local: only this rare fallback needs scipy.integrate

        def f(v):
            s = tcrit * math.sqrt(v / df)
            return stats.chi2.pdf(v, df) * (stats.norm.sf(s - ncp) + stats.norm.cdf(-s - ncp))

        p = integrate.quad(f, 0, np.inf, limit=200)[0]
    return float(p)


def min_detectable_dz(n: int, *, power: float = 0.8, alpha: float = 0.05) -> float:
    """Smallest |d_z| the two-sided paired t test detects with the given power at n pairs."""
    if n < 2:
        return float("nan")
    f = lambda dz: paired_t_power(dz, n, alpha=alpha) - power  # noqa: E731
    hi = 1.0
    while f(hi) < 0:
        hi *= 2.0
        if hi > 1e4:
            return float("inf")
    return float(optimize.brentq(f, 1e-9, hi, xtol=1e-10))


def n_required(dz: float, *, power: float = 0.8, alpha: float = 0.05, n_max: int = 100_000) -> int | None:
    """Fewest pairs (>= 2) for which the two-sided paired t test reaches ``power`` at effect |d_z|.

    None when d_z is 0 / not finite or more than ``n_max`` pairs would be needed.
    """
    if dz is None or not math.isfinite(dz) or dz == 0:
        return None
    dz = abs(dz)
    if paired_t_power(dz, 2, alpha=alpha) >= power:
        return 2
    lo, hi = 2, 4
    while paired_t_power(dz, hi, alpha=alpha) < power:
        lo, hi = hi, hi * 2
        if hi > n_max:
            return None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if paired_t_power(dz, mid, alpha=alpha) >= power:
            hi = mid
        else:
            lo = mid
    return hi


# ---------------------------------------------------------------------------------- paired compare
@dataclass(frozen=True)
class PairedResult:
    """Result of :func:`paired_compare` (differences are treatment - baseline)."""

    label_baseline: str
    label_treatment: str
    alpha: float
    n: int
    mean_baseline: float
    sd_baseline: float
    mean_treatment: float
    sd_treatment: float
    mean_diff: float
    sd_diff: float
    dz: float | None
    t_statistic: float | None
    t_pvalue: float | None
    t_df: int
    ci_low: float | None
    ci_high: float | None
    wilcoxon_statistic: float
    wilcoxon_pvalue: float
    wilcoxon_method: str
    n_positive: int
    n_negative: int
    n_zero: int
    mean_relative_diff_pct: float | None
    relative_mean_diff_pct: float | None
    min_exact_pvalue: float
    boot_ci_low: float | None
    boot_ci_high: float | None
    boot_method: str
    n_boot: int
    seed: int
    perm_pvalue: float
    perm_method: str
    hodges_lehmann: float
    hl_ci_low: float
    hl_ci_high: float
    hl_ci_coverage: float
    hedges_g: float | None
    d_av: float | None
    hedges_g_av: float | None
    min_detectable_dz: float
    power_observed: float | None
    n_required: int | None
    differences: tuple[float, ...]
    relative_diff_pct: tuple[float | None, ...]
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["differences"] = list(self.differences)
        out["relative_diff_pct"] = list(self.relative_diff_pct)
        out["warnings"] = list(self.warnings)
        return out

    @property
    def significant(self) -> bool:
        return self.t_pvalue is not None and self.t_pvalue < self.alpha


def _as_pairs(baseline, treatment) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(baseline, dtype=float).ravel()
    t = np.asarray(treatment, dtype=float).ravel()
    if b.size != t.size:
        raise ValueError(f"paired_compare: unequal pairs: baseline has {b.size} values, treatment {t.size}")
    bad = np.flatnonzero(~(np.isfinite(b) & np.isfinite(t)))
    if bad.size:
        raise ValueError(f"paired_compare: non-finite value at pair index {int(bad[0])}")
    if b.size < 2:
        raise ValueError(f"paired_compare: need at least 2 pairs, got {b.size}")
    return b, t


def paired_compare(
    baseline: Sequence[float],
    treatment: Sequence[float],
    *,
    alpha: float = 0.05,
    n_boot: int = 10_000,
    seed: int = 0,
    labels: tuple[str, str] = ("baseline", "sdo"),
    zero_method: str = "wilcox",
    power: float = 0.8,
) -> PairedResult:
    """Compare two conditions over the same seeds (pair i = seed i).  See the module docstring.

    Hedges' g is defined here as the bias-corrected d_z: ``hedges_g = J(n-1) * d_z`` with the exact
    J of :func:`hedges_correction`.  ``d_av = mean_diff / ((sd_baseline + sd_treatment) / 2)`` (Lakens
    2013) and ``hedges_g_av = J(2(n-1)) * d_av`` are reported alongside.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"paired_compare: alpha must be in (0, 1), got {alpha}")
    b, t = _as_pairs(baseline, treatment)
    n = b.size
    d = t - b
    warns: list[str] = []
    mean_d = float(d.mean())
    sd_d = float(d.std(ddof=1))
    sd_b = float(b.std(ddof=1))
    sd_t = float(t.std(ddof=1))
    degenerate = sd_d <= 1e-15 * max(1.0, abs(mean_d))

    # --- paired t
    if degenerate:
        dz = None
        t_stat = t_p = ci_lo = ci_hi = None
        warns.append("all paired differences are equal: t test, d_z and bootstrap CI are undefined")
    else:
        dz = mean_d / sd_d
        tt = stats.ttest_rel(t, b)
        ci = tt.confidence_interval(confidence_level=1 - alpha)
        t_stat, t_p, ci_lo, ci_hi = float(tt.statistic), float(tt.pvalue), float(ci.low), float(ci.high)

    # --- Wilcoxon
    w_stat, w_p, w_method = signed_rank_test(d, zero_method=zero_method)
    if w_method.startswith("approx"):
        warns.append(f"Wilcoxon: zeros/ties with n={n} > {EXACT_ENUMERATION_MAX_N}: normal approximation used")

    n_pos, n_neg, n_zero = int((d > 0).sum()), int((d < 0).sum()), int((d == 0).sum())
    if n_zero:
        warns.append(f"{n_zero} zero paired difference(s)")

    # --- relative differences
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(b != 0, d / np.abs(b) * 100.0, np.nan)
    rel_list = tuple(_clean(x) for x in rel)
    if np.any(b == 0):
        warns.append("a baseline value is 0: relative difference undefined for that seed")
        rel_mean = None
    else:
        rel_mean = float(rel.mean())

    min_exact = 2.0 / 2.0**n
    if min_exact > alpha:
        warns.append(
            f"with n={n} pairs the smallest attainable two-sided exact signed-rank/sign-flip p is "
            f"{min_exact:.4g} > alpha={alpha}: those tests cannot reject at this n"
        )

    # --- BCa paired bootstrap of the mean difference
    if degenerate:
        boot_lo = boot_hi = mean_d
        boot_method = "degenerate (constant differences)"
    else:
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore")
            res = stats.bootstrap(
                (b, t),
                lambda x, y, axis=-1: np.mean(y - x, axis=axis),
                paired=True,
                vectorized=True,
                n_resamples=n_boot,
                confidence_level=1 - alpha,
                method="BCa",
                random_state=seed,
            )
        boot_lo, boot_hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
        boot_method = "BCa"
        if not (math.isfinite(boot_lo) and math.isfinite(boot_hi)):
            with _warnings.catch_warnings():
                _warnings.simplefilter("ignore")
                res = stats.bootstrap(
                    (b, t),
                    lambda x, y, axis=-1: np.mean(y - x, axis=axis),
                    paired=True,
                    vectorized=True,
                    n_resamples=n_boot,
                    confidence_level=1 - alpha,
                    method="percentile",
                    random_state=seed,
                )
            boot_lo, boot_hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
            boot_method = "percentile (BCa undefined)"
            warns.append("BCa bootstrap undefined for these data: percentile interval reported")
    if n < 10:
        warns.append(f"bootstrap CI with n={n} pairs is anti-conservative; read it with the t CI")

    # --- permutation, HL, effect sizes, power
    perm_p, perm_method = sign_flip_pvalue(d, seed=seed)
    hl, hl_lo, hl_hi, hl_cov = hodges_lehmann(d, alpha=alpha)
    if hl_cov < 1 - alpha - 1e-9:
        warns.append(
            f"Hodges-Lehmann CI: nominal {1 - alpha:.0%} not attainable at n={n}; "
            f"widest interval has coverage {hl_cov:.4f}"
        )
    g = None if dz is None else dz * hedges_correction(n - 1)
    sd_av = (sd_b + sd_t) / 2.0
    d_av = mean_d / sd_av if sd_av > 0 else None
    g_av = None if d_av is None else d_av * hedges_correction(2 * (n - 1))
    mdd = min_detectable_dz(n, power=power, alpha=alpha)
    pow_obs = None if dz is None else paired_t_power(abs(dz), n, alpha=alpha)
    n_req = None if dz is None else n_required(dz, power=power, alpha=alpha)

    return PairedResult(
        label_baseline=labels[0],
        label_treatment=labels[1],
        alpha=float(alpha),
        n=int(n),
        mean_baseline=float(b.mean()),
        sd_baseline=sd_b,
        mean_treatment=float(t.mean()),
        sd_treatment=sd_t,
        mean_diff=mean_d,
        sd_diff=sd_d,
        dz=_clean(dz),
        t_statistic=_clean(t_stat),
        t_pvalue=_clean(t_p),
        t_df=int(n - 1),
        ci_low=_clean(ci_lo),
        ci_high=_clean(ci_hi),
        wilcoxon_statistic=float(w_stat),
        wilcoxon_pvalue=float(w_p),
        wilcoxon_method=w_method,
        n_positive=n_pos,
        n_negative=n_neg,
        n_zero=n_zero,
        mean_relative_diff_pct=_clean(rel_mean),
        relative_mean_diff_pct=_clean(mean_d / abs(float(b.mean())) * 100.0 if b.mean() != 0 else None),
        min_exact_pvalue=float(min_exact),
        boot_ci_low=_clean(boot_lo),
        boot_ci_high=_clean(boot_hi),
        boot_method=boot_method,
        n_boot=int(n_boot),
        seed=int(seed),
        perm_pvalue=float(perm_p),
        perm_method=perm_method,
        hodges_lehmann=hl,
        hl_ci_low=hl_lo,
        hl_ci_high=hl_hi,
        hl_ci_coverage=hl_cov,
        hedges_g=_clean(g),
        d_av=_clean(d_av),
        hedges_g_av=_clean(g_av),
        min_detectable_dz=float(mdd),
        power_observed=_clean(pow_obs),
        n_required=n_req,
        differences=tuple(float(x) for x in d),
        relative_diff_pct=rel_list,
        warnings=tuple(warns),
    )


# ------------------------------------------------------------------------------------------ family
@dataclass(frozen=True)
class FamilyResult:
    """Paired comparisons of one declared family with Holm and BH adjustments of their p-values."""

    names: tuple[str, ...]
    results: dict[str, PairedResult]
    t_pvalues: tuple[float | None, ...]
    t_holm: tuple[float | None, ...]
    t_bh: tuple[float | None, ...]
    wilcoxon_pvalues: tuple[float, ...]
    wilcoxon_holm: tuple[float | None, ...]
    wilcoxon_bh: tuple[float | None, ...]
    perm_pvalues: tuple[float, ...]
    perm_holm: tuple[float | None, ...]
    perm_bh: tuple[float | None, ...]

    def to_dict(self) -> dict[str, Any]:
        comps = {}
        for i, name in enumerate(self.names):
            d = self.results[name].to_dict()
            d.update(
                t_pvalue_holm=self.t_holm[i],
                t_pvalue_bh=self.t_bh[i],
                wilcoxon_pvalue_holm=self.wilcoxon_holm[i],
                wilcoxon_pvalue_bh=self.wilcoxon_bh[i],
                perm_pvalue_holm=self.perm_holm[i],
                perm_pvalue_bh=self.perm_bh[i],
            )
            comps[name] = d
        return {"family": list(self.names), "corrections": ["holm", "benjamini_hochberg"], "comparisons": comps}


def _adj(p: Sequence[float | None]) -> tuple[tuple, tuple]:
    arr = np.array([np.nan if x is None else x for x in p], dtype=float)
    return tuple(_clean(x) for x in holm(arr)), tuple(_clean(x) for x in benjamini_hochberg(arr))


def compare_family(comparisons: Any, **kwargs: Any) -> FamilyResult:
    """Run :func:`paired_compare` on every member of a declared family and adjust across it.

    ``comparisons`` is either a mapping ``name -> (baseline, treatment)`` or a DataFrame in long form
    with columns ``comparison, baseline, treatment`` (rows of one comparison are its pairs, optionally
    ordered by a ``seed`` column).  ``kwargs`` go to :func:`paired_compare`.
    """
    pairs: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if isinstance(comparisons, Mapping):
        for name, val in comparisons.items():
            if len(val) != 2:
                raise ValueError(f"compare_family: comparison {name!r} must be (baseline, treatment)")
            pairs[str(name)] = (np.asarray(val[0], dtype=float), np.asarray(val[1], dtype=float))
    else:
        import pandas as pd  # local: pandas is slow to import; only a DataFrame input needs it

        if not isinstance(comparisons, pd.DataFrame):
            raise TypeError("compare_family: expected a mapping or a pandas DataFrame")
        need = {"comparison", "baseline", "treatment"}
        missing = need - set(comparisons.columns)
        if missing:
            raise ValueError(
                f"compare_family: DataFrame lacks column(s) {sorted(missing)}; has {list(comparisons.columns)}"
            )
        for name, grp in comparisons.groupby("comparison", sort=False):
            if "seed" in grp.columns:
                grp = grp.sort_values("seed")
            pairs[str(name)] = (grp["baseline"].to_numpy(float), grp["treatment"].to_numpy(float))
    if not pairs:
        raise ValueError("compare_family: empty family")
    results = {}
    for name, (b, t) in pairs.items():
        try:
            results[name] = paired_compare(b, t, **kwargs)
        except ValueError as e:
            raise ValueError(f"compare_family: comparison {name!r}: {e}") from None
    names = tuple(results)
    tp = tuple(results[k].t_pvalue for k in names)
    wp = tuple(results[k].wilcoxon_pvalue for k in names)
    pp = tuple(results[k].perm_pvalue for k in names)
    th, tb = _adj(tp)
    wh, wb = _adj(wp)
    ph, pb = _adj(pp)
    return FamilyResult(names, results, tp, th, tb, wp, wh, wb, pp, ph, pb)


# a moving-block bootstrap with fewer blocks than this in some clip repeats most of that clip's windows
# in every resample, which biases the resampled rho: its interval can miss rho itself (the quickstart's
# one validation clip, 48 windows in blocks of 30, gave E_lat [0.134, 0.392] around rho 0.105)
MIN_BOOTSTRAP_BLOCKS = 3


def bootstrap_warning(table: Any, what: str) -> str | None:
    """One line when a Spearman table's (a DataFrame's) block bootstrap had fewer than
    ``MIN_BOOTSTRAP_BLOCKS`` blocks in some clip (its ``blocks`` column); None otherwise, or when the
    table has no such column (tables stored before it existed)."""
    if table is None or "blocks" not in getattr(table, "columns", ()) or not len(table):
        return None
    vals = np.asarray(table["blocks"], dtype=float)
    if not np.isfinite(vals).any():
        return None
    b = int(np.nanmin(vals))
    if b >= MIN_BOOTSTRAP_BLOCKS:
        return None
    return (f"{what}: the block bootstrap had only {b} block(s) in a clip (fewer than {MIN_BOOTSTRAP_BLOCKS}); "
            f"its confidence intervals are unreliable and may not contain rho (more or longer validation clips, "
            f"or a shorter calibration.bootstrap_block)")
