"""Paired-statistics engine: against scipy, the paper's Table 5, hand examples."""
import itertools
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from analysis.stats import (
    benjamini_hochberg,
    compare_family,
    hedges_correction,
    hodges_lehmann,
    holm,
    min_detectable_dz,
    n_required,
    paired_compare,
    paired_t_power,
    sign_flip_pvalue,
    signed_rank_null,
    signed_rank_test,
)

PAPER_BASE = [16.3528, 16.5289, 16.4688, 16.4242, 16.4235]
PAPER_SDO = [16.8431, 17.2013, 16.6404, 17.3709, 16.5400]


def test_analysis_imports_no_jax_or_mujoco():
    code = (
        "import sys, analysis, analysis.stats, analysis.figures, analysis.tables, analysis.report, analysis.cli;"
        "bad=[m for m in ('jax','mujoco','sdo.model','sdo.control','sdo.prior','torch') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_paper_table5():
    r = paired_compare(PAPER_BASE, PAPER_SDO, n_boot=2000)
    assert r.n == 5
    assert r.mean_baseline == pytest.approx(16.4396, abs=5e-5)
    assert r.mean_treatment == pytest.approx(16.9191, abs=5e-5)
    assert r.sd_baseline == pytest.approx(0.0649, abs=5e-5)
    assert r.sd_treatment == pytest.approx(0.3574, abs=5e-5)
    assert r.mean_diff == pytest.approx(0.4795, abs=5e-5)
    assert r.sd_diff == pytest.approx(0.3472, abs=5e-5)
    assert r.dz == pytest.approx(1.381, abs=5e-4)
    assert r.t_pvalue == pytest.approx(0.0366, abs=5e-5)
    assert r.ci_low == pytest.approx(0.048, abs=5e-4)
    assert r.ci_high == pytest.approx(0.911, abs=5e-4)
    assert r.wilcoxon_pvalue == pytest.approx(0.0625, abs=1e-12)
    assert r.wilcoxon_method == "exact"
    assert r.wilcoxon_statistic == 0.0
    assert (r.n_positive, r.n_negative, r.n_zero) == (5, 0, 0)
    # Table 5 per-seed relative differences and its mean row (+2.917 % = mean diff / mean baseline)
    assert np.allclose(r.relative_diff_pct, [2.998, 4.068, 1.042, 5.764, 0.709], atol=5e-4)
    assert r.relative_mean_diff_pct == pytest.approx(2.917, abs=5e-4)
    assert r.mean_relative_diff_pct == pytest.approx(np.mean(r.relative_diff_pct))
    assert r.mean_relative_diff_pct == pytest.approx(2.917, abs=2e-3)
    assert r.min_exact_pvalue == 0.0625
    assert any("0.0625 > alpha" in w for w in r.warnings)
    assert r.perm_pvalue == pytest.approx(0.0625)
    json.dumps(r.to_dict())  # serialisable


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_against_scipy_random(seed):
    rng = np.random.default_rng(seed)
    for n in (5, 8, 13, 21, 30):
        b = rng.normal(10, 1, n)
        t = b + rng.normal(0.3, 0.8, n)
        r = paired_compare(b, t, n_boot=500, seed=seed)
        tt = stats.ttest_rel(t, b)
        ci = tt.confidence_interval()
        d = t - b
        assert r.t_statistic == pytest.approx(tt.statistic, rel=1e-12)
        assert r.t_pvalue == pytest.approx(tt.pvalue, rel=1e-12)
        assert (r.ci_low, r.ci_high) == pytest.approx((ci.low, ci.high), rel=1e-12)
        assert r.mean_diff == pytest.approx(d.mean())
        assert r.sd_diff == pytest.approx(d.std(ddof=1))
        assert r.dz == pytest.approx(d.mean() / d.std(ddof=1))
        w = stats.wilcoxon(t, b, method="exact")
        assert r.wilcoxon_method == "exact"
        assert r.wilcoxon_statistic == pytest.approx(w.statistic)
        assert r.wilcoxon_pvalue == pytest.approx(w.pvalue, rel=1e-10)
        assert r.n_positive == int((d > 0).sum())
        assert r.hodges_lehmann == pytest.approx(
            np.median([(d[i] + d[j]) / 2 for i in range(n) for j in range(i, n)])
        )
        assert r.perm_method == ("exact" if n <= 20 else "monte-carlo (100000)")


def test_exact_wilcoxon_n5_all_positive():
    stat, p, method = signed_rank_test([0.1, 0.2, 0.3, 0.4, 0.5])
    assert (stat, method) == (0.0, "exact")
    assert p == pytest.approx(0.0625)
    stat, p, _ = signed_rank_test([-0.1, -0.2, -0.3, -0.4, -0.5])
    assert p == pytest.approx(0.0625)


def _brute_force_signed_rank(d, zero_method="wilcox"):
    d = np.asarray(d, float)
    if zero_method == "wilcox":
        d = d[d != 0]
        ranks = stats.rankdata(np.abs(d))
    else:
        ranks = stats.rankdata(np.abs(d))[d != 0]
        d = d[d != 0]
    obs = ranks[d > 0].sum()
    vals = np.array([sum(r for r, s in zip(ranks, signs) if s) for signs in itertools.product([0, 1], repeat=len(ranks))])
    return min(1.0, 2 * min(np.mean(vals <= obs + 1e-9), np.mean(vals >= obs - 1e-9)))


def test_wilcoxon_ties_and_zeros_enumeration():
    d_ties = np.array([0.5, 0.5, 1.0, -0.25, 2.0, 2.0, 3.0])
    stat, p, method = signed_rank_test(d_ties)
    assert method == "exact-enumeration (ties)"
    assert p == pytest.approx(_brute_force_signed_rank(d_ties))
    # scipy's permutation method (exact at this n) agrees
    sp = stats.wilcoxon(d_ties, method=stats.PermutationMethod(n_resamples=10**6)).pvalue
    assert p == pytest.approx(sp)
    d_zero = np.array([0.0, 0.3, 0.7, -0.1, 1.2, 0.0, 0.9])
    stat, p, method = signed_rank_test(d_zero)
    assert method == "exact-enumeration (zeros: wilcox)"
    assert p == pytest.approx(_brute_force_signed_rank(d_zero))
    stat_p, p_p, method_p = signed_rank_test(d_zero, zero_method="pratt")
    assert method_p == "exact-enumeration (zeros: pratt)"
    assert p_p == pytest.approx(_brute_force_signed_rank(d_zero, "pratt"))
    # via paired_compare: method recorded, zero counted and warned
    b = np.ones(7)
    r = paired_compare(b, b + d_zero, n_boot=300)
    assert r.wilcoxon_method == "exact-enumeration (zeros: wilcox)"
    assert r.n_zero == 2 and any("zero paired" in w for w in r.warnings)
    # large n with ties falls back to the normal approximation and says so
    d_big = np.round(np.random.default_rng(0).normal(0.2, 1, 40), 1)
    _, p_big, m_big = signed_rank_test(d_big)
    assert m_big.startswith("approx")
    assert p_big == pytest.approx(stats.wilcoxon(d_big, method="asymptotic", correction=False).pvalue, rel=1e-6)


def test_signed_rank_null_matches_scipy_distribution():
    support, probs = signed_rank_null(np.arange(1, 9))
    assert probs.sum() == pytest.approx(1.0)
    assert probs[0] == pytest.approx(1 / 256)
    assert support[-1] == 36


def test_degenerate_constant_differences():
    b = np.array([1.0, 2.0, 3.0, 4.0])
    r = paired_compare(b, b + 0.5, n_boot=200)
    assert r.dz is None and r.t_pvalue is None
    assert r.boot_ci_low == r.boot_ci_high == pytest.approx(0.5)
    assert r.wilcoxon_method == "exact-enumeration (ties)"
    r0 = paired_compare(b, b.copy(), n_boot=200)
    assert r0.wilcoxon_pvalue == 1.0 and r0.wilcoxon_method.startswith("degenerate")
    json.dumps(r0.to_dict())


def test_bad_input():
    with pytest.raises(ValueError, match="unequal pairs"):
        paired_compare([1, 2, 3], [1, 2])
    with pytest.raises(ValueError, match="at least 2"):
        paired_compare([1], [2])
    with pytest.raises(ValueError, match="pair index 1"):
        paired_compare([1, np.nan, 3], [1, 2, 3])


def test_bootstrap_reproducible_with_seed():
    rng = np.random.default_rng(5)
    b = rng.normal(0, 1, 12)
    t = b + rng.normal(0.4, 1, 12)
    r1 = paired_compare(b, t, n_boot=2000, seed=7)
    r2 = paired_compare(b, t, n_boot=2000, seed=7)
    r3 = paired_compare(b, t, n_boot=2000, seed=8)
    assert r1.boot_method == "BCa"
    assert (r1.boot_ci_low, r1.boot_ci_high) == (r2.boot_ci_low, r2.boot_ci_high)
    assert (r1.boot_ci_low, r1.boot_ci_high) != (r3.boot_ci_low, r3.boot_ci_high)
    assert r1.boot_ci_low < r1.mean_diff < r1.boot_ci_high


def test_holm_hand_example():
    p = [0.01, 0.04, 0.03, 0.005]
    # sorted 0.005,0.01,0.03,0.04 -> 0.02, 0.03, 0.06, 0.06 (monotone)
    assert np.allclose(holm(p), [0.03, 0.06, 0.06, 0.02])
    assert np.allclose(holm([0.5, 0.9]), [1.0, 1.0])  # monotonicity carries 1.0 forward
    assert np.allclose(holm([0.02, 0.9]), [0.04, 0.9])
    out = holm([0.01, np.nan, 0.02])
    assert np.isnan(out[1]) and np.allclose(out[[0, 2]], [0.02, 0.02])


def test_bh_hand_example():
    p = [0.01, 0.04, 0.03, 0.005]
    # sorted 0.005,0.01,0.03,0.04 -> 4p/i = 0.02, 0.02, 0.04, 0.04
    assert np.allclose(benjamini_hochberg(p), [0.02, 0.04, 0.04, 0.02])
    assert np.allclose(benjamini_hochberg([0.02, 0.8, 0.03]), [0.045, 0.8, 0.045])
    with pytest.raises(ValueError):
        benjamini_hochberg([1.2])


def test_hodges_lehmann_hand_example():
    d = [1.0, 2.0, 4.0]
    # Walsh averages: 1, 1.5, 2.5, 2, 3, 4 -> median of sorted [1,1.5,2,2.5,3,4] = 2.25
    est, lo, hi, cov = hodges_lehmann(d)
    assert est == pytest.approx(2.25)
    assert (lo, hi) == (1.0, 4.0)
    assert cov == pytest.approx(1 - 2 / 8)
    # n = 10, alpha 0.05: the critical k is 9 (P(T+ <= 8) = 0.0244 <= 0.025 < P(T+ <= 9))
    d10 = np.arange(1.0, 11.0)
    est, lo, hi, cov = hodges_lehmann(d10)
    walsh = np.sort([(d10[i] + d10[j]) / 2 for i in range(10) for j in range(i, 10)])
    assert est == pytest.approx(5.5)
    assert (lo, hi) == (walsh[8], walsh[55 - 9])
    assert cov == pytest.approx(1 - 2 * 25 / 1024)


def test_sign_flip_exact_and_mc():
    p, m = sign_flip_pvalue([1.0, 2.0, 3.0])
    assert m == "exact" and p == pytest.approx(2 / 8)
    p, m = sign_flip_pvalue([1.0, -1.0, 2.0, -2.0])
    assert p == pytest.approx(1.0)
    rng = np.random.default_rng(1)
    d = rng.normal(0.5, 1, 25)
    p1, m1 = sign_flip_pvalue(d, n_mc=20000, seed=3)
    p2, _ = sign_flip_pvalue(d, n_mc=20000, seed=3)
    assert m1.startswith("monte-carlo") and p1 == p2
    ref = stats.permutation_test((d,), np.mean, permutation_type="samples", n_resamples=20000, rng=0).pvalue
    assert p1 == pytest.approx(ref, abs=0.01)


def test_power_sanity():
    mdd5 = min_detectable_dz(5)
    assert 1.5 <= mdd5 <= 1.7
    assert paired_t_power(mdd5, 5) == pytest.approx(0.8, abs=1e-6)
    assert min_detectable_dz(30) < min_detectable_dz(10) < mdd5
    assert paired_t_power(0.0, 10) == pytest.approx(0.05, abs=1e-9)
    n = n_required(1.381)
    assert paired_t_power(1.381, n) >= 0.8 > paired_t_power(1.381, n - 1)
    assert n_required(0.0) is None
    assert n_required(0.5) in range(33, 36)  # textbook: 34 pairs for d_z=0.5 at 80 %


def test_hedges_g():
    assert hedges_correction(4) == pytest.approx(0.7979, abs=1e-4)
    assert hedges_correction(100) == pytest.approx(1 - 3 / (4 * 100 - 1), abs=1e-5)
    r = paired_compare(PAPER_BASE, PAPER_SDO, n_boot=200)
    assert r.hedges_g == pytest.approx(r.dz * hedges_correction(4))


def test_compare_family_dict_and_dataframe():
    rng = np.random.default_rng(2)
    fam = {
        "return": (PAPER_BASE, PAPER_SDO),
        "episode_length": (rng.normal(125.75, 2.2, 5), rng.normal(134.6, 1.3, 5)),
    }
    f = compare_family(fam, n_boot=300)
    assert f.names == ("return", "episode_length")
    tp = np.array(f.t_pvalues)
    assert np.allclose(f.t_holm, holm(tp)) and np.allclose(f.t_bh, benjamini_hochberg(tp))
    d = f.to_dict()
    assert d["comparisons"]["return"]["t_pvalue_holm"] == pytest.approx(holm(tp)[0])
    json.dumps(d)
    rows = []
    for name, (b, t) in fam.items():
        for s, (x, y) in enumerate(zip(b, t)):
            rows.append(dict(comparison=name, seed=s, baseline=x, treatment=y))
    f2 = compare_family(pd.DataFrame(rows), n_boot=300)
    assert f2.t_pvalues == pytest.approx(f.t_pvalues)
    with pytest.raises(ValueError, match="comparison 'x'"):
        compare_family({"x": ([1.0], [2.0])})


def test_min_detectable_dz_at_two_pairs_is_finite():
    # scipy's noncentral t is NaN at df = 1 for large noncentrality; the power falls back to quadrature
    from analysis.stats import min_detectable_dz, paired_t_power

    dz = min_detectable_dz(2)
    assert 11.0 < dz < 12.0
    assert abs(paired_t_power(dz, 2) - 0.8) < 1e-6
