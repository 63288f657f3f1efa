"""Adapters for trajectories in other formats.

* LocoMuJoCo's trajectory ``.npz`` (a flat ``np.savez``): ``qpos (N, nq)``, ``qvel (N, nv)``,
  ``xpos (N, nbody, 3)``, ``xquat (N, nbody, 4)``, ``cvel (N, nbody, 6)``, ``subtree_com (N, nbody, 3)``,
  ``site_xpos (N, nsite, 3)``, ``site_xmat (N, nsite, 9)``, ``split_points`` (start index of every
  trajectory, then N), plus info: ``joint_names``, ``body_names``, ``site_names``, ``frequency``.
  Several trajectories are concatenated along time. We write and read it (:func:`write_locomujoco`,
  :func:`read_locomujoco`); our own names ride along in the optional ``sdo_names`` /
  ``sdo_collections`` / ``sdo_loop`` entries.
* BeyondMimic / mjlab motion ``.npz``: ``fps``, ``joint_pos (T, nj)``, ``joint_vel (T, nj)``,
  ``body_pos_w (T, nb, 3)``, ``body_quat_w (T, nb, 4)`` (w, x, y, z; body 0 = the floating base),
  optionally ``body_lin_vel_w``, ``body_ang_vel_w``, ``joint_names``. Read into a Trajectory of OUR
  model when the joint count matches the layout (:func:`read_beyondmimic`).
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sdo.data.dataset import DatasetError, Layout, Trajectory
from sdo.data.kinematics import (Poses, finite_diff_qvel, poses_to_trajectory, quat_continuous, rot_to_wxyz,
                                 site_velocities, wxyz_to_rot)
from sdo.io import atomic_write

LOCO_KEYS = ("qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com", "site_xpos", "site_xmat", "split_points")
BM_KEYS = ("fps", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w")


class AdapterError(DatasetError):
    """A foreign trajectory file is malformed or does not fit the model; names the file and field."""


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise AdapterError(f"{path}: cannot read .npz ({exc})") from exc


# -------------------------------------------------------------------------------------- LocoMuJoCo
def write_locomujoco(path: str | Path, trajs: list[Trajectory], model, layout: Layout) -> None:
    """Write trajectories of our model in LocoMuJoCo's layout (cvel and subtree_com from MuJoCo)."""
    if not trajs:
        raise AdapterError(f"{path}: nothing to write")
    d = mujoco.MjData(model)
    cvel, com = [], []
    for tr in trajs:
        if abs(tr.rate_hz - layout.rate_hz) > 1e-9:
            raise AdapterError(f"{path}: trajectory {tr.name!r} has rate {tr.rate_hz}, layout {layout.rate_hz}")
        c = np.zeros((tr.frames, model.nbody, 6))
        s = np.zeros((tr.frames, model.nbody, 3))
        for t in range(tr.frames):
            d.qpos[:], d.qvel[:] = tr.qpos[t], tr.qvel[t]
            mujoco.mj_kinematics(model, d)
            mujoco.mj_comPos(model, d)
            mujoco.mj_comVel(model, d)
            c[t], s[t] = d.cvel, d.subtree_com
        cvel.append(c)
        com.append(s)
    lens = [tr.frames for tr in trajs]
    arrays = {
        "qpos": np.concatenate([t.qpos for t in trajs]), "qvel": np.concatenate([t.qvel for t in trajs]),
        "xpos": np.concatenate([t.xpos for t in trajs]), "xquat": np.concatenate([t.xquat for t in trajs]),
        "cvel": np.concatenate(cvel), "subtree_com": np.concatenate(com),
        "site_xpos": np.concatenate([t.site_xpos for t in trajs]),
        "site_xmat": np.concatenate([t.site_xmat for t in trajs]),
        "split_points": np.concatenate([[0], np.cumsum(lens)]).astype(np.int64),
        "joint_names": np.array(["root", *layout.joint_names]), "body_names": np.array(layout.body_names),
        "site_names": np.array(layout.site_names), "frequency": np.array(layout.rate_hz),
        "sdo_names": np.array([t.name for t in trajs]), "sdo_collections": np.array([t.collection for t in trajs]),
        "sdo_loop": np.array([t.loop for t in trajs]), "sdo_source_fps": np.array([t.source_fps for t in trajs]),
    }
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


def read_locomujoco(path: str | Path, layout: Layout, collection: str = "external",
                    name: str | None = None) -> list[Trajectory]:
    """Read a LocoMuJoCo trajectory file recorded on a model with our layout."""
    path = Path(path)
    z = _load_npz(path)
    missing = [k for k in LOCO_KEYS if k not in z]
    if missing:
        raise AdapterError(f"{path}: missing LocoMuJoCo key(s) {missing}")
    q, v = z["qpos"], z["qvel"]
    if q.ndim != 2 or q.shape[1] != layout.nq or v.ndim != 2 or v.shape != (q.shape[0], layout.nv):
        raise AdapterError(f"{path}: qpos/qvel shapes {q.shape}/{v.shape} do not fit nq={layout.nq}, nv={layout.nv}")
    n = q.shape[0]
    shapes = {"xpos": (n, len(layout.body_names), 3), "xquat": (n, len(layout.body_names), 4),
              "site_xpos": (n, len(layout.site_names), 3), "site_xmat": (n, len(layout.site_names), 9)}
    for k, shp in shapes.items():
        if z[k].shape != shp:
            raise AdapterError(f"{path}: {k} has shape {z[k].shape}, expected {shp}")
    if "joint_names" in z:
        jn = [str(x) for x in z["joint_names"]]
        jn = jn[1:] if len(jn) == len(layout.joint_names) + 1 else jn
        if tuple(jn) != layout.joint_names:
            raise AdapterError(f"{path}: joint_names do not match the model's ({jn[:3]}... vs {list(layout.joint_names[:3])}...)")
    freq = float(z["frequency"]) if "frequency" in z else layout.rate_hz
    if abs(freq - layout.rate_hz) > 1e-9:
        raise AdapterError(f"{path}: frequency {freq} Hz differs from the layout's {layout.rate_hz} Hz")
    sp = np.asarray(z["split_points"], dtype=np.int64).ravel()
    if sp.size < 2 or sp[0] != 0 or sp[-1] != n or np.any(np.diff(sp) < 2):
        raise AdapterError(f"{path}: split_points must rise from 0 to {n} in steps of at least 2 frames")
    for k in ("qpos", "qvel", *shapes):
        if not np.isfinite(z[k]).all():
            raise AdapterError(f"{path}: {k} has non-finite values")
    names = [str(x) for x in z["sdo_names"]] if "sdo_names" in z else None
    cols = [str(x) for x in z["sdo_collections"]] if "sdo_collections" in z else None
    out = []
    for i in range(sp.size - 1):
        a, b = sp[i], sp[i + 1]
        nm = names[i] if names else (f"{name or path.stem}_{i}" if sp.size > 2 else (name or path.stem))
        sx, sm = z["site_xpos"][a:b], z["site_xmat"][a:b]
        out.append(Trajectory(
            name=nm, collection=cols[i] if cols else collection, qpos=q[a:b], qvel=v[a:b],
            xpos=z["xpos"][a:b], xquat=z["xquat"][a:b], site_xpos=sx, site_xmat=sm,
            site_cvel=site_velocities(sx, sm, layout.rate_hz),
            loop=bool(z["sdo_loop"][i]) if "sdo_loop" in z else False,
            source_fps=float(z["sdo_source_fps"][i]) if "sdo_source_fps" in z else freq, rate_hz=layout.rate_hz))
    return out


# ------------------------------------------------------------------------------------ BeyondMimic
def read_beyondmimic(path: str | Path, layout: Layout, model, collection: str = "external",
                     name: str | None = None) -> Trajectory:
    """Read a BeyondMimic / mjlab motion file onto our model (joint count must match the layout).

    The floating base is body 0. At the file's own fps the given velocities are used (base angular
    velocity rotated into the base frame); otherwise the motion is resampled to the layout's rate
    (SLERP for the base orientation) and velocities recomputed by finite differences. Body and site
    poses are recomputed by our model's forward kinematics (the file's bodies are another robot's).
    """
    path = Path(path)
    z = _load_npz(path)
    missing = [k for k in BM_KEYS if k not in z]
    if missing:
        raise AdapterError(f"{path}: missing BeyondMimic key(s) {missing}")
    jp, jv, bp, bq = z["joint_pos"], z["joint_vel"], z["body_pos_w"], z["body_quat_w"]
    fps = float(np.asarray(z["fps"]).ravel()[0])
    if fps <= 0:
        raise AdapterError(f"{path}: fps must be positive, got {fps}")
    nj = len(layout.joint_names)
    if jp.ndim != 2 or jp.shape[1] != nj:
        raise AdapterError(f"{path}: joint_pos has {jp.shape[-1] if jp.ndim else 0} joints, the model has {nj} "
                           f"(shape {jp.shape})")
    T = jp.shape[0]
    if T < 2 or jv.shape != jp.shape or bp.ndim != 3 or bp.shape[0] != T or bp.shape[2] != 3 \
            or bq.shape[:2] != bp.shape[:2] or bq.shape[2] != 4:
        raise AdapterError(f"{path}: inconsistent shapes joint_pos {jp.shape}, joint_vel {jv.shape}, "
                           f"body_pos_w {bp.shape}, body_quat_w {bq.shape}")
    for k in BM_KEYS[1:]:
        if not np.isfinite(z[k]).all():
            raise AdapterError(f"{path}: {k} has non-finite values")
    if "joint_names" in z:
        names = [str(x) for x in z["joint_names"]]
        if sorted(names) != sorted(layout.joint_names):
            raise AdapterError(f"{path}: joint_names do not match the model's joints")
        order = [names.index(j) for j in layout.joint_names]
        jp, jv = jp[:, order], jv[:, order]
    root_pos, root_q = bp[:, 0], quat_continuous(bq[:, 0] / np.linalg.norm(bq[:, 0], axis=1, keepdims=True))
    t_src = np.arange(T) / fps
    same_rate = abs(fps - layout.rate_hz) < 1e-9
    if not same_rate:
        n = int(np.floor(t_src[-1] * layout.rate_hz + 1e-6)) + 1
        t = np.minimum(np.arange(n) / layout.rate_hz, t_src[-1])
        lin = lambda x: np.stack([np.interp(t, t_src, x[:, k]) for k in range(x.shape[1])], axis=1)  # noqa: E731
        root_pos, jp = lin(root_pos), lin(jp)
        root_q = quat_continuous(rot_to_wxyz(Slerp(t_src, wxyz_to_rot(root_q))(t)))
    poses = Poses(layout.rate_hz, root_pos, root_q, jp)
    tr = poses_to_trajectory(poses, model, name or path.stem, collection, loop=False, source_fps=fps, floor=False)
    if same_rate and "body_lin_vel_w" in z and "body_ang_vel_w" in z:
        ang_local = Rotation.from_quat(root_q[:, [1, 2, 3, 0]]).inv().apply(z["body_ang_vel_w"][:, 0])
        qvel = np.concatenate([z["body_lin_vel_w"][:, 0], ang_local, jv], axis=1)
    elif same_rate:
        qvel = np.concatenate([finite_diff_qvel(tr.qpos, layout.rate_hz)[:, :6], jv], axis=1)
    else:
        qvel = tr.qvel
    return Trajectory(**{**{k: getattr(tr, k) for k in ("name", "collection", "qpos", "xpos", "xquat", "site_xpos",
                                                          "site_xmat", "site_cvel", "loop", "source_fps", "rate_hz")},
                         "qvel": qvel})


def read_source(src, layout: Layout, model) -> list[Trajectory]:
    """Trajectories from an ``AdapterSource`` config entry."""
    if src.format == "locomujoco":
        return read_locomujoco(src.path, layout, src.collection, src.name)
    if src.format == "beyondmimic":
        return [read_beyondmimic(src.path, layout, model, src.collection, src.name)]
    raise AdapterError(f"adapters: unknown format {src.format!r}")
