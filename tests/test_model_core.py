"""Predictor: windows, shapes, determinism, overfitting a tiny corpus, bit-exact checkpoint resume."""
import flax
import numpy as np
import pytest

from sdo.config import PredictorConfig, PredictorTrainConfig
from sdo.model import (
    PredictorBundle, make_windows, param_count, predict, split_windows, state_stats, train_predictor, window_counts,
)
from sdo.model.windows import refine_split

TINY = PredictorConfig(n_hist=3, n_fut=8, d_model=32, heads=2, enc_layers=1, dec_layers=1, ff_dim=64, latent_dim=16,
                       latent_hidden=32, refine_steps=4, refine_blocks=2, refine_hidden=64, time_dim=16)
TRAIN = PredictorTrainConfig(batch_size=32, learning_rate=3e-3, weight_decay=0.0, coarse_steps=240,
                             refine_train_steps=60, eval_every=20, patience=100, checkpoint_every=50)
N_HINGE = 4
NQ, NV = 7 + N_HINGE, 6 + N_HINGE
QUAT_BLOCKS = np.array([[3, 4, 5, 6]])
POS_IDX = np.array([0, 1, 2] + list(range(7, NQ)))


def synthetic_clip(T, phase=0.0, speed=1.0, rate=100.0):
    """A smooth (qpos (T, NQ), qvel (T, NV)) clip: sines, a unit root quaternion turning about z."""
    t = np.arange(T) / rate
    w = 2 * np.pi * speed
    qpos = np.zeros((T, NQ))
    qvel = np.zeros((T, NV))
    qpos[:, 0] = 0.8 * t * speed
    qpos[:, 1] = 0.1 * np.sin(w * t + phase)
    qpos[:, 2] = 0.9 + 0.03 * np.cos(2 * w * t + phase)
    yaw = 0.5 * np.sin(0.5 * w * t + phase)
    qpos[:, 3], qpos[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    qvel[:, 0] = 0.8 * speed
    qvel[:, 1] = 0.1 * w * np.cos(w * t + phase)
    qvel[:, 2] = -0.06 * w * np.sin(2 * w * t + phase)
    qvel[:, 5] = 0.25 * w * np.cos(0.5 * w * t + phase)
    for j in range(N_HINGE):
        a, f = 0.3 + 0.1 * j, 1.0 + 0.5 * j
        qpos[:, 7 + j] = a * np.sin(f * w * t + phase + j)
        qvel[:, 6 + j] = a * f * w * np.cos(f * w * t + phase + j)
    return qpos, qvel


def corpus(n=3, T=60):
    return [synthetic_clip(T, phase=0.7 * i, speed=1.0 + 0.2 * i) for i in range(n)]


class MemCkpt:
    """An in-memory checkpoint store with the RunContext.ckpt interface."""

    def __init__(self):
        self.saved = []

    def save(self, step, blob):
        self.saved.append((step, bytes(blob)))

    def latest(self):
        return self.saved[-1] if self.saved else None


@pytest.fixture(scope="module")
def data():
    clips = corpus()
    mean, std = state_stats(clips)
    H, Y = make_windows(clips, TINY.n_hist, TINY.n_fut, mean, std)
    tr, ho = split_windows(window_counts(clips, TINY.n_hist, TINY.n_fut), 0.15, seed=0,
                           n_hist=TINY.n_hist, n_fut=TINY.n_fut)
    return dict(clips=clips, mean=mean, std=std, H=H, Y=Y, tr=tr, ho=ho)


@pytest.fixture(scope="module")
def trained(data):
    logs = []
    params, info = train_predictor(data["H"][data["tr"]], data["Y"][data["tr"]], data["H"][data["ho"]],
                                   data["Y"][data["ho"]], TINY, TRAIN, seed=0, log=lambda s, d: logs.append((s, d)))
    return params, info, logs


def test_windows_never_cross_clips_and_split_does_not_leak():
    clips = [np.arange(40 * 2, dtype=float).reshape(40, 2), 1000 + np.arange(50 * 2, dtype=float).reshape(50, 2)]
    H, Y = make_windows(clips, 3, 8)
    assert H.shape == (40 - 10 + 50 - 10, 3, 2) and Y.shape == (len(H), 8, 2)
    # a window is contiguous frames of one clip: consecutive rows differ by one frame (2 numbers)
    full = np.concatenate([H, Y], axis=1)[..., 0]
    assert np.all(np.diff(full, axis=1) == 2)
    counts = window_counts(clips, 3, 8)
    tr, ho = split_windows(counts, 0.2, seed=3, n_hist=3, n_fut=8)
    assert len(np.intersect1d(tr, ho)) == 0 and len(ho) > 0
    frames = lambda idx: {(int(f >= 1000), float(f)) for f in full[idx].ravel()}  # noqa: E731
    assert not frames(tr) & frames(ho)
    assert np.array_equal(split_windows(counts, 0.2, 3, 3, 8)[1], ho)
    with pytest.raises(ValueError, match="state dimensions"):
        make_windows([np.zeros((20, 2)), np.zeros((20, 3))], 3, 8)


def test_refine_split_is_disjoint_and_frame_clean():
    clips = [np.arange(120 * 2, dtype=float).reshape(120, 2), 1000 + np.arange(150 * 2, dtype=float).reshape(150, 2)]
    H, Y = make_windows(clips, 3, 8)
    full = np.concatenate([H, Y], axis=1)[..., 0]
    counts = window_counts(clips, 3, 8)
    tr, ho = split_windows(counts, 0.1, seed=0, n_hist=3, n_fut=8)
    s1, s2 = refine_split(counts, tr, 0.3, seed=0, n_hist=3, n_fut=8)
    assert len(s1) > 0 and len(s2) > 0
    assert set(s1) <= set(tr) and set(s2) <= set(tr) and not set(s1) & set(s2)
    frames = lambda idx: {float(f) for f in full[idx].ravel()}  # noqa: E731
    assert not frames(s1) & frames(s2)  # the refiner's windows share no frame with stage 1's
    assert not frames(s2) & frames(ho)
    a, b = refine_split(counts, tr, 0.0, seed=0)
    assert np.array_equal(a, tr) and np.array_equal(b, tr)
    with pytest.raises(ValueError, match="refine_fraction"):
        refine_split(counts, tr, 1.5, seed=0)


def test_mirrored_clip_is_split_like_its_source():
    from sdo.model.windows import clip_groups

    names = ["walk", "run", "walk_mirror", "run_mirror"]
    assert clip_groups(names) == ["walk", "run", "walk", "run"]
    counts = [120, 150, 120, 150]
    tr, ho = split_windows(counts, 0.1, seed=1, n_hist=3, n_fut=8, groups=clip_groups(names))
    off = np.cumsum([0] + counts)
    held = [set((ho[(ho >= off[i]) & (ho < off[i + 1])] - off[i]).tolist()) for i in range(4)]
    assert held[0] == held[2] and held[1] == held[3] and held[0]
    # without groups the mirror draws its own block (here: a different one)
    _, ho2 = split_windows(counts, 0.1, seed=1, n_hist=3, n_fut=8)
    assert set((ho2[(ho2 >= off[2]) & (ho2 < off[3])] - off[2]).tolist()) != held[0]
    assert np.array_equal(split_windows(counts[:2], 0.1, 1, 3, 8)[1], split_windows(counts[:2], 0.1, 1, 3, 8,
                                                                                   groups=names[:2])[1])


def test_zero_init_refiner_starts_from_the_coarse_future(data):
    import jax.numpy as jnp

    from sdo.model.refiner import cosine_alpha_bar
    from sdo.model.train import init_params

    H = data["H"][:4]
    p0 = init_params(TINY, NQ + NV, 0)
    out = predict(p0, TINY, H)
    th = jnp.arccos(jnp.sqrt(cosine_alpha_bar(TINY.refine_steps)))  # alpha_bar = cos^2(theta)
    shrink = float(jnp.prod(jnp.cos(jnp.diff(th))))
    np.testing.assert_allclose(np.asarray(out["refined"]), shrink * np.asarray(out["coarse"]), rtol=1e-4, atol=1e-5)
    rnd = predict(init_params(TINY.model_copy(update=dict(refine_zero_init=False)), NQ + NV, 0),
                  TINY.model_copy(update=dict(refine_zero_init=False)), H)
    assert not np.allclose(np.asarray(rnd["refined"]), shrink * np.asarray(rnd["coarse"]), atol=1e-3)


def test_shapes_and_refiner_deterministic(data, trained):
    params, _, _ = trained
    H = data["H"][:5]
    out = predict(params, TINY, H)
    D = NQ + NV
    assert out["z"].shape == (5, TINY.latent_dim)
    assert out["coarse"].shape == (5, TINY.n_fut, D) and out["refined"].shape == (5, TINY.n_fut, D)
    again = predict(params, TINY, H)
    for k in out:
        assert np.array_equal(np.asarray(out[k]), np.asarray(again[k]))
    with pytest.raises(ValueError, match="H must be"):
        predict(params, TINY, H[:, :2])


def test_tiny_model_overfits(trained):
    _, info, logs = trained
    coarse = [d["pretrain/coarse_train"] for _, d in logs if "pretrain/coarse_train" in d]
    assert coarse[-1] < coarse[0] / 10, coarse
    assert any("pretrain/heldout_refined_mse" in d and "pretrain/heldout_coarse_mse" in d for _, d in logs)
    assert {"pretrain/coarse_heldout", "pretrain/refine_train", "pretrain/refine_heldout"} <= set().union(
        *[d.keys() for _, d in logs])
    assert info["coarse_steps_run"] > 0 and info["refine_steps_run"] > 0


def test_resume_is_bit_identical(data, trained):
    params, info, logs = trained
    ck = MemCkpt()
    calls = {"n": 0}
    stops = {70, 275}  # one interruption in each stage (global steps)

    def should_stop():
        calls["n"] += 1
        return calls["n"] in stops

    args = (data["H"][data["tr"]], data["Y"][data["tr"]], data["H"][data["ho"]], data["Y"][data["ho"]], TINY, TRAIN)
    res_logs = []
    import time
    t_all = time.perf_counter()
    p, i = train_predictor(*args, seed=0, checkpoint=ck, should_stop=should_stop, log=lambda s, d: res_logs.append((s, d)))
    n_interrupts = 0
    while i["interrupted"]:
        n_interrupts += 1
        before = float(flax.serialization.msgpack_restore(ck.latest()[1])["wall_s"])  # the attempts so far
        p, i = train_predictor(*args, seed=0, checkpoint=ck, should_stop=should_stop,
                               log=lambda s, d: res_logs.append((s, d)))
    t_all = time.perf_counter() - t_all
    assert n_interrupts == 2 and i["resumed_from"] is not None
    # the resumed run's wall time counts every attempt's training, not only the last one's
    assert 0 < before < i["wall_s"] <= t_all
    import jax
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert i["heldout_refined_mse"] == info["heldout_refined_mse"]
    assert res_logs[-1] == logs[-1]


def test_resume_from_a_checkpoint_without_wall_s(data, trained):
    # checkpoints written before the training seconds were kept in them still resume, bit-identically
    params, _, _ = trained
    ck = MemCkpt()
    calls = {"n": 0}

    def should_stop():
        calls["n"] += 1
        return calls["n"] == 70

    args = (data["H"][data["tr"]], data["Y"][data["tr"]], data["H"][data["ho"]], data["Y"][data["ho"]], TINY, TRAIN)
    _, i = train_predictor(*args, seed=0, checkpoint=ck, should_stop=should_stop)
    assert i["interrupted"]
    step, blob = ck.latest()
    old = flax.serialization.msgpack_restore(blob)
    del old["wall_s"]
    ck.save(step, flax.serialization.msgpack_serialize(old))
    p, i = train_predictor(*args, seed=0, checkpoint=ck, should_stop=should_stop)
    assert not i["interrupted"] and i["resumed_from"] == step and i["wall_s"] > 0
    import jax
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p)):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_bundle_roundtrip_and_refuses_corruption(data, trained):
    params, _, _ = trained
    b = PredictorBundle(TINY, NQ + NV, data["mean"], data["std"], params)
    blob = b.to_bytes()
    b2 = PredictorBundle.from_bytes(blob)
    assert b2.fingerprint == b.fingerprint and np.array_equal(b2.state_std, b.state_std)
    out1, out2 = b.predict(data["H"][:3]), b2.predict(data["H"][:3])
    assert np.array_equal(np.asarray(out1["refined"]), np.asarray(out2["refined"]))
    with pytest.raises(ValueError, match="not a readable predictor"):
        PredictorBundle.from_bytes(blob[: len(blob) // 2])


def test_full_size_parameter_count():
    n = param_count(PredictorConfig(), NQ + NV)
    assert n["total"] == n["coarse"] + n["refine"] and 40e6 < n["total"] < 80e6

