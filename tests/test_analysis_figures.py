"""Every figure builds from a small synthetic results table, is non-empty and has labelled axes."""
import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest

from analysis import figures as F
from analysis import tables as T
from analysis.report import _normalise_runs
from test_analysis_synth import synth_tables


@pytest.fixture(scope="module")
def st():
    return synth_tables(0)


def _check(fig, tmp_path, name, n_axes_min=1):
    axes = [ax for ax in fig.axes]
    assert len(axes) >= n_axes_min
    for ax in axes:
        assert ax.get_xlabel().strip(), f"{name}: empty x label"
        assert ax.get_ylabel().strip(), f"{name}: empty y label"
        assert ax.get_title().strip(), f"{name}: empty title"
    paths = F.save_figure(fig, tmp_path / name)
    assert [p.suffix for p in paths] == [".png", ".pdf"]
    img = mpimg.imread(paths[0])
    assert img.ndim == 3 and img.shape[0] > 100
    assert float(img[..., :3].var()) > 1e-3, f"{name}: blank image"
    assert paths[1].stat().st_size > 1000
    return axes


def test_fig3_validation_with_lock(st, tmp_path):
    val = st.runs[st.runs["kind"] == "validation"]
    fig = F.fig_validation_candidates(val, st.lock)
    (ax,) = _check(fig, tmp_path, "fig3")
    # 2 stages x 6 configurations, the locked one marked by one diamond per stage
    assert len(ax.get_xticks()) == 12
    diamonds = [c for c in ax.collections if c.get_gid() == "locked"]
    assert len(diamonds) == 2
    assert [t.get_text() for t in ax.get_legend().get_texts()].count("locked configuration (mean)") == 1
    assert "fixed: τE=1, τd=0.5" in ax.get_xlabel()
    fig2 = F.fig_validation_candidates(val, {"beta": 9.0, "lambda_ref": 2.0, "tau_energy": 1.0, "tau_distance": 0.5})
    assert "not among candidates" in fig2.axes[0].get_title()


def test_fig3_marks_each_sweep_by_its_own_lock(st, tmp_path):
    val = st.runs[st.runs["kind"] == "validation"]
    fine = {"beta": 0.1, "lambda_ref": 1.0, "tau_energy": 1.0, "tau_distance": 0.5}
    fig = F.fig_validation_candidates(val, st.lock, stage_locks={"validation_fine": fine})
    (ax,) = _check(fig, tmp_path, "fig3_own")
    diamonds = [c for c in ax.collections if c.get_gid() == "locked"]
    assert len(diamonds) == 1  # the coarse stage has no lock of its own: no diamond, not st.lock's
    labels = [t.get_text() for t in ax.get_xticklabels()]
    x = float(diamonds[0].get_offsets()[0][0])
    assert labels[round(x)].startswith("validation_fine: ") and "β=0.1" in labels[round(x)]
    both = F.fig_validation_candidates(val, None, stage_locks={"validation_fine": fine, "validation_coarse": st.lock})
    assert len([c for c in both.axes[0].collections if c.get_gid() == "locked"]) == 2


def test_fig4_spearman(st, tmp_path):
    fig = F.fig_spearman(st.spearman)
    (ax,) = _check(fig, tmp_path, "fig4")
    assert list(ax.get_xticks()) == [1, 5, 15, 30]
    assert len(ax.lines) >= 3
    labels = [ln.get_label() for ln in ax.lines]
    assert any("E_{ref}" in lab for lab in labels)


def test_fig5_diagnostic(st, tmp_path):
    diag = st.runs[st.runs["kind"] == "diagnostic"]
    curves = st.curves[st.curves["stage"] == "diagnostic"]
    fig = F.fig_diagnostic(diag, curves)
    ax_a, ax_b = _check(fig, tmp_path, "fig5", 2)
    assert len(ax_a.lines) == 3
    assert [t.get_text().split("\n")[0] for t in ax_b.get_xticklabels()] == ["baseline", "ungated", "sdo"]
    # without curves it still builds and says so
    fig = F.fig_diagnostic(diag, None)
    assert any("no training curves" in t.get_text() for t in fig.axes[0].texts)


def test_fig6_paired(st, tmp_path):
    formal = st.runs[st.runs["kind"] == "formal"]
    fig = F.fig_paired(formal)
    ax_a, ax_b = _check(fig, tmp_path, "fig6", 2)
    # five seed lines per panel + legend proxies; two mean diamonds per panel
    for ax in (ax_a, ax_b):
        seed_lines = [ln for ln in ax.lines if len(ln.get_xdata()) == 2]
        assert len(seed_lines) == 5
        diamonds = [c for c in ax.collections if "mean" in c.get_label()]
        assert len(diamonds) == 2
    assert "return" in ax_a.get_ylabel() and "episode" in ax_b.get_ylabel()
    with pytest.raises(ValueError, match="no seed has both"):
        F.fig_paired(formal[formal["condition"] == "baseline"])


def test_training_curves_bands(st, tmp_path):
    curves = st.curves[st.curves["stage"] == "formal"]
    fig = F.fig_training_curves(curves)
    axes = _check(fig, tmp_path, "curves", 3)
    assert len(axes[0].collections) == 2  # one sd band per condition
    bands = F.seed_bands(curves, "train/mimic_return")
    g = curves[(curves.metric == "train/mimic_return") & (curves.condition == "sdo") & (curves.step == 500)]
    assert bands["sdo"].set_index("step").loc[500, "mean"] == pytest.approx(g["value"].mean())
    assert bands["sdo"].set_index("step").loc[500, "sd"] == pytest.approx(g["value"].std(ddof=1))


def _with_reward_terms(curves):
    """``curves`` plus train/reward/* rows (the mimic terms, the bonus, c and a) as a new store has them."""
    rows = []
    keys = curves[curves.metric == "train/mimic_return"][["run_key", "stage", "condition", "seed", "step"]]
    for i, t in enumerate(("qpos", "qvel", "rpos", "rquat", "rvel_ang", "rvel_lin", "action_penalty",
                           "sdo_bonus", "c", "a")):
        v = -0.001 * keys["step"] / 1000 if t == "action_penalty" else 0.05 * (i + 1) * (1 - np.exp(-keys["step"] / 300))
        rows.append(keys.assign(metric=f"train/reward/{t}", value=v.astype(float)))
    return pd.concat([curves, *rows], ignore_index=True)


def test_training_curves_reward_terms_panel(st, tmp_path):
    """With train/reward/* metrics the figure gains a panel of the paid terms (not c, a); without them
    (an older store) it is drawn as before."""
    curves = st.curves[st.curves["stage"] == "formal"]
    old = F.fig_training_curves(curves)
    assert F.reward_term_metrics(curves) == []
    assert not any("reward terms" in ax.get_title() for ax in old.axes)
    full = _with_reward_terms(curves)
    terms = F.reward_term_metrics(full)
    assert terms == [f"train/reward/{t}" for t in ("qpos", "qvel", "rpos", "rquat", "rvel_ang", "rvel_lin",
                                                   "action_penalty", "sdo_bonus")]
    fig = F.fig_training_curves(full)
    axes = _check(fig, tmp_path, "curves_terms", len(old.axes) + 1)
    assert len(axes) == len(old.axes) + 1
    ax = axes[-1]
    assert "reward terms" in ax.get_title()
    n_cond = curves["condition"].nunique()
    assert len([ln for ln in ax.lines if len(ln.get_xdata()) > 2]) == len(terms) * n_cond  # a line per term and condition
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"qpos", "action_penalty", "sdo_bonus", "baseline", "sdo"} <= set(labels) and "c" not in labels
    assert [a.get_title() for a in axes[:-1]] == [a.get_title() for a in old.axes]  # the other panels unchanged
    # the panel can be left out
    assert len(F.fig_training_curves(full, reward_terms=False).axes) == len(old.axes)


def test_seed_bands_interpolate_misaligned_steps():
    c = pd.DataFrame(dict(condition="a", metric="m", seed=[0, 0, 1, 1], step=[0, 10, 0, 20], value=[0.0, 10, 0, 10]))
    b = F.seed_bands(c, "m")["a"].set_index("step")
    assert b.loc[10, "mean"] == pytest.approx((10 + 5) / 2)
    assert b.loc[20, "n"] == 1 and b.loc[20, "mean"] == pytest.approx(10)


def test_tables(st, tmp_path):
    t3 = T.table3_roles(st.roles)
    assert list(t3["stage"]) == ["High-level pretraining", "Expert calibration", "Validation", "Formal control study"]
    assert t3.loc[1, "windows"] == 20834
    t4 = T.table4_settings(st.settings)
    assert set(t4["section"]) == {"PPO", "SDO"} and "lambda_ref" in set(t4["parameter"])
    base = [16.3528, 16.5289, 16.4688, 16.4242, 16.4235]
    sdo = [16.8431, 17.2013, 16.6404, 17.3709, 16.5400]
    wide = pd.DataFrame({"baseline": base, "sdo": sdo}, index=pd.Index(range(5), name="seed"))
    t5 = T.table5_paired(wide)
    assert list(t5["seed"]) == ["0", "1", "2", "3", "4", "Mean"]
    assert list(t5["relative_difference_pct"]) == [2.9983, 4.068, 1.042, 5.7641, 0.7093, 2.9167]
    assert t5.iloc[-1]["difference"] == pytest.approx(0.4795)
    paths = T.write_table(t5, tmp_path / "t5")
    md = paths[1].read_text()
    assert md.startswith("| seed | baseline | sdo |") and "| Mean |" in md
    assert pd.read_csv(paths[0]).shape == (6, 5)


def test_paired_wide_and_normalise(st):
    runs = _normalise_runs(st.runs)
    w = F.paired_wide(runs[runs.kind == "formal"], "eval_return")
    assert list(w.columns) == ["baseline", "sdo"] and len(w) == 5
