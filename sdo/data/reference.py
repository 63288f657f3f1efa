"""The formal control reference (Sec. 4.1): coupled walking and turning composed from walker clips.

Each segment is aligned to the end of the previous one (rotated about z and translated so root
position and heading are continuous), the residual mismatch of joint angles, root height and root tilt
is faded out over ``blend_s`` (:func:`sdo.data.kinematics.append_aligned`), the whole motion is put on
the floor, and velocities and forward kinematics are recomputed. If the listed segments are shorter
than ``min_duration_s``, the list is repeated from its start until the reference is long enough.

The check: no per-step change of a hinge angle larger than the largest per-step hinge change within
the source clips themselves (at the same rate), and no per-step root displacement or rotation larger
than the sources'. ``blend_s`` is the shortest blend: it is lengthened in 0.05 s steps (to at most
0.5 s) until the check passes, and the report gives the blend used. The per-joint ratio (reference step
over the same joint's largest source step) is reported too; it is not enforced, since joints that
barely move in the sources (the neck) would make any join fail.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sdo.data.clips import RawClip
from sdo.data.kinematics import clip_poses, compose, poses_to_trajectory, wxyz_to_rot


class ReferenceError(ValueError):
    """The reference cannot be composed as asked, or fails its continuity check."""


@dataclass(frozen=True)
class ReferenceResult:
    trajectory: object  # sdo.data.dataset.Trajectory
    segments: tuple[str, ...]
    report: dict


def _steps(qpos: np.ndarray) -> tuple[np.ndarray, float, float]:
    hinge = np.abs(np.diff(qpos[:, 7:], axis=0)).max(axis=0)
    root_lin = float(np.linalg.norm(np.diff(qpos[:, :3], axis=0), axis=1).max())
    r = wxyz_to_rot(qpos[:, 3:7])
    root_ang = float((r[1:] * r[:-1].inv()).magnitude().max())
    return hinge, root_lin, root_ang


def build_reference(cfg, clips: dict[str, RawClip], model, rate_hz: float = 100.0,
                    tolerance: float = 1.0) -> ReferenceResult:
    """Compose ``cfg.segments`` (a ``ReferenceConfig``) from ``clips`` (keyed ``collection/name``)."""
    if not cfg.segments:
        raise ReferenceError(f"references[{cfg.name}].segments is empty")
    missing = [s for s in cfg.segments if s not in clips]
    if missing:
        raise ReferenceError(f"references[{cfg.name}].segments: unknown clip {missing[0]!r}; "
                             f"available: {', '.join(sorted(clips))}")
    if cfg.blend_s < 0:
        raise ReferenceError(f"references[{cfg.name}].blend_s must be >= 0")
    poses = {s: clip_poses(clips[s], rate_hz) for s in set(cfg.segments)}
    seq: list[str] = []
    total = 0.0
    while total < cfg.min_duration_s or len(seq) < len(cfg.segments):
        s = cfg.segments[len(seq) % len(cfg.segments)]
        seq.append(s)
        total += (poses[s].frames - 1) / rate_hz
        if len(seq) > 10_000:
            raise ReferenceError(f"references[{cfg.name}]: cannot reach min_duration_s")
    src = [_steps(poses[s].qpos()) for s in set(seq)]
    src_hinge = np.max([s[0] for s in src], axis=0)
    src_lin = max(s[1] for s in src)
    src_ang = max(s[2] for s in src)
    # blend_s is the shortest blend; it is lengthened in 0.05 s steps (up to 0.5 s) until no hinge
    # steps further than the sources' largest step
    blend = cfg.blend_s
    while True:
        composed = compose([poses[s] for s in seq], blend)
        ref_hinge, ref_lin, ref_ang = _steps(composed.qpos())
        if ref_hinge.max() <= src_hinge.max() * tolerance + 1e-12 or blend >= 0.5:
            break
        blend = round(blend + 0.05, 6)
    traj = poses_to_trajectory(composed, model, cfg.name, "reference", loop=False,
                               source_fps=float(min(clips[s].fps for s in seq)))
    ref_hinge, ref_lin, ref_ang = _steps(traj.qpos)
    ratio = ref_hinge / np.maximum(src_hinge, 1e-9)
    worst = int(np.argmax(ratio))
    names = [model.joint(i).name for i in range(1, model.njnt)]
    heading_change = float(np.degrees(np.unwrap(_heading(traj.qpos))[-1] - _heading(traj.qpos)[0]))
    report = {
        "name": cfg.name, "segments": list(seq), "duration_s": traj.duration_s, "frames": traj.frames,
        "heading_change_deg": heading_change, "blend_s_used": blend,
        "max_joint_step_rad": float(ref_hinge.max()), "source_max_joint_step_rad": float(src_hinge.max()),
        "worst_joint": names[worst], "worst_joint_step_ratio": float(ratio[worst]),
        "root_step_m": ref_lin, "source_root_step_m": src_lin,
        "root_rot_step_rad": ref_ang, "source_root_rot_step_rad": src_ang,
    }
    if ref_hinge.max() > src_hinge.max() * tolerance + 1e-12:
        j = int(np.argmax(ref_hinge))
        raise ReferenceError(
            f"references[{cfg.name}]: joint {names[j]} steps {ref_hinge[j]:.4f} rad in one frame, more than the "
            f"sources' largest step {src_hinge.max():.4f} rad, even with a {blend:.2f} s blend")
    if ref_lin > src_lin * tolerance + 1e-9 or ref_ang > src_ang * tolerance + 1e-9:
        raise ReferenceError(f"references[{cfg.name}]: root step {ref_lin:.4f} m / {ref_ang:.4f} rad exceeds the "
                             f"sources' {src_lin:.4f} m / {src_ang:.4f} rad")
    if traj.duration_s < cfg.min_duration_s:
        raise ReferenceError(f"references[{cfg.name}]: {traj.duration_s:.2f} s < min_duration_s")
    return ReferenceResult(traj, tuple(seq), report)


def _heading(qpos: np.ndarray) -> np.ndarray:
    m = wxyz_to_rot(qpos[:, 3:7]).as_matrix()
    return np.arctan2(m[:, 1, 0], m[:, 0, 0])
