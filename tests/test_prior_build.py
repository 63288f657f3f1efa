"""Trajectory-bound prior (Algorithm 1): causality, validity, layout checks, artifact refusals."""
from types import SimpleNamespace

import numpy as np
import pytest

from sdo.config import CalibrationConfig
from sdo.model import PredictorBundle, denormalise, init_params, normalise, predict, state_stats
from sdo.prior import ArtifactError, build_prior, calibrate, load_prior, save_prior
from test_model_core import NQ, NV, N_HINGE, QUAT_BLOCKS, TINY, corpus, synthetic_clip

LAYOUT = SimpleNamespace(nq=NQ, nv=NV, quat_blocks=QUAT_BLOCKS, joint_names=tuple(f"j{i}" for i in range(N_HINGE)))


@pytest.fixture(scope="module")
def setup():
    clips = corpus()
    mean, std = state_stats(clips)
    bundle = PredictorBundle(TINY, NQ + NV, mean, std, init_params(TINY, NQ + NV, seed=1))
    cal = calibrate({"a": synthetic_clip(50, 0.1), "b": synthetic_clip(45, 1.3, 1.4)}, ["a", "b"], bundle,
                    CalibrationConfig())
    ref = synthetic_clip(40, 0.4, 1.1)
    return bundle, cal, ref, build_prior(ref, LAYOUT, bundle, cal, name="ref")


def test_prior_contents(setup):
    bundle, cal, (qpos, qvel), prior = setup
    T = len(qpos)
    assert prior.target_qpos.shape == (T, NQ) and prior.target_qvel.shape == (T, NV)
    assert prior.E_lat.shape == prior.E_ref.shape == prior.valid.shape == (T,)
    assert not prior.valid[:3].any() and prior.valid[3:].all()
    assert np.all(prior.E_lat[:3] == 0) and np.all(prior.target_qpos[:3, 3] == 1.0)
    np.testing.assert_allclose(np.linalg.norm(prior.target_qpos[:, 3:7], axis=1), 1.0, rtol=1e-12)
    np.testing.assert_array_equal(prior.s_q, cal.state_std[:NQ])
    np.testing.assert_array_equal(prior.s_qd, cal.state_std[NQ:])
    assert np.all((prior.E_lat >= 0) & (prior.E_lat <= 3)) and np.all((prior.E_ref >= 0) & (prior.E_ref <= 3))
    # entry t is the first refined frame from history t-3..t-1, de-normalised
    t = 10
    x = np.concatenate([qpos, qvel], 1)
    hist = x[t - 3:t].copy()
    off = hist[-1, :2].copy()
    if TINY.anchor_xy:  # windows are relative to the last history frame's root x, y
        hist[:, :2] -= off
    H = normalise(hist, bundle.state_mean, bundle.state_std)[None].astype(np.float32)
    out = predict(bundle.params, TINY, H)
    first = denormalise(np.asarray(out["refined"])[0, 0].astype(np.float64), bundle.state_mean, bundle.state_std)
    if TINY.anchor_xy:
        first[:2] += off
    first[3:7] /= np.linalg.norm(first[3:7])
    np.testing.assert_allclose(np.concatenate([prior.target_qpos[t], prior.target_qvel[t]]), first, rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(prior.E_lat[t], cal.E_lat(np.asarray(out["z"], np.float64))[0], rtol=1e-5, atol=1e-6)


def test_prior_never_sees_future_states(setup):
    bundle, cal, (qpos, qvel), prior = setup
    k = 20
    q2, v2 = qpos.copy(), qvel.copy()
    q2[k:, 7:] += 0.7
    v2[k:] *= -2.0
    p2 = build_prior((q2, v2), LAYOUT, bundle, cal, name="ref")
    for f in ("target_qpos", "target_qvel", "E_lat", "E_ref", "valid"):
        a, b = getattr(prior, f), getattr(p2, f)
        assert np.array_equal(a[: k + 1], b[: k + 1]), f  # entries t <= k use states < k only
    assert not np.array_equal(prior.target_qpos[k + 1:], p2.target_qpos[k + 1:])


def test_non_finite_entries_invalid_and_zeroed(setup):
    bundle, cal, (qpos, qvel), _ = setup
    q2 = qpos.copy()
    q2[15, 8] = np.nan
    p = build_prior((q2, qvel), LAYOUT, bundle, cal)
    assert not p.valid[16:19].any() and p.valid[19:].all() and p.valid[3:16].all()
    assert np.all(np.isfinite(p.target_qpos)) and np.all(p.E_ref[16:19] == 0)
    assert np.all(p.target_qpos[16:19, 3] == 1.0) and np.all(p.target_qpos[16:19, 7:] == 0)


def test_prior_artifact_roundtrip_and_refusals(setup, tmp_path):
    _, _, _, prior = setup
    path = tmp_path / "prior.npz"
    save_prior(prior, path)
    back = load_prior(path, LAYOUT)
    for f in ("target_qpos", "target_qvel", "E_lat", "E_ref", "valid", "s_q", "s_qd"):
        assert np.array_equal(getattr(back, f), getattr(prior, f)), f
    swapped = SimpleNamespace(**{**vars(LAYOUT), "joint_names": tuple(reversed(LAYOUT.joint_names))})
    with pytest.raises(ArtifactError, match="joint order differ"):
        load_prior(path, swapped)
    moved = SimpleNamespace(**{**vars(LAYOUT), "quat_blocks": np.array([[0, 1, 2, 3]])})
    with pytest.raises(ArtifactError, match="does not match the model"):
        load_prior(path, moved)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 3] ^= 0x10
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match="bad.npz"):
        load_prior(bad, LAYOUT)
    with pytest.raises(ValueError, match="state dimension"):
        build_prior(np.zeros((20, NQ + NV + 1)), LAYOUT, setup[0], setup[1])
