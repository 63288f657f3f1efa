"""History/future windows for the high-level predictor (Sec. 3.1, Eqs. 1-2; Sec. 3.3).

A clip's state is ``x_t = concat(qpos_t, qvel_t)`` (T, D). The window at anchor ``t`` (with
``n_hist <= t <= T - n_fut``) is the history ``H = x[t-n_hist:t]`` and the future ``Y = x[t:t+n_fut]``.
Windows are built per clip, so none crosses a clip boundary.

Inputs are "clips": a (T, D) state array, a ``(qpos, qvel)`` pair, or any object with ``qpos`` and
``qvel`` attributes (``sdo.data.dataset.Trajectory``). Nothing here imports ``sdo.data``.

Normalisation is ``(x - mean) / std`` with ``std`` floored at ``STD_FLOOR`` (1e-3, in the state's
physical units: m, rad, m/s, rad/s, quaternion components). A dimension that never moves in the corpus
(a joint held still) would otherwise get a 1e-6 scale and turn numerical noise into huge normalised
values; 1e-3 is far below any moving joint's spread, so every moving dimension keeps its true scale.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

STD_FLOOR = 1e-3


def clip_states(clip: Any, where: str = "clip") -> np.ndarray:
    """The (T, D) float64 state of one clip (see the module docstring for accepted forms)."""
    if hasattr(clip, "qpos") and hasattr(clip, "qvel"):
        qpos, qvel = clip.qpos, clip.qvel
    elif isinstance(clip, tuple) and len(clip) == 2:
        qpos, qvel = clip
    else:
        x = np.asarray(clip, dtype=np.float64)
        if x.ndim != 2:
            raise ValueError(f"{where}: state must be (T, D), got shape {x.shape}")
        return x
    qpos, qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
    if qpos.ndim != 2 or qvel.ndim != 2 or len(qpos) != len(qvel):
        raise ValueError(f"{where}: qpos {qpos.shape} and qvel {qvel.shape} must be (T, nq) and (T, nv)")
    return np.concatenate([qpos, qvel], axis=1)


def _all_states(clips: Sequence[Any]) -> list[np.ndarray]:
    xs = [clip_states(c, f"clip {i}") for i, c in enumerate(clips)]
    if not xs:
        raise ValueError("windows: no clips given")
    dims = {x.shape[1] for x in xs}
    if len(dims) != 1:
        raise ValueError(f"windows: clips have different state dimensions {sorted(dims)}")
    return xs


def state_stats(clips: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std (population, floored at STD_FLOOR) over every frame of ``clips``."""
    x = np.concatenate(_all_states(clips), axis=0)
    if not np.all(np.isfinite(x)):
        raise ValueError("state_stats: clips contain non-finite states")
    return x.mean(axis=0), np.maximum(x.std(axis=0), STD_FLOOR)


def normalise(x, mean, std):
    """``(x - mean) / max(std, STD_FLOOR)``: the model-space state (Eq. 2's x tilde)."""
    return (x - mean) / np.maximum(std, STD_FLOOR)


def denormalise(x, mean, std):
    """Inverse of :func:`normalise`."""
    return x * np.maximum(std, STD_FLOOR) + mean


def window_counts(clips: Sequence[Any], n_hist: int = 3, n_fut: int = 30) -> list[int]:
    """Number of windows each clip gives: ``max(0, T - n_hist - n_fut + 1)``."""
    return [max(0, len(x) - n_hist - n_fut + 1) for x in _all_states(clips)]


def make_windows(
    clips: Sequence[Any],
    n_hist: int = 3,
    n_fut: int = 30,
    mean=None,
    std=None,
    dtype=np.float32,
    anchor: Sequence[int] | None = None,
    heading_nq: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """History ``H`` (B, n_hist, D) and future ``Y`` (B, n_fut, D) windows of every clip, clip by clip.

    Windows appear in clip order, anchors ascending within a clip. With ``anchor`` (state indices,
    e.g. the root's ground-plane x, y), every window is first expressed relative to its last history
    frame in those dimensions (:func:`anchor_windows`). With ``mean``/``std`` the windows are then
    normalised (:func:`normalise`); both or neither must be given. With ``heading_nq`` (the state's
    nq) the anchored windows are also rotated into their last history frame's heading frame
    (:func:`heading_windows`) before normalisation.
    """
    if n_hist < 1 or n_fut < 1:
        raise ValueError(f"make_windows: n_hist={n_hist} and n_fut={n_fut} must be >= 1")
    if (mean is None) != (std is None):
        raise ValueError("make_windows: give both mean and std, or neither")
    xs = _all_states(clips)
    D = xs[0].shape[1]
    Hs, Ys = [], []
    for x in xs:
        n = len(x) - n_hist - n_fut + 1
        if n <= 0:
            continue
        anchors = np.arange(n_hist, n_hist + n)
        H = x[anchors[:, None] + np.arange(-n_hist, 0)[None, :]]
        Y = x[anchors[:, None] + np.arange(n_fut)[None, :]]
        if anchor is not None:
            H, Y, _ = anchor_windows(H, Y, anchor)
        if heading_nq is not None:
            H, Y, _ = heading_windows(H, Y, heading_nq)
        if mean is not None:
            H, Y = normalise(H, mean, std), normalise(Y, mean, std)
        Hs.append(H)
        Ys.append(Y)
    if not Hs:
        return np.zeros((0, n_hist, D), dtype), np.zeros((0, n_fut, D), dtype)
    return np.concatenate(Hs).astype(dtype), np.concatenate(Ys).astype(dtype)


def clip_groups(names: Sequence[str]) -> list[str]:
    """Split groups of clips: a mirrored copy (``<name>_mirror``) belongs with its source clip."""
    return [n[: -len("_mirror")] if n.endswith("_mirror") else n for n in names]


def split_windows(
    counts: Sequence[int], heldout_fraction: float, seed: int, n_hist: int = 3, n_fut: int = 30,
    groups: Sequence[Any] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic train / held-out split of the windows of :func:`make_windows`, by contiguous blocks.

    Overlapping windows share frames, so a random per-window split would leak held-out frames into
    training. Per clip with ``n`` windows, one contiguous block of ``ceil(heldout_fraction * n)``
    windows is held out; its start is drawn from ``numpy.random.default_rng([seed, clip_index])``.
    The ``n_hist + n_fut - 1`` windows on each side of the block share frames with it and are dropped,
    so no frame of a held-out window appears in any training window. A clip too short to hold a block
    and a clean gap (``n < 2 * gap + 2``) goes entirely to training. ``groups`` (one label per clip,
    e.g. :func:`clip_groups`) makes clips of one group draw the same block (from the group's first
    clip index), so a held-out block's mirror image is held out too instead of leaking into training.
    Returns index arrays into the concatenated windows (train, heldout), both ascending.
    """
    if not 0.0 <= heldout_fraction < 1.0:
        raise ValueError(f"split_windows: heldout_fraction must be in [0, 1), got {heldout_fraction}")
    gap = n_hist + n_fut - 1
    train, held = [], []
    offset = 0
    if groups is not None and len(groups) != len(counts):
        raise ValueError(f"split_windows: {len(groups)} group labels for {len(counts)} clips")
    first: dict = {}
    key_of = [first.setdefault(g, i) for i, g in enumerate(groups)] if groups is not None else range(len(counts))
    for ci, n in enumerate(counts):
        idx = np.arange(offset, offset + n)
        offset += n
        k = int(np.ceil(heldout_fraction * n))
        if k == 0 or n < 2 * gap + 2 or n - k - gap < 1:
            train.append(idx)
            continue
        start = int(np.random.default_rng([seed, key_of[ci]]).integers(0, n - k + 1))
        held.append(idx[start : start + k])
        keep = np.ones(n, bool)
        keep[max(0, start - gap) : start + k + gap] = False
        train.append(idx[keep])
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0, np.int64)  # noqa: E731
    return cat(train), cat(held)


def refine_split(
    counts: Sequence[int], train: np.ndarray, fraction: float, seed: int, n_hist: int = 3, n_fut: int = 30,
    groups: Sequence[Any] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Cross-fitting split of the training windows ``train`` into (stage-1, refiner) index arrays.

    A second :func:`split_windows` with ``fraction`` (its blocks drawn from ``seed + 7919``) marks one
    contiguous block per clip for the refiner; the windows that share frames with such a block are
    dropped from both sets, so no frame of a refiner window is seen by stage 1. ``fraction = 0``
    gives ``(train, train)``: both stages on all training windows.
    """
    train = np.asarray(train, np.int64)
    if fraction == 0.0:
        return train, train
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"refine_split: refine_fraction must be in [0, 1), got {fraction}")
    keep1, block = split_windows(counts, fraction, seed + 7919, n_hist, n_fut, groups)
    return np.intersect1d(train, keep1), np.intersect1d(train, block)


def anchor_windows(H, Y, anchor: Sequence[int]):
    """Express physical windows relative to the last history frame in the ``anchor`` dimensions.

    ``H`` (B, N, D), ``Y`` (B, M, D) or None. The root's ground-plane position is the one part of the
    state whose value is arbitrary (a walk 10 m from the origin is the same motion): subtracting
    the last history frame's x, y makes the predictor translation-invariant in the ground plane, so
    a long reference far from where the corpus clips were recorded is not out of distribution.
    Returns ``(H, Y, offset)`` with ``offset`` (B, len(anchor)) to add back to predictions.
    """
    idx = np.asarray(anchor, dtype=int)
    off = np.asarray(H)[:, -1, idx]
    H = np.array(H, dtype=np.float64, copy=True)
    H[:, :, idx] -= off[:, None, :]
    if Y is not None:
        Y = np.array(Y, dtype=np.float64, copy=True)
        Y[:, :, idx] -= off[:, None, :]
    return H, Y, off


def window_state_stats(clips: Sequence[Any], n_hist: int, n_fut: int,
                       anchor: Sequence[int] | None = None,
                       heading_nq: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (floored at STD_FLOOR) over every frame of every (anchored) window of ``clips``:
    the model-input normalisation when windows are anchored (otherwise equal to :func:`state_stats`
    up to the weighting of frames)."""
    if anchor is None and heading_nq is None:
        return state_stats(clips)
    H, Y = make_windows(clips, n_hist, n_fut, dtype=np.float64, anchor=anchor, heading_nq=heading_nq)
    if len(H) == 0:
        return state_stats(clips)
    x = np.concatenate([H.reshape(-1, H.shape[2]), Y.reshape(-1, Y.shape[2])])
    return x.mean(axis=0), np.maximum(x.std(axis=0), STD_FLOOR)


def anchor_of(cfg: Any) -> tuple[int, int] | None:
    """The anchored dimensions of a ``PredictorConfig`` (root x, y) or None."""
    return (0, 1) if getattr(cfg, "anchor_xy", False) else None


# ------------------------------------------------------------------------------ heading frame
# The humanoid's state (sdo.data.dataset.Trajectory): qpos = root position (3, z-up), root quaternion
# (w, x, y, z), hinges; qvel = root linear velocity (3, world frame), root angular velocity (3, body
# frame), hinge velocities. So nv = nq - 1 and D = nq + nv = 2 nq - 1.
def nq_of_state_dim(D: int) -> int:
    """qpos width of a free-root + hinges state of dimension ``D`` (D = 2 nq - 1)."""
    if D % 2 != 1 or D < 13:
        raise ValueError(f"heading frame: state dimension {D} is not a free root + hinges state (2 nq - 1)")
    return (D + 1) // 2


def yaw_of(quat_wxyz) -> np.ndarray:
    """Heading: yaw of the body's forward (X) axis projected on the floor (radians), quaternion (..., 4)."""
    q = np.asarray(quat_wxyz, np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z)


def _quat_mul(a, b):
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def rotate_yaw(X, psi, nq: int) -> np.ndarray:
    """States ``X`` (B, T, D) rotated by ``psi`` (B,) about the vertical axis through the origin:
    root x, y, root quaternion (left-multiplied by the yaw quaternion) and root linear velocity x, y;
    the root angular velocity is in the body frame and the hinges are local, so they do not change."""
    X = np.array(X, dtype=np.float64, copy=True)
    psi = np.asarray(psi, np.float64)[:, None]
    c, s = np.cos(psi), np.sin(psi)
    for i, j in ((0, 1), (nq, nq + 1)):
        a, b = X[..., i].copy(), X[..., j].copy()
        X[..., i], X[..., j] = c * a - s * b, s * a + c * b
    qz = np.stack([np.cos(psi / 2), np.zeros_like(psi), np.zeros_like(psi), np.sin(psi / 2)], axis=-1)
    X[..., 3:7] = _quat_mul(qz, X[..., 3:7])
    return X


def heading_windows(H, Y, nq: int):
    """Express (anchored) windows in the heading frame of their last history frame: everything rotated
    by ``-psi``, ``psi`` the yaw of the last history frame's root (so that frame faces +x). A walk
    towards any direction is then the same input. Returns ``(H, Y, psi)``; undo with
    ``rotate_yaw(X, psi, nq)`` (up to the sign of the root quaternion)."""
    H = np.asarray(H, np.float64)
    psi = yaw_of(H[:, -1, 3:7])
    Hc = rotate_yaw(H, -psi, nq)
    Yc = None if Y is None else rotate_yaw(Y, -psi, nq)
    # q and -q are one rotation: give every window the sign whose last history quaternion has w >= 0,
    # so that one motion is one input whatever its heading (the un-rotated forecast may differ in sign)
    sign = np.where(Hc[:, -1, 3] < 0, -1.0, 1.0)[:, None, None]
    Hc[..., 3:7] *= sign
    if Yc is not None:
        Yc[..., 3:7] *= sign
    return Hc, Yc, psi


def heading_of(cfg: Any, state_dim: int) -> int | None:
    """nq when a ``PredictorConfig`` asks for heading-invariant windows, else None."""
    return nq_of_state_dim(state_dim) if getattr(cfg, "heading_invariant", False) else None
