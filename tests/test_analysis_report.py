"""Report builder: full, empty and partial stores; manifest staleness; index page."""
import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from analysis.report import StudyTables, build_report, inputs_hash
from test_analysis_synth import synth_tables

NB = 500  # bootstrap resamples in tests


@pytest.fixture(scope="module")
def full_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep")
    res = build_report(synth_tables(0), out, study="demo", provenance={"code_version": "deadbeef"}, n_boot=NB)
    return out, res


def test_full_report_outputs(full_report):
    out, res = full_report
    assert res.missing == []
    for f in ("runs.csv", "paired.json", "provenance.json", "manifest.json", "index.html"):
        assert (out / f).is_file(), f
    for fig in ("fig3_validation", "fig4_spearman", "fig5_diagnostic", "fig6_paired", "curves_formal",
                "paired_spread"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 0
        assert (out / "figures" / f"{fig}.pdf").stat().st_size > 0
    for tab in ("table3_roles", "table4_settings", "table5_return", "table5_episode_length", "table_paired_spread"):
        assert (out / "tables" / f"{tab}.csv").is_file() and (out / "tables" / f"{tab}.md").is_file()
    runs = pd.read_csv(out / "runs.csv")
    for c in ("stage", "condition", "seed", "run_key", "status", "total_timesteps", "eval_return",
              "eval_episode_length", "beta", "lambda_ref", "tau_energy", "tau_distance"):
        assert c in runs.columns
    assert len(runs) == len(synth_tables(0).runs)
    spread = pd.read_csv(out / "tables" / "table_paired_spread.csv")
    # the synthetic formal study: 5 seeds logged at 11 steps, so a 10-update window ends at steps 900 and 1000
    assert list(spread["stage"]) == ["formal"] and int(spread["seeds"].iloc[0]) == 5
    assert spread["last_step"].iloc[0] == 1000 and spread["sd_last"].iloc[0] > 0
    paired = json.loads((out / "paired.json").read_text())
    assert paired["available"] and paired["family"] == ["return", "episode_length"]
    ret = paired["comparisons"]["return"]
    assert ret["n"] == 5 and ret["seeds"] == [0, 1, 2, 3, 4]
    p = sorted([paired["comparisons"][k]["t_pvalue"] for k in paired["family"]])
    holm = sorted([paired["comparisons"][k]["t_pvalue_holm"] for k in paired["family"]])
    assert holm[0] == pytest.approx(min(1, 2 * p[0]))
    assert json.loads((out / "provenance.json").read_text()) == {"code_version": "deadbeef"}
    page = (out / "index.html").read_text()
    assert "<img src='figures/fig6_paired.png'" in page and "figures/fig6_paired.pdf" in page
    assert "<table" in page and "Table 5" in page and "Nothing missing" in page
    assert "/tmp" not in page  # relative links only


def test_manifest_staleness(tmp_path):
    st = synth_tables(0)
    r1 = build_report(st, tmp_path, study="s", provenance={}, n_boot=NB)
    assert "fig6_paired" in r1.built and not r1.skipped
    man1 = json.loads((tmp_path / "manifest.json").read_text())
    png = tmp_path / "figures" / "fig6_paired.png"
    mtime = png.stat().st_mtime_ns
    r2 = build_report(st, tmp_path, study="s", provenance={}, n_boot=NB)
    assert r2.built == [] and set(r2.skipped) == set(r1.built)
    assert png.stat().st_mtime_ns == mtime
    # change one formal result: Fig. 6 and Table 5 are stale, Fig. 3/4 are not
    runs = st.runs.copy()
    i = runs.index[(runs.kind == "formal") & (runs.condition == "sdo") & (runs.seed == 2)][0]
    runs.loc[i, "eval_return"] += 0.5
    r3 = build_report(dataclasses.replace(st, runs=runs), tmp_path, study="s", provenance={}, n_boot=NB)
    assert "fig6_paired" in r3.built and "table5_return" in r3.built
    assert "fig3_validation" in r3.skipped and "fig4_spearman" in r3.skipped
    man3 = json.loads((tmp_path / "manifest.json").read_text())
    assert man3["artifacts"]["fig6_paired"]["inputs_sha256"] != man1["artifacts"]["fig6_paired"]["inputs_sha256"]
    assert man3["artifacts"]["fig4_spearman"]["inputs_sha256"] == man1["artifacts"]["fig4_spearman"]["inputs_sha256"]
    # row order of the store does not change hashes; a deleted output file is rebuilt
    shuffled = runs.sample(frac=1.0, random_state=1)
    (tmp_path / "figures" / "fig4_spearman.png").unlink()
    r4 = build_report(dataclasses.replace(st, runs=shuffled), tmp_path, study="s", provenance={}, n_boot=NB)
    assert r4.built == ["fig4_spearman"]
    # force rebuilds everything
    r5 = build_report(st, tmp_path, study="s", provenance={}, n_boot=NB, force=True)
    assert set(r5.built) == set(r1.built)


def test_inputs_hash_sensitivity():
    df = pd.DataFrame({"seed": [0, 1], "x": [1.0, 2.0]})
    assert inputs_hash(df) == inputs_hash(df.iloc[::-1])
    assert inputs_hash(df) != inputs_hash(df.assign(x=[1.0, 2.0000001]))
    assert inputs_hash(df, {"a": 1}) != inputs_hash(df, {"a": 2})


def test_empty_store(tmp_path):
    res = build_report(StudyTables(), tmp_path, study="empty", provenance={}, n_boot=NB)
    text = " | ".join(res.missing)
    for want in ("no runs", "validation stage", "diagnostic stage", "formal stage", "spearman", "roles", "settings"):
        assert want in text, want
    assert res.built == []
    assert json.loads((tmp_path / "paired.json").read_text())["available"] is False
    page = (tmp_path / "index.html").read_text()
    assert "Missing or incomplete" in page and "formal stage: no runs recorded" in page
    assert pd.read_csv(tmp_path / "runs.csv").empty


def test_partial_store(tmp_path):
    st = synth_tables(0)
    runs = st.runs.copy()
    runs = runs[runs.kind != "diagnostic"]  # a missing stage
    sel = (runs.kind == "formal") & (runs.condition == "sdo") & (runs.seed == 4)
    runs.loc[sel, "status"] = "running"  # half-finished
    runs.loc[sel, "eval_return"] = np.nan
    sel3 = (runs.kind == "formal") & (runs.condition == "sdo") & (runs.seed == 3)
    runs.loc[sel3, "status"] = "failed"
    tables = StudyTables(runs=runs, curves=st.curves, spearman=None, lock=None, roles=st.roles, settings=st.settings)
    res = build_report(tables, tmp_path, study="partial", provenance={}, n_boot=NB)
    text = " | ".join(res.missing)
    assert "diagnostic stage: no runs recorded" in text
    assert "formal stage: 2 of 10 runs not finished" in text and "formal/sdo/seed=4 (running)" in text
    assert "formal/sdo/seed=3 (failed)" in text
    assert "seed 4 has a finished baseline run but no finished sdo run" in text
    assert "lock:" in text and "spearman" in text
    assert "fig6_paired" in res.built and "fig3_validation" in res.built
    assert "fig5_diagnostic" not in res.built and "fig4_spearman" not in res.built
    paired = json.loads((tmp_path / "paired.json").read_text())
    assert paired["comparisons"]["return"]["n"] == 3
    page = (tmp_path / "index.html").read_text()
    assert "seed=4 (running)" in page
    # the formal curves still draw the two unfinished runs, and say so
    assert "2 of the 10 runs drawn are not finished" in page
    # a later, complete store: the missing figures appear, stale Fig. 6 and the curves are rebuilt
    res2 = build_report(st, tmp_path, study="partial", provenance={}, n_boot=NB)
    assert {"fig5_diagnostic", "fig4_spearman", "fig6_paired", "curves_formal"} <= set(res2.built)
    assert "runs drawn are not finished" not in (tmp_path / "index.html").read_text()
    assert res2.missing == []


def test_report_drops_outputs_of_vanished_artifacts(tmp_path):
    st = synth_tables(0)
    build_report(st, tmp_path, study="s", provenance={}, n_boot=NB)
    assert (tmp_path / "figures" / "fig4_spearman.png").exists()
    st2 = StudyTables(runs=st.runs, curves=st.curves, spearman=None, lock=st.lock, roles=st.roles, settings=st.settings)
    build_report(st2, tmp_path, study="s", provenance={}, n_boot=NB)
    assert not (tmp_path / "figures" / "fig4_spearman.png").exists()


def test_from_dir_roundtrip(tmp_path):
    st = synth_tables(0)
    st.runs.to_csv(tmp_path / "runs.csv", index=False)
    st.spearman.to_csv(tmp_path / "spearman.csv", index=False)
    (tmp_path / "lock.json").write_text(json.dumps(st.lock))
    t = StudyTables.from_dir(tmp_path)
    assert t.curves is None and t.roles is None and t.lock == st.lock
    assert len(t.runs) == len(st.runs)
    (tmp_path / "settings.json").write_text("{bad")
    with pytest.raises(ValueError, match="settings.json: invalid JSON"):
        StudyTables.from_dir(tmp_path)


def test_zero_action_table():
    from analysis.tables import table_zero_action

    runs = pd.DataFrame({
        "stage": ["formal"] * 4 + ["validation"],
        "condition": ["baseline", "baseline", "sdo", "sdo", "sdo"],
        "eval_return": [30.0, 10.0, 50.0, None, 4.0],
        "zero_action_return": [10.0, 10.0, 10.0, 10.0, None],
        "eval_episode_length": [60.0, 20.0, 80.0, None, 9.0],
        "zero_action_episode_length": [20.0, 30.0, 20.0, 20.0, None],
    })
    t = table_zero_action(runs).set_index(["stage", "condition"])
    assert list(t.index) == [("formal", "baseline"), ("formal", "sdo")]  # runs lacking a number are left out
    b = t.loc[("formal", "baseline")]
    assert b["runs"] == 2 and b["eval_return"] == 20.0 and b["zero_action_return"] == 10.0
    assert b["return_ratio"] == 2.0 and b["runs_above_zero_action"] == 1
    assert b["eval_episode_length"] == 40.0 and b["zero_action_episode_length"] == 25.0
    assert t.loc[("formal", "sdo"), "return_ratio"] == 5.0
    with pytest.raises(ValueError, match="no finished run"):
        table_zero_action(runs.assign(zero_action_return=None))
    with pytest.raises(ValueError, match="lack column"):
        table_zero_action(runs.drop(columns="zero_action_return"))


def test_report_has_zero_action_table(tmp_path):
    tables = synth_tables()
    runs = tables.runs.copy()
    ctrl = runs["stage"].isin(["validation", "diagnostic", "formal"])
    runs.loc[ctrl, "zero_action_return"] = 1.0
    runs.loc[ctrl, "zero_action_episode_length"] = 5.0
    if "eval_episode_length" not in runs.columns:
        runs["eval_episode_length"] = 10.0
    tables.runs = runs
    build_report(tables, tmp_path, study="t", n_boot=200)
    md = (tmp_path / "tables" / "table_zero_action.md").read_text()
    assert "zero_action_return" in md and "formal" in md


def test_report_warns_when_the_energy_bootstrap_has_too_few_blocks(tmp_path):
    st = synth_tables(0)
    few = dataclasses.replace(st, spearman=st.spearman.assign(blocks=2))
    res = build_report(few, tmp_path / "few", study="demo", provenance={}, n_boot=NB)
    assert any(m.startswith("WARNING: energy table (pooled): the block bootstrap had only 2 block(s)") for m in res.missing)
    assert "only 2 block(s)" in (tmp_path / "few" / "index.html").read_text()
    enough = dataclasses.replace(st, spearman=st.spearman.assign(blocks=12))
    res = build_report(enough, tmp_path / "ok", study="demo", provenance={}, n_boot=NB)
    assert not any("block bootstrap" in m for m in res.missing)


def test_fig3_reads_each_sweeps_lock_from_the_stages_table(tmp_path):
    from analysis.report import _stage_locks
    base = synth_tables(0)
    stages = pd.DataFrame({"stage": ["paper_lock", "validation_coarse", "validation_fine"],
                           "kind": ["validation"] * 3,
                           "locked": ["beta=0.05, lambda_ref=2, tau_distance=0.5, tau_energy=1", "",
                                      "beta=0.1, lambda_ref=1, tau_distance=0.5, tau_energy=1"]})
    tables = dataclasses.replace(base, stages=stages)
    # paper_lock has no runs, the coarse stage no lock: only the fine stage's own lock is read
    assert _stage_locks(tables, {"validation_coarse", "validation_fine"}) == {
        "validation_fine": {"beta": 0.1, "lambda_ref": 1.0, "tau_distance": 0.5, "tau_energy": 1.0}}
    r1 = build_report(base, tmp_path, study="demo", provenance={}, n_boot=NB)
    assert "fig3_validation" in r1.built
    r2 = build_report(tables, tmp_path, study="demo", provenance={}, n_boot=NB)
    assert "fig3_validation" in r2.built  # its lock changed, so the figure is rebuilt
    assert not [m for m in r2.missing if m.startswith("lock:")]


def test_two_diagnostic_stages_get_a_figure_each_never_pooled(tmp_path):
    """A study with the paper's short diagnostic and a longer one of its own: one Fig. 5 each, each
    drawn from its own stage's runs only (their budgets and locks differ)."""
    from analysis.report import _fig5_diagnostic, diagnostic_stages

    st = synth_tables(0)
    runs = st.runs
    diag = runs[runs["stage"] == "diagnostic"]
    assert len(diag)
    short = diag.assign(stage="diagnostic_paper", eval_return=diag["eval_return"] + 100.0,
                        run_key=diag["run_key"].astype(str) + "p")
    tables = dataclasses.replace(st, runs=pd.concat([runs, short], ignore_index=True))
    assert diagnostic_stages(tables.runs) == ["diagnostic", "diagnostic_paper"]
    res = build_report(tables, tmp_path, study="s", provenance={}, n_boot=NB)
    assert {"fig5_diagnostic", "fig5_diagnostic_paper"} <= set(res.built)
    missing: list[str] = []
    arts = {a.name: a for a in _fig5_diagnostic(tables.runs, None, missing)}
    assert set(arts) == {"fig5_diagnostic", "fig5_diagnostic_paper"}
    for name, stage in (("fig5_diagnostic", "diagnostic"), ("fig5_diagnostic_paper", "diagnostic_paper")):
        d = arts[name].inputs[0]
        assert set(d["stage"]) == {stage} and len(d) == len(diag)
    assert arts["fig5_diagnostic_paper"].inputs[0]["eval_return"].min() > diag["eval_return"].max()
    # a study with one diagnostic stage, whatever its name, keeps the figure's usual name
    only = dataclasses.replace(st, runs=pd.concat([runs[runs["stage"] != "diagnostic"], short], ignore_index=True))
    assert [a.name for a in _fig5_diagnostic(only.runs, None, [])] == ["fig5_diagnostic"]
