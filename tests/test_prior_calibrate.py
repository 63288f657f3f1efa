"""Calibration (Sec. 3.6): only calibration clips are read; frozen, checksummed artifact; refusals."""
from types import SimpleNamespace

import numpy as np
import pytest

from sdo import energy
from sdo.config import CalibrationConfig
from sdo.model import PredictorBundle, init_params, make_windows, predict, state_stats
from sdo.prior import ArtifactError, calibrate, calibrate_dataset, load_calibration, save_calibration
from test_model_core import NQ, NV, TINY, corpus, synthetic_clip


@pytest.fixture(scope="module")
def bundle():
    clips = corpus()
    mean, std = state_stats(clips)
    return PredictorBundle(TINY, NQ + NV, mean, std, init_params(TINY, NQ + NV, seed=1))


def clip_map():
    return {"a": synthetic_clip(50, 0.1), "b": synthetic_clip(45, 1.3, 1.4), "other": synthetic_clip(60, 2.0, 0.7)}


def test_calibration_uses_only_calibration_clips(bundle, tmp_path):
    cfg = CalibrationConfig()
    clips = clip_map()
    cal = calibrate(clips, ["a", "b"], bundle, cfg)
    assert cal.n_windows == (50 - 11 + 1) + (45 - 11 + 1)
    p1 = tmp_path / "c1.npz"
    save_calibration(cal, p1)
    changed = dict(clips, other=(clips["other"][0] * 5.0 + 1.0, clips["other"][1] - 3.0))
    p2 = tmp_path / "c2.npz"
    save_calibration(calibrate(changed, ["a", "b"], bundle, cfg), p2)
    assert p1.read_bytes() == p2.read_bytes()
    # ... while changing a calibration clip changes it
    changed_cal = dict(clips, b=(clips["b"][0] + 0.05, clips["b"][1]))
    p3 = tmp_path / "c3.npz"
    save_calibration(calibrate(changed_cal, ["a", "b"], bundle, cfg), p3)
    assert p1.read_bytes() != p3.read_bytes()
    # the dataset wrapper reads roles["calibration"]
    ds = SimpleNamespace(trajectories=changed, roles={"calibration": ("a", "b"), "pretrain": ("other",)})
    p4 = tmp_path / "c4.npz"
    save_calibration(calibrate_dataset(ds, bundle, cfg), p4)
    assert p4.read_bytes() == p1.read_bytes()


def test_calibration_statistics_match_definitions(bundle):
    clips = clip_map()
    cfg = CalibrationConfig()
    cal = calibrate(clips, ["a", "b"], bundle, cfg)
    mean, std = state_stats([clips["a"], clips["b"]])
    np.testing.assert_allclose(cal.state_mean, mean)
    nq = np.shape(clips["a"].qpos if hasattr(clips["a"], "qpos") else clips["a"][0])[1] \
        if (hasattr(clips["a"], "qpos") or isinstance(clips["a"], tuple)) else std.size
    floor = np.r_[np.full(nq, cfg.scale_floor_q), np.full(std.size - nq, cfg.scale_floor_qd)]
    np.testing.assert_allclose(cal.state_std, np.maximum(std, floor))
    # without floors the scales are the plain expert std
    raw = calibrate(clips, ["a", "b"], bundle, CalibrationConfig(scale_floor_q=0.0, scale_floor_qd=0.0))
    np.testing.assert_allclose(raw.state_std, std)
    H, _ = make_windows([clips["a"], clips["b"]], TINY.n_hist, TINY.n_fut, bundle.state_mean, bundle.state_std,
                         anchor=(0, 1) if TINY.anchor_xy else None)
    out = predict(bundle.params, TINY, H)
    z = np.asarray(out["z"], np.float64)
    np.testing.assert_allclose(cal.z_mu, z.mean(0), rtol=1e-5, atol=1e-6)
    e_lat = energy.latent_deviation(z, cal.z_mu, cal.z_sigma)
    np.testing.assert_allclose([cal.lat_q50, cal.lat_q95], np.quantile(e_lat, [0.5, 0.95]), rtol=1e-4)
    e_ref = energy.refinement_deviation(np.asarray(out["refined"], np.float64), np.asarray(out["coarse"], np.float64))
    np.testing.assert_allclose([cal.ref_q50, cal.ref_q95], np.quantile(e_ref, [0.5, 0.95]), rtol=1e-4)
    assert cal.ref_q95 > cal.ref_q50 > 0
    with pytest.raises(ValueError, match="not in the corpus"):
        calibrate(clips, ["a", "zzz"], bundle, CalibrationConfig())


def test_artifact_roundtrip_and_refusals(bundle, tmp_path):
    cal = calibrate(clip_map(), ["a", "b"], bundle, CalibrationConfig())
    p = tmp_path / "cal.npz"
    sha = save_calibration(cal, p)
    back = load_calibration(p, bundle)
    assert back.sha256 == sha and back.n_windows == cal.n_windows and back.clips == ("a", "b")
    for k in ("state_mean", "state_std", "z_mu", "z_sigma", "lat_q50", "lat_q95", "ref_q50", "ref_q95"):
        assert np.array_equal(getattr(back, k), getattr(cal, k)), k
    # a byte flipped inside the data
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match="bad.npz: (corrupt|checksum mismatch)"):
        load_calibration(bad)
    # truncated
    bad.write_bytes(p.read_bytes()[:100])
    with pytest.raises(ArtifactError, match="corrupt calibration artifact"):
        load_calibration(bad)
    # a different predictor
    other = PredictorBundle(TINY, NQ + NV, bundle.state_mean, bundle.state_std, init_params(TINY, NQ + NV, seed=2))
    with pytest.raises(ArtifactError, match="calibration was made for predictor"):
        load_calibration(p, other)
    # a sidecar that disagrees
    side = tmp_path / "cal.npz.json"
    side.write_text(side.read_text().replace(sha, "0" * 64))
    with pytest.raises(ArtifactError, match="sidecar sha256"):
        load_calibration(p)
    with pytest.raises(ArtifactError, match="no such calibration"):
        load_calibration(tmp_path / "missing.npz")
