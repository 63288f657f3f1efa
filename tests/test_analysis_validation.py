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


def _ls_rss(y: np.ndarray, X: np.ndarray) -> float:
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    return float(((y - X @ beta) ** 2).sum())


def test_a_seed_shared_by_every_cell_is_taken_out_as_a_block():
    # every seed shifts all cells alike (one PRNG stream, often one GPU); one cell is ahead by 1.5
    rng = np.random.default_rng(11)
    seed_shift = np.array([-3.0, 0.0, 3.0])
    keys = [(b, t) for b in (0.02, 0.05) for t in (0.5, 1.0)]
    ahead = {k: (1.5 if k == (0.05, 1.0) else 0.0) for k in keys}
    cells = {k: list(45.0 + ahead[k] + seed_shift + rng.normal(0, 0.3, 3)) for k in keys}
    res = sweep_summary(_rows(cells), PARAMS, stage="validation", n_perm=0)
    assert res.anova_p > 0.05  # the seeds' spread hides the cell
    assert res.blocked_p < 0.01 and res.friedman_p is not None
    # the same F from least squares: cells + seeds against seeds alone
    y = np.concatenate([cells[k] for k in keys])
    cell_x = np.kron(np.eye(4), np.ones((3, 1)))
    seed_x = np.tile(np.eye(3), (4, 1))
    rss_full = _ls_rss(y, np.hstack([cell_x, seed_x[:, 1:]]))
    rss_seed = _ls_rss(y, seed_x)
    f = ((rss_seed - rss_full) / 3) / (rss_full / 6)
    assert res.blocked_f == pytest.approx(f, rel=1e-9)
    assert res.blocked_p == pytest.approx(stats.f.sf(f, 3, 6), rel=1e-9)
    assert res.friedman_p == pytest.approx(stats.friedmanchisquare(*[cells[k] for k in keys]).pvalue)
    assert "with seed as a block F p =" in res.summary() and "Friedman p =" in res.summary()
    # cells with different seeds have no shared block: no blocked test
    uneven = _rows(cells)
    uneven = uneven[~((uneven["beta"] == 0.02) & (uneven["tau_distance"] == 0.5) & (uneven["seed"] == 2))]
    res2 = sweep_summary(uneven, PARAMS, stage="validation", n_perm=0)
    assert res2.blocked_p is None and res2.friedman_p is None and "as a block" not in res2.summary()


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
