"""Energy-error analysis (Sec. 4.5): composite error, Spearman table with bootstrap CIs."""
from types import SimpleNamespace

import numpy as np
import pytest

from sdo.config import CalibrationConfig
from sdo.model import PredictorBundle, init_params, state_stats
from sdo.prior import calibrate, composite_error, energy_error_table, spearman_table
from test_model_core import NQ, NV, POS_IDX, QUAT_BLOCKS, TINY, corpus, synthetic_clip


def test_composite_error_hand_values():
    nq = 7 + 1
    true = np.zeros(nq + 7)
    true[3] = 1.0
    pred = true.copy()
    pred[0] = 0.2  # pos error (0.2/0.1)^2 = 4 over 4 pos dims -> 1
    pred[nq + 1] = 1.0  # vel error (1/0.5)^2 = 4 over 7 dims
    ang = 0.3
    pred[3], pred[6] = -np.cos(ang / 2), -np.sin(ang / 2)  # rotated by 0.3 rad, opposite sign (same rotation)
    s_q, s_qd = np.full(nq, 0.1), np.full(7, 0.5)
    e = composite_error(pred, true, nq, [[3, 4, 5, 6]], [0, 1, 2, 7], s_q, s_qd)
    expect = (0.2 / (0.1 + 1e-6)) ** 2 / 4 + (1 / (0.5 + 1e-6)) ** 2 / 7 + ang
    np.testing.assert_allclose(e, expect, rtol=1e-9)


def test_spearman_table_planted_monotone_relation():
    rng = np.random.default_rng(0)
    n = 200
    e = rng.exponential(size=n)
    errors = {1: np.exp(e) + 3.0, 5: rng.normal(size=n), 15: -e}
    t = spearman_table({"E_a": e, "E_b": rng.normal(size=n)}, errors, n_boot=200, seed=1)
    assert list(t.columns) == ["horizon", "energy", "rho", "ci_low", "ci_high", "n", "blocks"] and len(t) == 6
    row = t[(t.horizon == 1) & (t.energy == "E_a")].iloc[0]
    assert row.rho == pytest.approx(1.0) and row.ci_low == pytest.approx(1.0) and row.n == n
    assert t[(t.horizon == 15) & (t.energy == "E_a")].rho.iloc[0] == pytest.approx(-1.0)
    noise = t[(t.horizon == 5) & (t.energy == "E_a")].iloc[0]
    assert abs(noise.rho) < 0.25 and noise.ci_low < noise.rho < noise.ci_high
    again = spearman_table({"E_a": e, "E_b": rng.normal(size=n)}, errors, n_boot=200, seed=1)
    assert again[again.energy == "E_a"].equals(t[t.energy == "E_a"])
    with pytest.raises(ValueError, match="window counts"):
        spearman_table({"E": e}, {1: e[:-1]})


def test_energy_error_table_end_to_end():
    clips = corpus()
    mean, std = state_stats(clips)
    bundle = PredictorBundle(TINY, NQ + NV, mean, std, init_params(TINY, NQ + NV, seed=1))
    cal = calibrate({"a": synthetic_clip(50, 0.1)}, ["a"], bundle, CalibrationConfig())
    layout = SimpleNamespace(nq=NQ, nv=NV, quat_blocks=QUAT_BLOCKS, pos_idx=POS_IDX)
    cfg = CalibrationConfig(horizons=[1, 4, 8], bootstrap_resamples=50)
    t = energy_error_table([synthetic_clip(40, 2.2, 1.3), synthetic_clip(30, 0.3)], layout, bundle, cal, 2.0, cfg)
    assert len(t) == 9 and set(t.energy) == {"E_SDO", "E_lat", "E_ref"} and set(t.horizon) == {1, 4, 8}
    assert (t.n == (40 - 10) + (30 - 10)).all() and t.rho.between(-1, 1).all()
    with pytest.raises(ValueError, match="horizons"):
        energy_error_table([synthetic_clip(40)], layout, bundle, cal, 2.0, CalibrationConfig())
