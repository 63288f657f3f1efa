"""Issue 18: forecast baselines, the residual / heading-frame predictor, prior sanity, block bootstrap,
role separation against the formal reference's clips."""
from types import SimpleNamespace

import numpy as np
import pytest

from sdo.config import PredictorConfig, RolesConfig
from sdo.model import init_params, predict
from sdo.model.forecast import (constant_velocity, eval_stats, eval_windows, fit_linear, forecast_rows, hold_last,
                                horizon_mse, linear_forecast, state_parts)
from sdo.model.windows import heading_windows, rotate_yaw, yaw_of
from sdo.prior.analysis import block_bootstrap_indices, spearman_table
from sdo.prior.build import Prior
from sdo.prior.sanity import SANITY_COLUMNS, perfect_tracker_distances, sanity_rows, sanity_verdict
from test_model_core import NQ, NV, N_HINGE, QUAT_BLOCKS, TINY, synthetic_clip

D = NQ + NV
LAYOUT = SimpleNamespace(nq=NQ, nv=NV, quat_blocks=QUAT_BLOCKS, joint_names=tuple(f"j{i}" for i in range(N_HINGE)))


def constant_velocity_clip(T=80, seed=0):
    """qpos moving at a constant rate (root quaternion fixed), qvel constant: constant velocity is exact."""
    rng = np.random.default_rng(seed)
    q0, dq = rng.normal(size=NQ), 0.01 * rng.normal(size=NQ)
    dq[3:7] = 0.0
    q0[3:7] = [1.0, 0.0, 0.0, 0.0]
    qpos = q0[None] + np.arange(T)[:, None] * dq[None]
    qvel = np.repeat(rng.normal(size=NV)[None], T, axis=0)
    return qpos, qvel


def test_baselines_on_a_constant_velocity_clip():
    clips = [constant_velocity_clip(80, s) for s in range(3)]
    H, Y, off = eval_windows(clips, 3, 8)
    assert H.shape == (3 * (80 - 3 - 8 + 1), 3, D) and np.allclose(H[:, -1, :2], 0.0) and off.shape == (len(H), 2)
    mean, std = eval_stats(clips, 3, 8)
    parts = state_parts(NQ, D, QUAT_BLOCKS)
    cv = constant_velocity(H, 8, NQ, QUAT_BLOCKS)
    np.testing.assert_allclose(cv, Y, atol=1e-10)  # exact
    hl = hold_last(H, 8)
    assert np.all(hl == H[:, -1:, :])
    # hold-last's error grows with the square of the horizon on a constant-rate qpos, is 0 on constant qvel
    rows = {(r["horizon"], r["part"]): r["mse"] for r in horizon_mse(hl, Y, mean, std, [1, 2, 4], parts)}
    assert rows[(1, "velocities")] == 0.0 and rows[(1, "root_rot")] == 0.0
    np.testing.assert_allclose(rows[(2, "joints")], 4 * rows[(1, "joints")], rtol=1e-9)
    np.testing.assert_allclose(rows[(4, "joints")], 16 * rows[(1, "joints")], rtol=1e-9)
    manual = np.mean(((hl[:, 3, :] - Y[:, 3, :]) / std) ** 2)
    np.testing.assert_allclose(rows[(4, "all")], manual, rtol=1e-12)
    # the ridge baseline is linear in the history: nearly exact here with a tiny penalty
    W = fit_linear(H, Y, mean, std, alpha=1e-8)
    np.testing.assert_allclose(linear_forecast(W, H, mean, std, 8), Y, atol=1e-5)
    out = forecast_rows(H, Y, bundle=None, W=W, mean=mean, std=std, horizons=[1, 8], nq=NQ, quat_blocks=QUAT_BLOCKS)
    by = {(r["forecast"], r["horizon"], r["part"]): r["mse"] for r in out}
    assert by[("constant_velocity", 8, "all")] < 1e-18 and by[("hold_last", 8, "all")] > 1e-3
    assert by[("linear", 8, "all")] < 1e-8


def test_residual_head_at_zero_is_hold_last():
    cfg = TINY.model_copy(update={"residual": True})
    params = init_params(cfg, D, seed=3)
    H = np.random.default_rng(0).normal(size=(5, 3, D)).astype(np.float32)
    out = predict(params, cfg, H)
    last = np.repeat(H[:, -1:, :], cfg.n_fut, axis=1)
    # zero-initialised heads: coarse is exactly the last history frame, and so is the refined future
    np.testing.assert_array_equal(np.asarray(out["coarse"]), last)
    np.testing.assert_allclose(np.asarray(out["refined"]), last, atol=1e-6)
    # any other weights, head forced to zero: still hold-last (the head is the only path to the output)
    import jax

    p2 = jax.tree.map(lambda a: a + 0.1, params)
    p2["coarse"]["out_proj"] = jax.tree.map(lambda a: a * 0.0, p2["coarse"]["out_proj"])
    p2["refine"]["out_proj"] = jax.tree.map(lambda a: a * 0.0, p2["refine"]["out_proj"])
    out2 = predict(p2, cfg, H)
    np.testing.assert_allclose(np.asarray(out2["coarse"]), last, atol=1e-6)
    # the refiner with a zero head shrinks the residual (here zero) towards hold-last, never elsewhere
    np.testing.assert_allclose(np.asarray(out2["refined"]), last, atol=1e-5)
    # without the residual parameterisation the same zero head gives the normalised origin, not hold-last
    p3 = init_params(TINY, D, seed=3)
    p3["coarse"]["out_proj"] = jax.tree.map(lambda a: a * 0.0, p3["coarse"]["out_proj"])
    assert np.allclose(np.asarray(predict(p3, TINY, H)["coarse"]), 0.0, atol=1e-6)


def test_linear_residual_base_is_the_ridge_forecast_with_zero_heads():
    """residual_base: linear -- a predictor whose heads output zero is the ridge forecast fitted on its
    training windows (the same closed form as the ``linear`` baseline), and training starts there."""
    import jax

    from sdo.model.linear import fit_ridge_residual, ridge_forecast
    from sdo.model.train import fixed_params

    cfg = TINY.model_copy(update={"residual": True, "residual_base": "linear", "residual_ridge_alphas": (1.0,)})
    rng = np.random.default_rng(1)
    X = np.cumsum(rng.normal(size=(64, 3 + cfg.n_fut, D)), axis=1).astype(np.float32) * 0.1
    H, Y = X[:, :3], X[:, 3:]
    fx, choice = fixed_params(H, Y, cfg)
    assert [c["horizon"] for c in choice] == list(range(1, cfg.n_fut + 1))
    assert {c["alpha"] for c in choice} == {1.0}
    W = fit_ridge_residual(H, Y, 1.0)
    if all(c["towards"] == "hold_last" for c in choice):
        np.testing.assert_allclose(np.asarray(fx["res_base"]), W, rtol=1e-4, atol=1e-5)
    W = np.asarray(fx["res_base"], np.float64)
    ridge = ridge_forecast(W, H, cfg.n_fut)
    # the heads' unit is the spread of what is left after the ridge forecast, not after hold-last
    np.testing.assert_allclose(np.asarray(fx["res_scale"]), np.maximum((Y - ridge).std(axis=0), 1e-3), rtol=1e-4)
    params = {**init_params(cfg, D, seed=3), **fx}
    out = predict(params, cfg, H)
    np.testing.assert_allclose(np.asarray(out["coarse"]), ridge, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out["refined"]), ridge, atol=1e-4)
    # the base is not hold-last: on this random walk the ridge forecast differs from the last frame
    assert np.abs(ridge - H[:, -1:, :]).max() > 1e-2
    # other trained weights, heads forced to zero: still the ridge forecast
    p2 = jax.tree.map(lambda a: a + 0.1, {"coarse": params["coarse"], "refine": params["refine"]})
    p2["coarse"]["out_proj"] = jax.tree.map(lambda a: a * 0.0, p2["coarse"]["out_proj"])
    p2["refine"]["out_proj"] = jax.tree.map(lambda a: a * 0.0, p2["refine"]["out_proj"])
    out2 = predict({**p2, **fx}, cfg, H)
    np.testing.assert_allclose(np.asarray(out2["coarse"]), ridge, atol=1e-4)
    # the base needs the residual parameterisation, and the new fields keep old identities at defaults
    with pytest.raises(ValueError, match="residual_base='linear' needs residual"):
        PredictorConfig(residual_base="linear")
    dumped = PredictorConfig(residual=True).model_dump()
    assert "residual_base" not in dumped and "residual_ridge_alphas" not in dumped
    assert cfg.model_dump()["residual_base"] == "linear"


def test_coarse_early_stopping_keeps_the_base_when_training_only_hurts():
    """A residual predictor's starting point (zero heads: its base forecast) competes in stage 1's early
    stopping: trained on noise the held-out loss only rises, and the coarse future stays the base."""
    from sdo.config import PredictorTrainConfig
    from sdo.model import train_predictor
    from sdo.model.train import fixed_params

    cfg = TINY.model_copy(update={"residual": True, "residual_base": "linear"})
    rng = np.random.default_rng(4)
    X = np.cumsum(rng.normal(size=(96, 3 + cfg.n_fut, D)), axis=1).astype(np.float32) * 0.1
    H, Y = X[:64, :3], X[:64, 3:]
    Hv, Yv = X[64:, :3], X[64:, 3:]
    Y = Y + rng.normal(size=Y.shape).astype(np.float32)  # training targets are noise around the walk
    tc = PredictorTrainConfig(batch_size=16, learning_rate=3e-2, weight_decay=0.0, coarse_steps=40,
                              refine_train_steps=10, eval_every=10, patience=2, checkpoint_every=100)
    params, info = train_predictor(H, Y, Hv, Yv, cfg, tc, seed=0)
    fx, _ = fixed_params(H, Y, cfg, Hv, Yv)
    base = np.asarray(predict({**init_params(cfg, D, seed=0), **fx}, cfg, Hv)["coarse"])
    got = np.asarray(predict(params, cfg, Hv)["coarse"])
    losses = [np.mean((got - Yv) ** 2), np.mean((base - Yv) ** 2)]
    assert info["coarse_stopped_early"] and info["residual_base_choice"]
    np.testing.assert_allclose(got, base, atol=1e-5)
    assert losses[0] == pytest.approx(losses[1], rel=1e-4)


def test_ridge_selection_per_horizon_and_constant_velocity_weights():
    """select_ridge: constant velocity in the ridge form is exact on a constant-rate clip, a huge
    penalty towards it gives it back, and each horizon takes the candidate best on the selection set."""
    from sdo.model.linear import constant_velocity_weights, ridge_forecast, select_ridge

    clips = [constant_velocity_clip(80, s) for s in range(3)]
    H, Y, _ = eval_windows(clips, 3, 8)
    W0 = constant_velocity_weights(3, 8, D, NQ)
    np.testing.assert_allclose(ridge_forecast(W0, H, 8), constant_velocity(H, 8, NQ, QUAT_BLOCKS), atol=1e-10)
    W, choice = select_ridge(H[::2], Y[::2], H[1::2], Y[1::2], alphas=(1e9,), nq=NQ)
    assert all(c["towards"] == "constant_velocity" for c in choice)  # hold-last is far worse here
    np.testing.assert_allclose(ridge_forecast(W, H, 8), Y, atol=1e-6)
    # on a random walk, horizon by horizon, the chosen columns are the best candidate's on the selection set
    rng = np.random.default_rng(2)
    Xw = np.cumsum(rng.normal(size=(120, 11, D)), axis=1)
    Hf, Yf, Hs, Ys = Xw[:80, :3], Xw[:80, 3:], Xw[80:, :3], Xw[80:, 3:]
    alphas = (0.01, 100.0)
    W, choice = select_ridge(Hf, Yf, Hs, Ys, alphas, nq=NQ)
    e = ((ridge_forecast(W, Hs, 8) - Ys) ** 2).mean(axis=(0, 2))
    for m, c in enumerate(choice):
        assert c["mse"] == pytest.approx(e[m], rel=1e-9)
    from sdo.model.linear import fit_ridge_residual

    for a in alphas:
        for W0 in (None, constant_velocity_weights(3, 8, D, NQ)):
            Wc = fit_ridge_residual(Hf, Yf, a, W0)
            ec = ((ridge_forecast(Wc, Hs, 8) - Ys) ** 2).mean(axis=(0, 2))
            assert np.all(e <= ec + 1e-12)
    # refit_on: the same choice, the weights fitted again on the given windows
    Hu, Yu = np.concatenate([Hf, Hs]), np.concatenate([Yf, Ys])
    W2, choice2 = select_ridge(Hf, Yf, Hs, Ys, alphas, nq=NQ, refit_on=(Hu, Yu))
    assert choice2 == choice
    c0 = choice[0]
    W0 = constant_velocity_weights(3, 8, D, NQ) if c0["towards"] == "constant_velocity" else None
    np.testing.assert_allclose(W2[:, :D], fit_ridge_residual(Hu, Yu, c0["alpha"], W0)[:, :D], rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="alphas"):
        select_ridge(Hf, Yf, Hs, Ys, (-1.0,), nq=NQ)


def test_heading_frame_round_trip_and_invariance():
    qpos, qvel = synthetic_clip(40, 0.3, 1.2)
    x = np.concatenate([qpos, qvel], 1)
    H = x[None, 10:13].copy()
    H[:, :, :2] -= H[:, -1:, :2]
    Hc, _, psi = heading_windows(H, None, NQ)
    assert abs(yaw_of(Hc[0, -1, 3:7])) < 1e-12  # the last frame faces +x
    back = rotate_yaw(Hc, psi, NQ)
    back[..., 3:7] *= np.sign(np.sum(back[..., 3:7] * H[..., 3:7], axis=-1, keepdims=True))  # q ~ -q
    np.testing.assert_allclose(back, H, atol=1e-12)
    assert Hc[0, -1, 3] >= 0.0
    # the same window turned by any yaw has the same heading-frame form
    for turn in (0.7, -2.5, 3.0):
        Ht = rotate_yaw(H, np.array([turn]), NQ)
        np.testing.assert_allclose(heading_windows(Ht, None, NQ)[0], Hc, atol=1e-10)
    # unit quaternions stay unit, the body-frame angular velocity and hinges do not change
    np.testing.assert_allclose(np.linalg.norm(Hc[..., 3:7], axis=-1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(Hc[..., 7:NQ], H[..., 7:NQ])
    np.testing.assert_array_equal(Hc[..., NQ + 3:], H[..., NQ + 3:])


def test_heading_predictor_needs_anchor():
    from sdo.model.transformer import check_config

    with pytest.raises(ValueError, match="heading_invariant needs anchor_xy"):
        check_config(TINY.model_copy(update={"heading_invariant": True, "anchor_xy": False}))


def test_new_predictor_fields_keep_old_identities():
    assert "residual" not in PredictorConfig().model_dump()
    assert PredictorConfig(residual=True).model_dump()["residual"] is True


def _ref_and_prior(target_q, target_qd, qpos, qvel, s_q=None, s_qd=None):
    T = len(qpos)
    valid = np.arange(T) >= 3
    return SimpleNamespace(qpos=qpos, qvel=qvel), Prior(target_q, target_qd, np.zeros(T), np.zeros(T), valid,
                                                         np.full(NQ, 0.1) if s_q is None else s_q,
                                                         np.full(NV, 0.5) if s_qd is None else s_qd)


def test_sanity_of_a_prior_that_is_the_reference():
    qpos, qvel = synthetic_clip(50, 0.2, 1.0)
    ref, prior = _ref_and_prior(qpos.copy(), qvel.copy(), qpos, qvel)
    t, d_prior, d_hold = perfect_tracker_distances(ref, prior, LAYOUT)
    assert list(t) == list(range(3, 50))
    assert np.all(d_prior == 0.0) and np.all(d_hold > 0.0)
    rows = sanity_rows("m", "ref", "formal", d_prior, d_hold, [0.5, 4.0, 16.0])
    assert [list(r) for r in rows] == [SANITY_COLUMNS] * 3
    assert all(r["median_d_prior"] == 0.0 and r["mean_agreement_perfect_tracker"] == 1.0 for r in rows)
    assert sanity_verdict(rows, 0.5, 0.9) is None
    # a prior one frame late is exactly hold-last: median equal, so it passes the median part only if
    # the agreement is high enough
    late_q, late_qd = np.roll(qpos, 1, axis=0), np.roll(qvel, 1, axis=0)
    ref, prior = _ref_and_prior(late_q, late_qd, qpos, qvel)
    _, d_prior, d_hold = perfect_tracker_distances(ref, prior, LAYOUT)
    np.testing.assert_allclose(d_prior, d_hold)
    # a prior far off fails, with a one-line warning that says why
    ref, prior = _ref_and_prior(qpos + 1.0, qvel + 3.0, qpos, qvel)
    _, d_prior, d_hold = perfect_tracker_distances(ref, prior, LAYOUT)
    rows = sanity_rows("m", "ref", "formal", d_prior, d_hold, [0.5])
    v = sanity_verdict(rows, 0.5, 0.9)
    assert v and "hold-last" in v and "agreement" in v and "\n" not in v


def test_block_bootstrap_respects_clips_and_blocks():
    groups = np.array(["a"] * 10 + ["b"] * 7)
    idx = block_bootstrap_indices(groups, 50, 4, seed=0)
    assert idx.shape == (50, 17)
    assert np.all(idx[:, :10] < 10) and np.all(idx[:, 10:] >= 10)  # each clip keeps its share
    # within a block, indices are consecutive
    assert np.all(np.diff(idx[:, :4], axis=1) == 1)
    e = np.arange(17.0)
    err = {1: e + np.random.default_rng(1).normal(size=17)}
    t1 = spearman_table({"E": e}, err, 200, 0, groups=groups, block=4)
    t2 = spearman_table({"E": e}, err, 200, 0)
    assert t1["rho"].iloc[0] == t2["rho"].iloc[0]  # the point estimate does not depend on the resampling
    assert t1["ci_low"].iloc[0] <= t1["rho"].iloc[0] <= t1["ci_high"].iloc[0]
    # clip b (7 windows) is made of 2 blocks of 4: too few, and the table says so
    assert t1["blocks"].iloc[0] == 2 and t2["blocks"].iloc[0] == 17
    from analysis.stats import bootstrap_warning

    w = bootstrap_warning(t1, "energy table")
    assert w is not None and "only 2 block(s)" in w
    assert bootstrap_warning(t2, "energy table") is None
    assert bootstrap_warning(spearman_table({"E": e}, err, 50, 0, groups=groups, block=2), "x") is None  # 4 and 5 blocks
    assert bootstrap_warning(t1.drop(columns="blocks"), "x") is None  # a table stored before the column existed


def test_roles_refuse_calibration_on_formal_clips():
    from sdo.config import ReferenceConfig
    from sdo.data.build import resolve_roles
    from sdo.data.dataset import DatasetError

    trajs = {n: SimpleNamespace(collection=c) for n, c in
             (("walk", "deepmimic"), ("run", "deepmimic"), ("jump", "deepmimic"), ("0walk_forward", "walker"),
              ("turn_left0", "walker"), ("walk_turn", "reference"), ("run_mirror", "deepmimic"))}
    refs = [ReferenceConfig(segments=["walker/0walk_forward", "walker/turn_left0"])]
    good = RolesConfig(pretrain=["deepmimic/jump", "walker/*"], calibration=["deepmimic/walk"],
                       validation=["deepmimic/run"], formal=["walk_turn"])
    assert resolve_roles(good, trajs, refs)["calibration"] == ("walk",)
    bad = good.model_copy(update={"calibration": ["walker/turn_left0"], "allow_overlap": [("pretrain", "calibration")]})
    with pytest.raises(DatasetError, match="roles.calibration: clip 'turn_left0' is a source clip of the formal "
                                           "reference 'walk_turn'"):
        resolve_roles(bad, trajs, refs)
    ok = bad.model_copy(update={"allow_overlap": [("calibration", "formal"), ("pretrain", "calibration")]})
    assert resolve_roles(ok, trajs, refs)["calibration"] == ("turn_left0",)
    with pytest.raises(DatasetError, match="roles.validation: clip '0walk_forward'"):
        resolve_roles(good.model_copy(update={"validation": ["walker/0walk_forward"],
                                              "allow_overlap": [("pretrain", "validation")]}), trajs, refs)
    # a mirrored copy is the same clip as its source
    with pytest.raises(DatasetError, match="'run_mirror' is in both 'calibration' and 'validation'"):
        resolve_roles(good.model_copy(update={"calibration": ["deepmimic/run_mirror"]}), trajs, refs)
