"""analysis.replication on generated runs tables (two executions of the same keys)."""
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from analysis.replication import compare_executions, paired_spread


def _table(values: dict[tuple[str, int], float], stage: str = "powered") -> pd.DataFrame:
    rows = [{"stage": stage, "condition": c, "seed": s, "status": "done", "eval_return": v}
            for (c, s), v in values.items()]
    rows.append({"stage": stage, "condition": "baseline", "seed": 99, "status": "todo", "eval_return": np.nan})
    return pd.DataFrame(rows)


def test_two_executions_are_compared_run_by_run_and_seed_by_seed():
    a = {("baseline", 1): 10.0, ("sdo", 1): 11.0, ("baseline", 2): 20.0, ("sdo", 2): 19.0,
         ("baseline", 3): 30.0, ("sdo", 3): 33.0, ("baseline", 4): 5.0, ("sdo", 4): 5.0}
    b = {k: v + (1.0 if k[0] == "sdo" else 0.0) for k, v in a.items()}  # every sdo run +1 in b
    b[("baseline", 7)] = 1.0  # a seed only b has: left out
    r = compare_executions(_table(a), _table(b), stage="powered", label_a="x", label_b="y")
    assert (r.n_runs, r.n_seeds, r.seeds) == (8, 4, (1, 2, 3, 4))
    assert r.run_diff_mean == pytest.approx(0.5)
    assert r.run_diff_max_abs == pytest.approx(1.0)
    assert r.paired_diff_a == (1.0, -1.0, 3.0, 0.0)
    assert r.paired_diff_b == (2.0, 0.0, 4.0, 1.0)
    assert r.paired_diff_corr == pytest.approx(1.0)
    assert r.paired_diff_change_sd == pytest.approx(0.0)
    assert r.mean_diff_b - r.mean_diff_a == pytest.approx(1.0)


def test_seeds_whose_effect_does_not_survive_a_rerun_show_it():
    rng = np.random.default_rng(0)
    a, b = {}, {}
    for s in range(30):
        for c in ("baseline", "sdo"):
            a[(c, s)] = 100 + rng.normal(0, 5)
            b[(c, s)] = 100 + rng.normal(0, 5)  # an independent rerun: nothing of the seed survives
    r = compare_executions(_table(a), _table(b), stage="powered")
    assert abs(r.run_corr) < 0.4 and abs(r.paired_diff_corr) < 0.4
    assert r.paired_diff_change_sd > 6  # sqrt(4) * 5 = 10 in expectation


def test_bad_tables_are_refused_with_what_is_wrong(tmp_path):
    a = _table({("baseline", 1): 1.0, ("sdo", 1): 2.0})
    with pytest.raises(ValueError, match="fewer than two seeds"):
        compare_executions(a, a, stage="powered")
    dup = pd.concat([a, a])
    with pytest.raises(ValueError, match="seed 1 appears twice"):
        compare_executions(dup, a, stage="powered")
    with pytest.raises(ValueError, match=r"missing column\(s\) \['eval_return'\]"):
        compare_executions(a.drop(columns="eval_return"), a, stage="powered")
    # the CLI: one line, exit 2, nothing written
    pa = tmp_path / "a.csv"
    a.to_csv(pa, index=False)
    out = tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "analysis.replication", str(pa), str(tmp_path / "none.csv"),
                        "--stage", "powered", "--out", str(out)], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "none.csv" in p.stderr and not out.exists()


def test_cli_writes_the_comparison(tmp_path):
    a = {("baseline", s): float(s) for s in range(3)} | {("sdo", s): float(s) + 1 for s in range(3)}
    for name, vals in (("a", a), ("b", {k: v * 2 for k, v in a.items()})):
        _table(vals).to_csv(tmp_path / f"{name}.csv", index=False)
    out = tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "analysis.replication", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"),
                        "--stage", "powered", "--out", str(out)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    doc = json.loads(out.read_text())
    assert doc["n_seeds"] == 3 and doc["mean_diff_a"] == pytest.approx(1.0) and doc["mean_diff_b"] == pytest.approx(2.0)


def _curves(diff_by_seed: dict[int, float], steps=range(1, 21), metric="train/mimic_return") -> pd.DataFrame:
    """Baseline value = step + 10 * seed; sdo adds diff_by_seed[seed] from step 11 on."""
    rows = []
    for seed, d in diff_by_seed.items():
        for s in steps:
            base = float(s + 10 * seed)
            rows.append({"condition": "baseline", "seed": seed, "step": s * 100, "metric": metric, "value": base})
            rows.append({"condition": "sdo", "seed": seed, "step": s * 100, "metric": metric,
                         "value": base + (d if s > 10 else 0.0)})
            rows.append({"condition": "sdo", "seed": seed, "step": s * 100, "metric": "other", "value": 1e9})
    return pd.DataFrame(rows)


def test_paired_spread_follows_the_trailing_window():
    sp = paired_spread(_curves({0: 2.0, 1: -2.0, 2: 0.0}), window=5)
    # the first full window ends at step 500; arms agree until step 1000
    assert sp["step"].iloc[0] == 500.0 and (sp["n"] == 3).all()
    early = sp[sp["step"] <= 1000]
    assert np.allclose(early[["mean", "sd", "mean_abs"]].to_numpy(), 0.0)
    # at step 1300 three of the five window updates carry the difference: 2 * 3/5, -2 * 3/5, 0
    row = sp[sp["step"] == 1300].iloc[0]
    assert row["mean"] == pytest.approx(0.0) and row["sd"] == pytest.approx(1.2)
    assert row["mean_abs"] == pytest.approx(0.8)
    last = sp.iloc[-1]
    assert last["step"] == 2000.0 and last["sd"] == pytest.approx(2.0)


def test_paired_spread_needs_two_seeds_with_both_arms_and_checks_input():
    c = _curves({0: 1.0, 1: 1.0})
    one = c[~((c["seed"] == 1) & (c["condition"] == "sdo"))]
    assert len(paired_spread(one, window=3)) == 0
    with pytest.raises(ValueError, match="window"):
        paired_spread(c, window=0)
    with pytest.raises(ValueError, match="seed"):
        paired_spread(c.drop(columns=["seed"]))


def test_the_paired_spread_figure_leaves_out_a_tail_that_only_some_seeds_logged():
    from analysis.figures import fig_paired_spread

    c = _curves({0: 2.0, 1: -2.0, 2: 0.0})
    # seeds 0 and 1 trained 5 updates further than seed 2 (a stage cut while it wrote its checkpoints)
    more = c[c["seed"].isin([0, 1]) & (c["step"] > 1500)].copy()
    more["step"] = more["step"] + 500
    c = pd.concat([c, more[more["step"] > 2000]], ignore_index=True)
    sp = paired_spread(c, window=5)
    assert sp["step"].max() == 2500.0 and set(sp[sp["step"] > 2000]["n"]) == {2}
    fig = fig_paired_spread({"formal": sp}, window=5)
    line = fig.axes[0].get_lines()[0]
    assert float(max(line.get_xdata())) == 2000.0  # where all three seeds are logged
    assert line.get_label() == "formal (3 seeds)"
