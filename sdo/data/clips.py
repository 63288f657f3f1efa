"""DeepMimic motion clips: discovery in pybullet's data directory, reading and validation.

A clip file is JSON with ``Loop`` ("wrap" = cyclic, or "none") and ``Frames``: one row a frame of 44
numbers -- frame duration (s), root position (3), root quaternion (w,x,y,z), chest quat (4), neck quat (4),
right hip quat (4), right knee (1), right ankle quat (4), right shoulder quat (4), right elbow (1), then
the same for the left side. Rotations are local (child relative to parent), y is up, metres.

A frame's duration is the time to the next frame; the last frame's duration is ignored (often 0).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdo.data.humanoid import CLIP_JOINTS, REVOLUTE

FRAME_WIDTH = 44
# column offsets of each joint's values in a frame row
CLIP_COLUMNS: dict[str, slice] = {}
_c = 8
for _j in CLIP_JOINTS:
    _w = 1 if _j in REVOLUTE else 4
    CLIP_COLUMNS[_j] = slice(_c, _c + _w)
    _c += _w
assert _c == FRAME_WIDTH

COLLECTIONS = {
    "deepmimic": ("data/motions", "humanoid3d_*.txt", "humanoid3d_"),
    "walker": ("data/motions/walker", "*.txt", ""),
}


class ClipError(ValueError):
    """A clip file is malformed; the message names the file (and frame index where one is at fault)."""


@dataclass(frozen=True)
class RawClip:
    name: str
    collection: str
    path: str
    loop: bool
    frames: np.ndarray  # (N, 44) float64, validated

    @property
    def times(self) -> np.ndarray:
        d = self.frames[:-1, 0]
        return np.concatenate([[0.0], np.cumsum(d)])

    @property
    def duration_s(self) -> float:
        return float(self.frames[:-1, 0].sum())

    @property
    def fps(self) -> float:
        return float((len(self.frames) - 1) / self.duration_s)

    @property
    def key(self) -> str:
        return f"{self.collection}/{self.name}"


def data_root() -> Path:
    import pybullet_data  # noqa: PLC0415  local: only the pybullet corpus needs it

    return Path(pybullet_data.getDataPath())


def discover_clips(collections: list[str] | tuple[str, ...] = ("deepmimic", "walker"),
                   root: str | Path | None = None) -> dict[str, Path]:
    """``{"collection/name": path}`` for every clip file of the given collections, sorted by key."""
    root = Path(root) if root is not None else data_root()
    out: dict[str, Path] = {}
    for col in collections:
        if col not in COLLECTIONS:
            raise ClipError(f"unknown collection {col!r}; known: {sorted(COLLECTIONS)}")
        sub, pattern, prefix = COLLECTIONS[col]
        files = sorted((root / sub).glob(pattern))
        if not files:
            raise ClipError(f"collection {col!r}: no clip files matching {root / sub / pattern}")
        for f in files:
            out[f"{col}/{f.stem[len(prefix):]}"] = f
    return dict(sorted(out.items()))


def parse_clip(obj: object, source: str, name: str, collection: str) -> RawClip:
    """Validate a decoded clip object; every error names ``source`` and, where relevant, the frame."""
    if not isinstance(obj, dict):
        raise ClipError(f"{source}: top level must be a JSON object")
    if "Frames" not in obj:
        raise ClipError(f"{source}: missing key 'Frames'")
    loop = obj.get("Loop", "none")
    if loop not in ("wrap", "none"):
        raise ClipError(f"{source}: 'Loop' must be 'wrap' or 'none', got {loop!r}")
    rows = obj["Frames"]
    if not isinstance(rows, list) or len(rows) < 2:
        raise ClipError(f"{source}: 'Frames' must be a list of at least 2 frames")
    for i, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != FRAME_WIDTH:
            n = len(row) if isinstance(row, list) else type(row).__name__
            raise ClipError(f"{source}: frame {i} has {n} values, expected {FRAME_WIDTH}")
    try:
        frames = np.array(rows, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ClipError(f"{source}: frames are not all numbers ({exc})") from exc
    bad = np.flatnonzero(~np.isfinite(frames).all(axis=1))
    if bad.size:
        raise ClipError(f"{source}: frame {bad[0]} has a non-finite value (NaN or inf)")
    nonpos = np.flatnonzero(frames[:-1, 0] <= 0)
    if nonpos.size:
        raise ClipError(f"{source}: frame {nonpos[0]} has duration {float(frames[nonpos[0], 0])!r}; "
                        "frame durations must be positive (time must increase)")
    if frames[-1, 0] < 0:
        raise ClipError(f"{source}: frame {len(frames) - 1} has a negative duration")
    quat_cols = [slice(4, 8)] + [s for j, s in CLIP_COLUMNS.items() if j not in REVOLUTE]
    for s in quat_cols:
        norms = np.linalg.norm(frames[:, s], axis=1)
        # the shipped clips hold unnormalised quaternions (norms 0.58 to 1.12, kick and roll the worst);
        # DeepMimic normalises them, so do we -- but a norm near 0 carries no rotation: refuse it
        off = np.flatnonzero((norms < 0.25) | (norms > 4.0))
        if off.size:
            raise ClipError(f"{source}: frame {off[0]} columns {s.start}-{s.stop - 1}: quaternion norm "
                            f"{norms[off[0]]:.3g} is not usable (expected about 1)")
        frames[:, s] /= norms[:, None]
    return RawClip(name=name, collection=collection, path=source, loop=loop == "wrap", frames=frames)


def read_clip(path: str | Path, name: str | None = None, collection: str = "file") -> RawClip:
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except OSError as exc:
        raise ClipError(f"{path}: cannot read ({exc.strerror})") from exc
    except json.JSONDecodeError as exc:
        raise ClipError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from exc
    return parse_clip(obj, str(path), name or path.stem, collection)


def load_collection_clips(collections=("deepmimic", "walker"), root=None) -> dict[str, RawClip]:
    out = {}
    for key, p in discover_clips(collections, root).items():
        col, name = key.split("/", 1)
        out[key] = read_clip(p, name=name, collection=col)
    return out
