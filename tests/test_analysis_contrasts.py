"""Two formal-kind stages' paired effects side by side (analysis.replication.contrast_stages), and the
report's table of every pair with the same budget."""
import dataclasses

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from analysis.replication import contrast_stages, stage_contrasts
from analysis.report import StudyTables, build_report
from test_analysis_powered import powered_rows
from test_analysis_synth import synth_tables


def _stage(stage: str, diffs, *, budget: int = 500, bonus: float | None = None) -> pd.DataFrame:
    rows = []
    for s, d in enumerate(diffs):
        b = 100.0 + 3.0 * s
        for cond, ret in (("baseline", b), ("sdo", b + d)):
            rows.append(dict(stage=stage, kind="formal", condition=cond, seed=s, status="done",
                             total_timesteps=budget, eval_return=ret, eval_episode_length=ret / 2,
                             train_sdo_bonus_final=(bonus if cond == "sdo" else 0.0)))
    return pd.DataFrame(rows)


def test_a_shift_beyond_every_split_has_the_smallest_exact_pvalue():
    runs = pd.concat([_stage("aa", [0.0, 1.0, 2.0, 3.0, 4.0], bonus=1e-12),
                      _stage("live", [10.0, 11.0, 12.0, 13.0, 14.0], bonus=1e-5)])
    c = contrast_stages(runs, "aa", "live")
    assert c.perm_method == "exact" and (c.n_a, c.n_b) == (5, 5)
    # of the C(10, 5) = 252 splits only this one and its mirror are as extreme
    assert c.perm_pvalue == pytest.approx(2 / 252)
    assert c.mean_diff == pytest.approx(10.0) and c.sd_a == pytest.approx(c.sd_b)
    ref = stats.ttest_ind([10, 11, 12, 13, 14], [0, 1, 2, 3, 4], equal_var=False)
    assert c.welch_t == pytest.approx(ref.statistic) and c.welch_pvalue == pytest.approx(ref.pvalue)
    assert c.spread_pvalue == pytest.approx(1.0)
    assert c.bonus_a == pytest.approx(1e-12) and c.bonus_b == pytest.approx(1e-5)


def test_the_same_differences_in_both_stages_are_no_contrast():
    d = [-3.0, 1.0, 0.5, 2.0, -1.5]
    c = contrast_stages(pd.concat([_stage("a", d), _stage("b", d)]), "a", "b")
    assert c.mean_diff == pytest.approx(0.0) and c.perm_pvalue == pytest.approx(1.0)


def test_a_wider_spread_is_seen_by_the_spread_test():
    rng = np.random.default_rng(0)
    c = contrast_stages(pd.concat([_stage("a", rng.normal(0, 1, 24)), _stage("b", rng.normal(0, 10, 24))]), "a", "b")
    assert c.perm_method.startswith("monte carlo") and c.spread_pvalue < 0.01 and c.sd_b > 3 * c.sd_a


def test_contrasts_check_their_input():
    runs = pd.concat([_stage("a", [1.0, 2.0]), _stage("b", [1.0, 2.0, 3.0])])
    with pytest.raises(ValueError, match="a: 2 paired seed"):
        contrast_stages(runs, "a", "b")
    with pytest.raises(ValueError, match="missing column"):
        contrast_stages(runs.drop(columns=["status"]), "a", "b")
    dup = pd.concat([_stage("a", [1.0, 2.0, 3.0]), _stage("a", [1.0]), _stage("b", [1.0, 2.0, 3.0])])
    with pytest.raises(ValueError, match="twice"):
        contrast_stages(dup, "a", "b")


def test_only_stages_of_one_budget_are_contrasted():
    runs = pd.concat([_stage("a", [1.0, 2.0, 3.0]), _stage("b", [0.0, 1.0, 5.0]),
                      _stage("c", [9.0, 9.0, 9.5], budget=9000)])
    t = stage_contrasts(runs, ["a", "b", "c"])
    assert list(zip(t["stage_a"], t["stage_b"], t["endpoint"])) == [
        ("a", "b", "eval_return"), ("a", "b", "eval_episode_length")]


def test_the_report_tables_two_stages_of_one_budget(tmp_path):
    base = synth_tables(0, n_formal=3).runs
    budget = int(base.loc[base["stage"] == "formal", "total_timesteps"].iloc[0])
    other = powered_rows(n=6, stage="formal_live")
    other["total_timesteps"] = budget
    st = StudyTables(runs=pd.concat([base, other], ignore_index=True))
    res = build_report(st, tmp_path / "r", study="demo", provenance={}, n_boot=200)
    t = pd.read_csv(res.out_dir / "tables" / "table_stage_contrasts.csv")
    row = t[t["endpoint"] == "eval_return"].iloc[0]
    assert (row["stage_a"], row["stage_b"], row["n_a"], row["n_b"]) == ("formal", "formal_live", 3, 6)
    alone = build_report(dataclasses.replace(st, runs=base), tmp_path / "alone", study="demo", provenance={}, n_boot=200)
    assert not (alone.out_dir / "tables" / "table_stage_contrasts.csv").exists()
