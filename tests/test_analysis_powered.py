"""A second formal-kind stage (issue 19's powered study): its own section, paired_<stage>.json, power
table and headline line, never pooled with the formal stage."""
import dataclasses
import html
import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from analysis.headline import PAPER, build_headline, formal_stages
from analysis.report import StudyTables, build_report
from analysis.stats import min_detectable_dz, n_required, paired_t_power
from test_analysis_synth import synth_tables

NB = 500  # bootstrap resamples in tests
N_POWERED = 16
SHIFT = 0.3  # the powered stage's true sdo - baseline shift of eval return


def powered_rows(n: int = N_POWERED, seed: int = 7, stage: str = "powered") -> pd.DataFrame:
    """A formal-kind stage of ``n`` paired seeds at a smaller budget, sdo = baseline + SHIFT + noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n):
        b = 12.0 + rng.normal(0, 0.5)
        length = 110 + rng.normal(0, 3)
        sdo = (b + SHIFT + rng.normal(0, 0.25), length + 2 + rng.normal(0, 2))
        for cond, ret, ln in (("baseline", b, length), ("sdo", *sdo)):
            rows.append(dict(stage=stage, kind="formal", condition=cond, seed=s, run_key=f"{stage}-{cond}-{s}",
                             status="done", total_timesteps=500, eval_return=ret, eval_episode_length=ln))
    return pd.DataFrame(rows)


def with_powered(st: StudyTables, powered: pd.DataFrame) -> StudyTables:
    return dataclasses.replace(st, runs=pd.concat([st.runs, powered], ignore_index=True))


def _diff(powered: pd.DataFrame, col: str) -> np.ndarray:
    w = powered.pivot(index="seed", columns="condition", values=col).sort_index()
    return (w["sdo"] - w["baseline"]).to_numpy(float)


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    """A formal stage of 3 seeds with and without a powered stage of 16 (runs only: few figures)."""
    base = StudyTables(runs=synth_tables(0, n_formal=3).runs)
    pw = powered_rows()
    root = tmp_path_factory.mktemp("powered")
    without = build_report(base, root / "without", study="demo", provenance={}, n_boot=NB)
    withp = build_report(with_powered(base, pw), root / "with", study="demo", provenance={}, n_boot=NB)
    return base, pw, without, withp


def test_powered_paired_json(reports):
    _, pw, _, res = reports
    p = json.loads((res.out_dir / "paired_powered.json").read_text())
    assert p["available"] and p["stage"] == "powered" and p["family"] == ["return", "episode_length"]
    assert res.paired_stages["powered"]["available"]
    ret, eln = p["comparisons"]["return"], p["comparisons"]["episode_length"]
    d = _diff(pw, "eval_return")
    assert ret["n"] == N_POWERED and ret["seeds"] == list(range(N_POWERED))
    assert ret["mean_diff"] == pytest.approx(float(d.mean()), rel=1e-12)
    assert ret["dz"] == pytest.approx(float(d.mean() / d.std(ddof=1)), rel=1e-12)
    assert 0.2 < ret["mean_diff"] < 0.4  # the known shift of 0.3
    assert eln["mean_diff"] == pytest.approx(float(_diff(pw, "eval_episode_length").mean()), rel=1e-12)
    assert ret["wilcoxon_method"] == "exact"
    for k in ("t_pvalue", "wilcoxon_pvalue", "perm_pvalue"):
        for c in (ret, eln):
            assert c[f"{k}_holm"] >= c[k]
        # family of two: Holm of the smaller p is twice it
        lo = min((ret, eln), key=lambda c: c[k])
        assert lo[f"{k}_holm"] == pytest.approx(min(1.0, 2 * lo[k]))
    t = stats.ttest_1samp(d, 0.0)
    assert ret["t_statistic"] == pytest.approx(float(t.statistic))
    assert ret["t_pvalue"] == pytest.approx(float(t.pvalue))
    assert ret["t_pvalue"] < 0.01 and ret["t_pvalue_holm"] < 0.05  # 16 seeds see the shift, after Holm too


def test_powered_power_numbers(reports):
    _, pw, _, res = reports
    p = json.loads((res.out_dir / "paired_powered.json").read_text())
    power = p["power"]
    dz = p["comparisons"]["return"]["dz"]
    assert power["n"] == N_POWERED and power["endpoint"] == "return" and power["alpha"] == 0.05
    assert power["min_detectable_dz"] == pytest.approx(min_detectable_dz(N_POWERED))
    assert power["min_detectable_dz"] == pytest.approx(0.7495, abs=5e-4)
    # independently: the noncentral t at that d_z gives 80 % power
    tc, ncp = stats.t.ppf(0.975, N_POWERED - 1), power["min_detectable_dz"] * np.sqrt(N_POWERED)
    got = stats.nct.sf(tc, N_POWERED - 1, ncp) + stats.nct.cdf(-tc, N_POWERED - 1, ncp)
    assert got == pytest.approx(0.8, abs=1e-6)
    assert power["observed"]["dz"] == dz
    assert power["observed"]["power"] == pytest.approx(paired_t_power(abs(dz), N_POWERED))
    assert power["observed"]["n_required"] == n_required(dz)
    assert power["paper"]["dz"] == PAPER["dz"] == 1.381
    assert power["paper"]["power"] == pytest.approx(paired_t_power(1.381, N_POWERED))
    assert power["paper"]["power"] > 0.99
    assert power["paper"]["n_required"] == n_required(1.381) == 7
    table = pd.read_csv(res.out_dir / "tables" / "table_power_powered.csv")
    assert list(table["effect"]) == ["observed (eval return)", "paper (Sec. 5.3)"]
    assert list(table["pairs"]) == [N_POWERED, N_POWERED]
    assert list(table["pairs_for_power"]) == [n_required(dz), 7]
    assert table["dz"].tolist() == pytest.approx([dz, 1.381])
    page = html.unescape((res.out_dir / "index.html").read_text())
    assert (f"With {N_POWERED} pairs the two-sided paired t test (α = 0.05) detects d_z ≥ 0.749 with 80 % power. "
            f"The observed d_z of eval return is {dz:.3g}: power {power['observed']['power']:.2f} at these pairs, "
            f"{n_required(dz)} pairs for 80 %. The paper's d_z = 1.381: power 1.00, 7 pairs for 80 %.") in page


def test_formal_unchanged_by_the_powered_stage(reports):
    _, _, without, withp = reports
    a, b = without.out_dir, withp.out_dir
    assert (a / "paired.json").read_bytes() == (b / "paired.json").read_bytes()
    formal = json.loads((b / "paired.json").read_text())
    assert formal["comparisons"]["return"]["n"] == 3 and formal["comparisons"]["return"]["seeds"] == [0, 1, 2]
    for t in ("table5_return.csv", "table5_episode_length.md"):
        assert (a / "tables" / t).read_bytes() == (b / "tables" / t).read_bytes()
    ma = json.loads((a / "manifest.json").read_text())["artifacts"]
    mb = json.loads((b / "manifest.json").read_text())["artifacts"]
    for k in ("fig6_paired", "table5_return", "table5_episode_length"):
        assert ma[k]["inputs_sha256"] == mb[k]["inputs_sha256"]
    assert set(mb) - set(ma) == {"fig6_powered", "table5_powered_return", "table5_powered_episode_length",
                                 "table_power_powered"}
    assert (b / "figures" / "fig6_powered.png").is_file() and (b / "figures" / "fig6_powered.pdf").is_file()
    assert not list(a.glob("paired_*.json")) and without.paired_stages == {}
    for t in ("table5_powered_return", "table5_powered_episode_length", "table_power_powered"):
        assert (b / "tables" / f"{t}.csv").is_file() and (b / "tables" / f"{t}.md").is_file()
    assert len(pd.read_csv(b / "tables" / "table5_powered_return.csv")) == N_POWERED + 1  # + the mean row
    # the section comes after the formal comparison and before the figures; its tables are in it
    page = (b / "index.html").read_text()
    i_formal = page.index("Paired formal comparison (baseline vs sdo)")
    i_sec = page.index("Paired comparison — powered (formal kind, baseline vs sdo)")
    i_tab = page.index("id='table5_powered_return'")
    assert i_formal < i_sec < i_tab < page.index("</section>") < page.index("<figure")
    assert page.count("id='table5_powered_return'") == 1 and "href='paired_powered.json'" in page


def test_headline_lines_per_formal_stage(reports):
    base, pw, without, withp = reports
    lines = withp.headline.lines
    formal_ln = [ln for ln in lines if ln.startswith("paired result (formal, ")]
    powered_ln = [ln for ln in lines if ln.startswith("paired result (powered, ")]
    assert len(formal_ln) == 1 and len(powered_ln) == 1
    assert formal_ln[0].startswith("paired result (formal, sdo - baseline, eval return, 3 seeds): mean diff ")
    assert powered_ln[0].startswith(f"paired result (powered, sdo - baseline, eval return, {N_POWERED} seeds): "
                                    f"mean diff {_diff(pw, 'eval_return').mean():+.4g}")
    ci = withp.paired_stages["powered"]["comparisons"]["return"]
    assert f"95 % CI [{ci['ci_low']:+.4g}, {ci['ci_high']:+.4g}]" in powered_ln[0]
    assert lines.index(formal_ln[0]) < lines.index(powered_ln[0])
    assert formal_ln[0] in without.headline.lines  # the formal line does not change
    assert withp.headline.per_stage["powered"] == powered_ln
    # the budget warning is the formal stage's: 3 of the paper's 5 seeds, not 19
    assert any("3 of its 5 paired seeds" in w for w in withp.headline.warnings)


def test_headline_without_a_stage_named_formal():
    pw = powered_rows()
    other = powered_rows(n=4, seed=3, stage="powered_b").assign(eval_return=lambda d: d["eval_return"] + 100)
    tables = StudyTables(runs=pd.concat([other, pw], ignore_index=True))
    assert formal_stages(tables.runs) == ["powered", "powered_b"]
    stages = pd.DataFrame({"stage": ["powered_b", "powered"], "kind": ["formal", "formal"]})
    assert formal_stages(tables.runs, stages) == ["powered_b", "powered"]  # the plan's order
    h = build_headline(tables, "s")
    got = [ln for ln in h.lines if ln.startswith("paired result")]
    assert got[0].startswith(f"paired result (powered, sdo - baseline, eval return, {N_POWERED} seeds): "
                             f"mean diff {_diff(pw, 'eval_return').mean():+.4g}")
    assert got[1].startswith(f"paired result (powered_b, sdo - baseline, eval return, 4 seeds): "
                             f"mean diff {_diff(other, 'eval_return').mean():+.4g}")
    assert len(got) == 2


def test_unpaired_powered_seed_and_staleness(tmp_path):
    base = StudyTables(runs=synth_tables(0, n_formal=3).runs)
    pw = powered_rows()
    r1 = build_report(with_powered(base, pw), tmp_path, study="s", provenance={}, n_boot=NB)
    assert not [m for m in r1.missing if m.startswith(("powered", "formal"))]
    r2 = build_report(with_powered(base, pw), tmp_path, study="s", provenance={}, n_boot=NB)
    assert r2.built == [] and {"table5_powered_return", "table_power_powered"} <= set(r2.skipped)
    # seed 7's sdo run failed: unpaired, in missing; the powered statistics use the other 15 seeds
    bad = pw.copy()
    sel = (bad["condition"] == "sdo") & (bad["seed"] == 7)
    bad.loc[sel, "status"] = "failed"
    bad.loc[sel, "eval_return"] = np.nan
    r3 = build_report(with_powered(base, bad), tmp_path, study="s", provenance={}, n_boot=NB)
    assert "powered stage: 1 of 32 runs not finished: powered/sdo/seed=7 (failed)" in r3.missing
    assert "powered stage: seed 7 has a finished baseline run but no finished sdo run (unpaired)" in r3.missing
    assert not any(m.startswith("formal stage") for m in r3.missing)
    assert {"table5_powered_return", "table5_powered_episode_length", "table_power_powered"} <= set(r3.built)
    assert "table5_return" in r3.skipped and "fig6_paired" in r3.skipped
    p = json.loads((tmp_path / "paired_powered.json").read_text())
    assert p["comparisons"]["return"]["n"] == 15 and 7 not in p["comparisons"]["return"]["seeds"]
    keep = pw[pw["seed"] != 7]
    assert p["comparisons"]["return"]["mean_diff"] == pytest.approx(float(_diff(keep, "eval_return").mean()))
    assert p["power"]["n"] == 15 and p["power"]["min_detectable_dz"] == pytest.approx(min_detectable_dz(15))
    want = "paired result (powered, sdo - baseline, eval return, 15 seeds)"
    assert any(ln.startswith(want) for ln in r3.headline.lines)
    assert "seed 7 has a finished baseline run" in (tmp_path / "index.html").read_text()
    # the stage gone: that build lacks the powered comparison, so it is put aside (the report stays);
    # in it the stage's json and tables are gone, the formal comparison is there
    r4 = build_report(base, tmp_path, study="s", provenance={}, n_boot=NB)
    assert r4.kept_previous == tmp_path and r4.lost_comparisons == ("paired_powered.json",)
    assert (tmp_path / "paired_powered.json").exists()
    assert not (r4.out_dir / "paired_powered.json").exists()
    assert not (r4.out_dir / "tables" / "table_power_powered.csv").exists()
    assert r4.paired["available"] and r4.paired_stages == {}


def test_powered_stage_without_pairs(tmp_path):
    base = StudyTables(runs=synth_tables(0, n_formal=3).runs)
    only_b = powered_rows(n=3)
    only_b = only_b[only_b["condition"] == "baseline"]
    res = build_report(with_powered(base, only_b), tmp_path, study="s", provenance={}, n_boot=NB)
    assert "powered stage: no finished sdo run" in res.missing
    assert "powered stage: no paired eval_return values" in res.missing
    p = json.loads((tmp_path / "paired_powered.json").read_text())
    assert p == {"stage": "powered", "available": False, "reason": "no powered baseline/sdo pairs (see missing)"}
    assert res.paired["available"]  # the formal comparison is unaffected
    assert "paired result (powered): not available (no finished baseline/sdo pair in the powered stage)" \
        in res.headline.lines
    assert "Not available: no powered baseline/sdo pairs" in (tmp_path / "index.html").read_text()


def test_a_build_that_loses_the_powered_comparison_does_not_replace_the_report(tmp_path):
    """The formal comparison intact, the powered stage's pairs gone (a half-run variant): the build is put
    aside as <name>.incomplete and names what it lacks; the good report stays byte for byte."""
    base = StudyTables(runs=synth_tables(0, n_formal=3).runs)
    out = tmp_path / "demo"
    good = build_report(with_powered(base, powered_rows()), out, study="demo", provenance={}, n_boot=NB)
    assert good.kept_previous is None and good.lost_comparisons == ()
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    half = powered_rows()
    half = half[half["condition"] == "baseline"]  # no sdo run of the powered stage finished
    worse = build_report(with_powered(base, half), out, study="demo", provenance={}, n_boot=NB)
    assert worse.paired["available"]  # the formal comparison is still there
    assert worse.kept_previous == out and worse.lost_comparisons == ("paired_powered.json",)
    assert worse.out_dir == tmp_path / "demo.incomplete"
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    # a build with both comparisons replaces it
    again = build_report(with_powered(base, powered_rows(seed=8)), out, study="demo", provenance={}, n_boot=NB)
    assert again.kept_previous is None and again.out_dir == out


def test_headline_of_a_study_with_no_control_run_evaluated_yet():
    # the prior's stages done, the formal-kind stages only planned: no eval_return column at all
    runs = pd.DataFrame({"stage": ["data", "formal", "formal", "powered"],
                         "kind": ["dataset", "formal", "formal", "formal"],
                         "condition": [None, "baseline", "sdo", "baseline"],
                         "seed": [0, 0, 0, 100], "status": ["done", "todo", "todo", "todo"]})
    h = build_headline(StudyTables(runs=runs), "s")
    got = [ln for ln in h.lines if ln.startswith("paired result")]
    assert got == ["paired result: not available (no finished baseline/sdo pair in the formal stage)",
                   "paired result (powered): not available (no finished baseline/sdo pair in the powered stage)"]


def test_formal_stage_option_presents_another_stage_as_the_formal_study(tmp_path):
    """``--formal STAGE`` (issue 19: formal_live is the study at the paper's budget, `formal` stays on hold):
    paired.json, Fig. 6 and Table 5 are that stage's; the stage named formal gets a section of its own."""
    base = StudyTables(runs=synth_tables(0, n_formal=3).runs)
    pw = powered_rows()
    tables = with_powered(base, pw)
    res = build_report(tables, tmp_path / "r", study="demo", provenance={}, n_boot=NB, formal_stage="powered")
    out = res.out_dir
    p = json.loads((out / "paired.json").read_text())
    assert p["available"] and p["stage"] == "powered" and p["comparisons"]["return"]["n"] == N_POWERED
    assert p["comparisons"]["return"]["mean_diff"] == pytest.approx(_diff(pw, "eval_return").mean())
    f = json.loads((out / "paired_formal.json").read_text())
    assert f["available"] and f["stage"] == "formal" and f["comparisons"]["return"]["n"] == 3
    assert not (out / "paired_powered.json").exists()
    assert len(pd.read_csv(out / "tables" / "table5_return.csv")) == N_POWERED + 1
    assert len(pd.read_csv(out / "tables" / "table5_formal_return.csv")) == 3 + 1
    assert (out / "figures" / "fig6_paired.png").is_file() and (out / "figures" / "fig6_formal.png").is_file()
    assert json.loads((out / "provenance.json").read_text())["formal_stage"] == "powered"
    got = [ln for ln in res.headline.lines if ln.startswith("paired result")]
    assert got[0].startswith(f"paired result (powered, sdo - baseline, eval return, {N_POWERED} seeds)")
    assert got[1].startswith("paired result (formal, sdo - baseline, eval return, 3 seeds)")
    assert "Fig. 6 — paired formal results (powered)" in (out / "index.html").read_text()
    with pytest.raises(ValueError, match="--formal diagnostic: not a formal-kind stage"):
        build_report(tables, tmp_path / "bad", study="demo", provenance={}, n_boot=NB, formal_stage="diagnostic")
    assert not (tmp_path / "bad").exists()


def test_formal_stage_option_on_the_command_line(tmp_path, capsys):
    from analysis import cli

    d = tmp_path / "tables"
    d.mkdir()
    with_powered(StudyTables(runs=synth_tables(0, n_formal=3).runs), powered_rows()).runs.to_csv(
        d / "runs.csv", index=False)
    assert cli.main(["--tables", str(d), "--out", str(tmp_path / "ok"), "--n-boot", str(NB),
                     "--formal", "powered"]) == 0
    assert json.loads((tmp_path / "ok" / "paired.json").read_text())["stage"] == "powered"
    capsys.readouterr()
    assert cli.main(["--tables", str(d), "--out", str(tmp_path / "no"), "--formal", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--formal nope: not a formal-kind stage of this study" in err[0]
    assert not (tmp_path / "no").exists()


@pytest.mark.parametrize("steps, short", [(732 * 409_600, False), (300_000_000, False),
                                          (731 * 409_600, True), (20_480_000, True)])
def test_budget_warning_counts_whole_ppo_updates(steps, short):
    """The paper's 300M env-steps a run is reached by PPO's last whole update at or below it (732 of
    Table 4's 2,048 x 200): five such pairs are the paper's budget, one update fewer is not."""
    rows = powered_rows(n=PAPER["seeds"], stage="formal").assign(total_timesteps=steps)
    h = build_headline(StudyTables(runs=rows), "s")
    budget = [w for w in h.warnings if w.startswith("warning: budget below")]
    assert bool(budget) is short, h.warnings
    if short:
        assert "of the paper's 300M env-steps a run" in budget[0], budget


def test_a_stage_still_running_reads_as_interim(tmp_path):
    """A formal-kind stage whose planned runs are not all finished: its paired line and JSON say so, with
    the plan's counts; once every planned run is done the marker goes."""
    base = StudyTables(runs=synth_tables(0, n_formal=3).runs)
    pw = powered_rows()
    bonus = pd.Series(np.where(pw["condition"] == "sdo", 5e-3, 0.0))
    pw = pw.assign(train_sdo_bonus_final=bonus)
    other = powered_rows(n=4, seed=3, stage="powered_b").assign(
        train_sdo_bonus_final=lambda d: np.where(d["condition"] == "sdo", 2e-6, 0.0))
    plan = pd.DataFrame({"stage": ["powered", "powered_b"], "kind": ["formal", "formal"],
                         "status": ["partial", "done"], "runs": [48, 8], "done": [2 * N_POWERED, 8]})
    st = dataclasses.replace(with_powered(with_powered(base, pw), other), stages=plan)
    res = build_report(st, tmp_path / "r", study="demo", provenance={}, n_boot=NB)
    p = json.loads((res.out_dir / "paired_powered.json").read_text())
    assert p["progress"] == {"status": "partial", "planned_runs": 48, "finished_runs": 32, "complete": False}
    assert json.loads((res.out_dir / "paired_powered_b.json").read_text())["progress"]["complete"] is True
    ln = next(x for x in res.headline.lines if x.startswith("paired result (powered, "))
    assert ln.endswith("[interim: 32 of 48 planned runs finished, stage partial; the registered test is the one "
                       "at the full n]")
    ln_b = next(x for x in res.headline.lines if x.startswith("paired result (powered_b, "))
    assert "interim" not in ln_b
    assert any("powered stage: interim comparison, 32 of 48" in m for m in res.missing)
    # the bonus is given per stage, never only pooled over stages of other settings
    bon = next(x for x in res.headline.lines if x.startswith("sdo bonus at the end of training"))
    assert "powered 0.005 over 16" in bon and "powered_b 2e-06 over 4" in bon
