"""The portable motion corpus: ``Layout``, ``Trajectory``, ``MotionDataset`` (docs/CONTRACTS.md).

A :class:`MotionDataset` is saved as ONE ``.npz`` file holding every array plus a JSON metadata entry
(``__meta__``: format version, model XML, layout, roles, per-trajectory info, per-array sha256 and the
dataset's content hash). :meth:`MotionDataset.load` needs numpy only -- no pybullet, no mujoco -- so the
GPU machines read it; it verifies every checksum and refuses a corrupted or mismatched file.
Building one from pybullet's clips, and resolving its roles, is ``sdo.data.build``.
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sdo.io import atomic_write
from sdo.study import ROLES

FORMAT = "sdo-motion-dataset/1"
TRAJ_ARRAYS = ("qpos", "qvel", "xpos", "xquat", "site_xpos", "site_xmat", "site_cvel")


class DatasetError(ValueError):
    """A dataset file or spec is invalid; the message names the file / field at fault."""


@dataclass(frozen=True)
class Layout:
    nq: int
    nv: int
    joint_names: tuple[str, ...]  # hinge joints in qpos order (root free joint excluded), len nq-7
    quat_blocks: np.ndarray  # int (blocks, 4): qpos indices of quaternion blocks (w, x, y, z)
    pos_idx: np.ndarray  # int: qpos indices not in a quaternion block
    body_names: tuple[str, ...]
    site_names: tuple[str, ...]
    main_site: str = "upper_body"
    rate_hz: float = 100.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "body_names", tuple(self.body_names))
        object.__setattr__(self, "site_names", tuple(self.site_names))
        object.__setattr__(self, "quat_blocks", np.asarray(self.quat_blocks, dtype=np.int64).reshape(-1, 4))
        object.__setattr__(self, "pos_idx", np.asarray(self.pos_idx, dtype=np.int64).reshape(-1))
        covered = np.sort(np.concatenate([self.quat_blocks.ravel(), self.pos_idx]))
        if not np.array_equal(covered, np.arange(self.nq)):
            raise DatasetError("layout: quat_blocks and pos_idx must partition range(nq)")
        if self.main_site not in self.site_names:
            raise DatasetError(f"layout: main_site {self.main_site!r} is not among site_names")
        if self.rate_hz <= 0:
            raise DatasetError("layout: rate_hz must be positive")

    def state_dim(self) -> int:
        return self.nq + self.nv

    def to_json(self) -> dict:
        return {"nq": self.nq, "nv": self.nv, "joint_names": list(self.joint_names),
                "quat_blocks": self.quat_blocks.tolist(), "pos_idx": self.pos_idx.tolist(),
                "body_names": list(self.body_names), "site_names": list(self.site_names),
                "main_site": self.main_site, "rate_hz": float(self.rate_hz)}

    @classmethod
    def from_json(cls, d: dict) -> "Layout":
        return cls(nq=int(d["nq"]), nv=int(d["nv"]), joint_names=tuple(d["joint_names"]),
                   quat_blocks=np.array(d["quat_blocks"], dtype=np.int64),
                   pos_idx=np.array(d["pos_idx"], dtype=np.int64), body_names=tuple(d["body_names"]),
                   site_names=tuple(d["site_names"]), main_site=d["main_site"], rate_hz=float(d["rate_hz"]))

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class Trajectory:
    name: str
    collection: str
    qpos: np.ndarray  # (T, nq): root pos (3, z-up, m), root quat wxyz (4), hinges
    qvel: np.ndarray  # (T, nv): root lin vel world (3), root ang vel LOCAL (3), hinge vel
    xpos: np.ndarray  # (T, nbody, 3)
    xquat: np.ndarray  # (T, nbody, 4)
    site_xpos: np.ndarray  # (T, nsite, 3)
    site_xmat: np.ndarray  # (T, nsite, 9)
    site_cvel: np.ndarray  # (T, nsite, 6) [angular, linear], world frame
    loop: bool
    source_fps: float
    rate_hz: float = 100.0  # sampling rate of the arrays (extension of the contract; = Layout.rate_hz)

    def __post_init__(self) -> None:
        T = None
        shapes = {"qpos": 2, "qvel": 2, "xpos": 3, "xquat": 3, "site_xpos": 3, "site_xmat": 3, "site_cvel": 3}
        last = {"xpos": 3, "xquat": 4, "site_xpos": 3, "site_xmat": 9, "site_cvel": 6}
        for k in TRAJ_ARRAYS:
            a = np.asarray(getattr(self, k), dtype=np.float64)
            object.__setattr__(self, k, a)
            where = f"trajectory {self.collection}/{self.name}: {k}"
            if a.ndim != shapes[k] or (k in last and a.shape[-1] != last[k]):
                raise DatasetError(f"{where} has shape {a.shape}, expected {shapes[k]} dims"
                                   + (f" ending in {last[k]}" if k in last else ""))
            if T is None:
                T = a.shape[0]
            elif a.shape[0] != T:
                raise DatasetError(f"{where} has {a.shape[0]} frames, qpos has {T}")
            if not np.isfinite(a).all():
                bad = int(np.flatnonzero(~np.isfinite(a.reshape(T, -1)).all(axis=1))[0])
                raise DatasetError(f"{where} has a non-finite value at frame {bad}")
        if T is None or T < 2:
            raise DatasetError(f"trajectory {self.collection}/{self.name}: needs at least 2 frames")
        if self.xpos.shape[1] != self.xquat.shape[1] or self.site_xpos.shape[1] != self.site_xmat.shape[1] \
                or self.site_xpos.shape[1] != self.site_cvel.shape[1]:
            raise DatasetError(f"trajectory {self.collection}/{self.name}: body/site counts disagree")

    @property
    def frames(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def duration_s(self) -> float:
        return (self.frames - 1) / self.rate_hz

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in TRAJ_ARRAYS}

    def info(self) -> dict:
        return {"name": self.name, "collection": self.collection, "loop": bool(self.loop),
                "source_fps": float(self.source_fps), "rate_hz": float(self.rate_hz)}


def _sha(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha256()
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class MotionDataset:
    model_xml: str
    layout: Layout
    trajectories: dict[str, Trajectory]
    roles: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        lay = self.layout
        for name, tr in self.trajectories.items():
            if name != tr.name:
                raise DatasetError(f"trajectory key {name!r} differs from its name {tr.name!r}")
            if tr.qpos.shape[1] != lay.nq or tr.qvel.shape[1] != lay.nv:
                raise DatasetError(f"trajectory {name!r}: qpos/qvel widths {tr.qpos.shape[1]}/{tr.qvel.shape[1]} "
                                   f"do not match the layout's nq/nv {lay.nq}/{lay.nv}")
            if tr.xpos.shape[1] != len(lay.body_names) or tr.site_xpos.shape[1] != len(lay.site_names):
                raise DatasetError(f"trajectory {name!r}: body/site counts do not match the layout")
        roles = {k: tuple(v) for k, v in self.roles.items()}
        for role, names in roles.items():
            if role not in ROLES:
                raise DatasetError(f"unknown role {role!r}; roles are {list(ROLES)}")
            missing = [n for n in names if n not in self.trajectories]
            if missing:
                raise DatasetError(f"role {role!r} names unknown trajectories {missing}")
        object.__setattr__(self, "roles", roles)

    # ------------------------------------------------------------------------------------ access
    def role(self, role: str) -> list[Trajectory]:
        if role not in self.roles:
            raise DatasetError(f"dataset has no role {role!r}; it has {sorted(self.roles)}")
        return [self.trajectories[n] for n in self.roles[role]]

    # ---------------------------------------------------------------------------------- hashing
    def _meta(self) -> dict:
        return {
            "format": FORMAT,
            "model_xml": self.model_xml,
            "layout": self.layout.to_json(),
            "roles": {k: list(v) for k, v in sorted(self.roles.items())},
            "trajectories": [self.trajectories[n].info() for n in sorted(self.trajectories)],
        }

    def _array_hashes(self) -> dict[str, str]:
        return {f"{n}/{k}": _sha(a) for n in sorted(self.trajectories)
                for k, a in self.trajectories[n].arrays().items()}

    def sha256(self) -> str:
        """Content hash over metadata and every array (dtype, shape, bytes); stable across save/load."""
        h = hashlib.sha256()
        h.update(json.dumps(self._meta(), sort_keys=True).encode())
        for k, v in self._array_hashes().items():
            h.update(f"{k}={v};".encode())
        return h.hexdigest()

    # ------------------------------------------------------------------------------------ files
    def save(self, path: str | Path) -> str:
        """Write one ``.npz`` atomically (``sdo.io.atomic_write``); returns the content hash."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        hashes = self._array_hashes()
        meta = self._meta()
        meta["array_sha256"] = hashes
        meta["sha256"] = self.sha256()
        arrays = {f"t/{n}/{k}": a for n, tr in self.trajectories.items() for k, a in tr.arrays().items()}
        arrays["__meta__"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
        atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays), durable=True)
        return meta["sha256"]

    @classmethod
    def load(cls, path: str | Path) -> "MotionDataset":
        """Read a file written by :meth:`save` (numpy only); verify every checksum."""
        path = Path(path)
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise DatasetError(f"{path}: cannot read dataset file ({exc.strerror})") from exc
        try:
            with np.load(io.BytesIO(raw), allow_pickle=False) as z:
                files = {k: z[k] for k in z.files}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise DatasetError(f"{path}: not a readable dataset file (corrupted or truncated: {exc})") from exc
        if "__meta__" not in files:
            raise DatasetError(f"{path}: no '__meta__' entry; not an sdo motion dataset")
        try:
            meta = json.loads(files.pop("__meta__").tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{path}: '__meta__' is not valid JSON") from exc
        if meta.get("format") != FORMAT:
            raise DatasetError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        for key in ("model_xml", "layout", "roles", "trajectories", "array_sha256", "sha256"):
            if key not in meta:
                raise DatasetError(f"{path}: metadata lacks {key!r}")
        hashes = meta["array_sha256"]
        trajs = {}
        try:
            layout = Layout.from_json(meta["layout"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{path}: bad layout in metadata ({exc})") from exc
        for info in meta["trajectories"]:
            n = info["name"]
            arrs = {}
            for k in TRAJ_ARRAYS:
                key = f"t/{n}/{k}"
                if key not in files:
                    raise DatasetError(f"{path}: array {key!r} is missing")
                a = files.pop(key)
                if _sha(a) != hashes.get(f"{n}/{k}"):
                    raise DatasetError(f"{path}: checksum mismatch for {key!r} (file corrupted or edited)")
                arrs[k] = a
            try:
                trajs[n] = Trajectory(name=n, collection=info["collection"], loop=bool(info["loop"]),
                                      source_fps=float(info["source_fps"]), rate_hz=float(info["rate_hz"]), **arrs)
            except DatasetError as exc:
                raise DatasetError(f"{path}: {exc}") from exc
        if files:
            raise DatasetError(f"{path}: unexpected arrays {sorted(files)[:3]}")
        try:
            ds = cls(model_xml=meta["model_xml"], layout=layout, trajectories=trajs,
                     roles={k: tuple(v) for k, v in meta["roles"].items()})
        except DatasetError as exc:
            raise DatasetError(f"{path}: {exc}") from exc
        if ds.sha256() != meta["sha256"]:
            raise DatasetError(f"{path}: content hash mismatch (metadata edited or file corrupted)")
        return ds


