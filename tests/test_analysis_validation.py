"""analysis.validation: can a validation sweep choose? (Sec. 4.3; issue 19, item 4: cells that differ by
more than seed noise, with their intervals shown)."""
from types import SimpleNamespace as NS

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from analysis.headline import build_headline
from analysis.validation import cells_frame, resolvable_gap, sweep_summary

PARAMS = ["beta", "tau_distance"]


def _rows(cells: dict[tuple, list[float]], stage="validation") -> pd.DataFrame:
    out = []
    for (beta, tau), xs in cells.items():
        for seed, x in enumerate(xs):
            out.append({"stage": stage, "kind": "validation", "condition": "sdo", "seed": seed, "status": "done",
                        "beta": beta, "tau_distance": tau, "eval_return": x})
    return pd.DataFrame(out)


def test_cells_far_apart_are_told_apart_and_the_pick_is_stable():
    cells = {(0.05, 4.0): [10.0, 11.0, 12.0], (0.05, 16.0): [20.0, 21.5, 19.0], (0.1, 4.0): [0.0, 1.0, -1.0]}
    res = sweep_summary(_rows(cells), PARAMS, stage="validation")
    assert res.picked == {"beta": 0.05, "tau_distance": 16.0} and res.picked_mean == pytest.approx(20.1666667)
    f = stats.f_oneway(*[np.array(v) for v in cells.values()])
    k = stats.kruskal(*[np.array(v) for v in cells.values()])
    assert res.anova_f == pytest.approx(f.statistic) and res.anova_p == pytest.approx(f.pvalue) and res.anova_p < 1e-4
    assert res.kruskal_p == pytest.approx(k.pvalue)
    assert res.pick_stability == 1.0  # no resample of these seeds lets another cell win
    # dealt to the cells at random, these returns rarely give a pick that no resample moves
    assert res.null_stability < 0.7 and res.stability_p < 0.05 and res.n_perm == 200
    c = res.cells[1]
    lo, hi = stats.t.interval(0.95, 2, loc=np.mean(cells[(0.05, 16.0)]), scale=stats.sem(cells[(0.05, 16.0)]))
    assert (c.ci_low, c.ci_high) == (pytest.approx(lo), pytest.approx(hi))
    pooled = np.sqrt(np.mean([np.var(v, ddof=1) for v in cells.values()]))  # equal n: mean of variances
    assert res.seed_sd == pytest.approx(pooled)
    df = cells_frame(res)
    assert list(df["mean"]) == sorted(df["mean"], reverse=True) and df["picked"].sum() == 1
    assert bool(df.loc[0, "picked"]) and df.loc[0, "tau_distance"] == 16.0


def test_cells_within_seed_noise_are_not_and_the_pick_is_near_a_draw():
    rng = np.random.default_rng(3)
    cells = {(b, t): list(rng.normal(45.0, 1.0, 3)) for b in (0.02, 0.05, 0.1) for t in (0.5, 1.0)}
    res = sweep_summary(_rows(cells), PARAMS, stage="validation", n_boot=4000, seed=1)
    assert res.anova_p > 0.05 and res.kruskal_p > 0.05
    assert 1 / 6 <= res.pick_stability < 0.8
    again = sweep_summary(_rows(cells).sample(frac=1.0, random_state=2), PARAMS, stage="validation",
                          n_boot=4000, seed=1)
    assert again == res  # seeded, and the rows' order changes nothing
    assert "6 cells (3 seed(s) a cell)" in res.summary() and "with the cells shuffled" in res.summary()
    assert res.stability_p > 0.05  # as stable as returns dealt to the cells at random


def test_the_shuffled_reference_exceeds_chance_where_cells_have_two_seeds():
    # the winner's curse: with two seeds a cell, the best observed cell keeps its place in many
    # resamples of its own seeds even when every cell is the same, so 1 / cells is too low a reference
    rng = np.random.default_rng(7)
    cells = {(b, t): list(rng.normal(45.0, 0.7, 2)) for b in (0.02, 0.05, 0.1, 0.2) for t in (0.5, 1.0, 2.0, 4.0)}
    res = sweep_summary(_rows(cells), PARAMS, stage="validation", n_boot=2000, n_perm=100, n_boot_perm=1000)
    assert res.null_stability > 3 / len(cells)
    assert 0 < res.stability_p <= 1 and res.pick_stability is not None
    assert sweep_summary(_rows(cells), PARAMS, stage="validation", n_perm=0).null_stability is None


def test_one_seed_a_cell_gives_means_but_no_interval_test_or_stability():
    cells = {(0.05, 0.5): [45.0], (0.05, 1.0): [47.0], (0.1, 1.0): [47.0]}
    res = sweep_summary(_rows(cells), PARAMS, stage="validation")
    assert res.picked == {"beta": 0.05, "tau_distance": 1.0}  # a tie: the first in sorted parameter order
    assert all(c.sd is None and c.ci_low is None for c in res.cells)
    assert res.anova_p is None and res.kruskal_p is None and res.pick_stability is None and res.seed_sd is None
    assert res.between_sd == pytest.approx(np.std([45.0, 47.0, 47.0], ddof=1))
    assert "no test" in res.summary()


def test_the_resolvable_gap_is_the_margin_the_rule_picks_at_the_stated_power():
    # two cells: the pick is right when the difference of two means (sd * sqrt(2 / n)) is positive
    assert resolvable_gap(1.0, 1, 2) == pytest.approx(stats.norm.ppf(0.8) * np.sqrt(2), rel=1e-7)
    assert resolvable_gap(2.0, 4, 2, power=0.9) == pytest.approx(stats.norm.ppf(0.9) * np.sqrt(2), rel=1e-7)
    # 24 cells of 3 seeds: simulated sweeps with one cell ahead by the gap pick it 80 % of the time
    gap = resolvable_gap(0.65, 3, 24)
    rng = np.random.default_rng(0)
    means = rng.normal(0.0, 0.65 / np.sqrt(3), (40_000, 24))
    means[:, 5] += gap
    assert np.mean(means.argmax(axis=1) == 5) == pytest.approx(0.8, abs=0.01)
    means[:, 5] -= gap / 2
    assert np.mean(means.argmax(axis=1) == 5) < 0.6  # half the gap: picked far less often
    assert resolvable_gap(0.65, 12, 24) == pytest.approx(gap / 2, rel=1e-6)  # four times the seeds halve it
    assert resolvable_gap(0.65, 3, 72) > gap  # more cells to beat need a larger margin
    for bad in ({"seed_sd": 0.0}, {"n": 0}, {"cells": 1}, {"power": 0.01}, {"power": 1.0}):
        args = {"seed_sd": 1.0, "n": 3, "cells": 24, **bad}
        with pytest.raises(ValueError, match=next(iter(bad))):
            resolvable_gap(**args)
    cells = {(b, t): [45.0 + i * 0.1 + s for s in (-0.5, 0.0, 0.5)]
             for i, (b, t) in enumerate((b, t) for b in (0.02, 0.05) for t in (0.5, 1.0))}
    res = sweep_summary(_rows(cells), PARAMS, stage="validation", n_perm=0)
    assert res.resolvable_gap == pytest.approx(resolvable_gap(0.5, 3, 4))
    assert f"beats the rest by {res.resolvable_gap:.3g}" in res.summary() and "at 3 seeds a cell" in res.summary()


def test_bad_input_is_refused():
    rows = _rows({(0.05, 4.0): [1.0, 2.0]})
    with pytest.raises(ValueError, match="alpha"):
        sweep_summary(rows, PARAMS, stage="v", alpha=1.5)
    with pytest.raises(ValueError, match=r"no column\(s\) \['lambda_ref'\]"):
        sweep_summary(rows, ["lambda_ref"], stage="v")


def test_the_headline_says_whether_each_sweep_can_choose():
    a = _rows({(0.05, 4.0): [46.0, 45.0, 47.0], (0.05, 16.0): [45.5, 44.0, 46.5]}, stage="validation_live")
    b = _rows({(0.05, 0.5): [44.6], (0.1, 1.0): [47.1]}, stage="validation")
    head = build_headline(NS(runs=pd.concat([a, b], ignore_index=True), stages=None), "t")
    lines = [x for x in head.lines if x.startswith("validation cells")]
    assert lines[0].startswith("validation cells (validation_live): 2 cells (3 seed(s) a cell)") and "F p =" in lines[0]
    assert lines[1].startswith("validation cells (validation): 2 cells (1 seed(s) a cell)") and "no test" in lines[1]
