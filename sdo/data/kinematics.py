"""From DeepMimic clips to model states: frame change, Euler decomposition, resampling, composition,
velocities and forward kinematics.

Conventions (see :mod:`sdo.data.humanoid`): a clip rotation ``R`` (y-up) becomes ``R_C R R_C^T``
(z-up). Spherical joints are split into three hinges by an intrinsic Euler decomposition in the order
:data:`~sdo.data.humanoid.EULER_ORDER` (the same order MuJoCo composes the hinges of one body), and the
angles are unwrapped over time. Quaternions are (w, x, y, z) everywhere outside this module's scipy calls.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sdo.data.clips import CLIP_COLUMNS, RawClip
from sdo.data.dataset import Trajectory
from sdo.data.humanoid import EULER_ORDER, R_C, REVOLUTE, SPHERICAL, hinge_body, hinge_names

_RC = Rotation.from_matrix(R_C)
_M = np.diag([1.0, -1.0, 1.0])  # mirror: reflect the lateral (Y) axis


def wxyz_to_rot(q: np.ndarray) -> Rotation:
    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]])


def rot_to_wxyz(r: Rotation) -> np.ndarray:
    q = r.as_quat()[..., [3, 0, 1, 2]]
    # canonical sign: w >= 0 is NOT enforced globally; keep temporal continuity instead
    return q


def quat_continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions (T, 4) lie in the same hemisphere."""
    q = q.copy()
    for t in range(1, len(q)):
        if np.dot(q[t], q[t - 1]) < 0:
            q[t] = -q[t]
    return q


# --------------------------------------------------------------------------------- local joint data
@dataclass(frozen=True)
class LocalPoses:
    """A clip in the model frame before the Euler split: times (T,), root pos (T,3), root rotation,
    spherical joints' local rotations and revolute angles."""

    times: np.ndarray
    root_pos: np.ndarray
    root_rot: Rotation
    rot: dict[str, Rotation]
    ang: dict[str, np.ndarray]


def clip_local_poses(clip: RawClip) -> LocalPoses:
    """Raw clip frames -> z-up local rotations at the clip's own frame times."""
    f = clip.frames
    root_pos = f[:, 1:4] @ R_C.T
    root_rot = _RC * wxyz_to_rot(f[:, 4:8]) * _RC.inv()
    rot, ang = {}, {}
    for j, s in CLIP_COLUMNS.items():
        if j in REVOLUTE:
            ang[j] = f[:, s][:, 0].copy()
        else:
            rot[j] = _RC * wxyz_to_rot(f[:, s]) * _RC.inv()
    return LocalPoses(clip.times, root_pos, root_rot, rot, ang)


def mirror_local(p: LocalPoses) -> LocalPoses:
    """Left-right mirror (reflect Y): rotations R -> M R M, left and right joints swapped, root y negated."""

    def m(r: Rotation) -> Rotation:
        return Rotation.from_matrix(_M @ r.as_matrix() @ _M)

    def swap(j: str) -> str:
        return j.replace("right_", "@").replace("left_", "right_").replace("@", "left_")

    return LocalPoses(
        p.times, p.root_pos * np.array([1.0, -1.0, 1.0]), m(p.root_rot),
        {swap(j): m(r) for j, r in p.rot.items()}, {swap(j): a.copy() for j, a in p.ang.items()},
    )


def resample_local(p: LocalPoses, rate_hz: float) -> LocalPoses:
    """Resample to ``rate_hz``: SLERP for every rotation, linear interpolation for positions/angles."""
    t_end = p.times[-1]
    n = int(np.floor(t_end * rate_hz + 1e-6)) + 1
    t = np.arange(n) / rate_hz
    t = np.minimum(t, t_end)

    def lin(x: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t, p.times, x[:, k]) for k in range(x.shape[1])], axis=1)

    return LocalPoses(
        t, lin(p.root_pos), Slerp(p.times, p.root_rot)(t),
        {j: Slerp(p.times, r)(t) for j, r in p.rot.items()},
        {j: np.interp(t, p.times, a) for j, a in p.ang.items()},
    )


def continuous_euler(r: Rotation, order: str) -> np.ndarray:
    """Intrinsic Euler angles (T, 3) of a rotation sequence, continuous over time.

    Every rotation has two Tait-Bryan solutions, (a, b, c) with |b| <= pi/2 and (a+pi, pi-b, c+pi),
    each up to whole turns. Frame 0 takes the first; each later frame takes whichever solution, shifted
    by whole turns, lies nearest the previous frame's angles (unwrapping). Near gimbal lock (|b| -> 90
    degrees) this follows the motion through instead of letting the outer angles spin by pi; finally
    each angle is shifted by a whole turn so that its mean over the sequence lies in [-pi, pi].
    """
    e1 = np.atleast_2d(r.as_euler(order))
    e2 = e1 + np.array([np.pi, 0.0, np.pi])
    e2[:, 1] = np.pi - e1[:, 1]
    out = np.empty_like(e1)
    out[0] = e1[0]
    two_pi = 2 * np.pi
    for t in range(1, len(e1)):
        prev = out[t - 1]
        best, dist = None, np.inf
        for cand in (e1[t], e2[t]):
            c = cand + two_pi * np.round((prev - cand) / two_pi)
            d = float(np.sum((c - prev) ** 2))
            if d < dist:
                best, dist = c, d
        out[t] = best
    out -= two_pi * np.round(out.mean(axis=0) / two_pi)
    return out


def rotations_to_hinges(rot: dict[str, Rotation], ang: dict[str, np.ndarray], unwrap: bool = True) -> np.ndarray:
    """Local rotations -> hinge angles (T, 28) in qpos order (intrinsic Euler, continuous over time
    with :func:`continuous_euler`; ``unwrap=False`` gives the plain principal solution per frame)."""
    cols = []
    if unwrap:
        euler = {j: continuous_euler(r, EULER_ORDER[j]) for j, r in rot.items()}
    else:
        euler = {j: np.atleast_2d(r.as_euler(EULER_ORDER[j])) for j, r in rot.items()}
    for h in hinge_names():
        j = hinge_body(h)
        if j in REVOLUTE:
            cols.append(np.atleast_1d(ang[j]))
        else:
            k = EULER_ORDER[j].index(h[-1].upper())
            e = euler[j]
            cols.append(e[..., k])
    return np.stack(cols, axis=-1)


def hinges_to_rotations(q: np.ndarray) -> dict[str, Rotation]:
    """Inverse of :func:`rotations_to_hinges` for the spherical joints: hinge angles (T, 28) -> rotations."""
    names = hinge_names()
    out = {}
    for j in SPHERICAL:
        idx = [names.index(f"{j}_{a.lower()}") for a in EULER_ORDER[j]]
        out[j] = Rotation.from_euler(EULER_ORDER[j], q[:, idx])
    return out


@dataclass(frozen=True)
class Poses:
    """A motion at the control rate: root pos (T,3), root quat wxyz (T,4), hinge angles (T,28)."""

    rate_hz: float
    root_pos: np.ndarray
    root_quat: np.ndarray
    hinges: np.ndarray

    @property
    def frames(self) -> int:
        return len(self.root_pos)

    def qpos(self) -> np.ndarray:
        return np.concatenate([self.root_pos, self.root_quat, self.hinges], axis=1)


def clip_poses(clip: RawClip, rate_hz: float, mirror: bool = False) -> Poses:
    p = clip_local_poses(clip)
    if mirror:
        p = mirror_local(p)
    p = resample_local(p, rate_hz)
    return Poses(rate_hz, p.root_pos, quat_continuous(rot_to_wxyz(p.root_rot)), rotations_to_hinges(p.rot, p.ang))


# ------------------------------------------------------------------------------------- composition
def heading(quat_wxyz: np.ndarray) -> np.ndarray:
    """Yaw of the body's forward (X) axis projected on the floor, radians."""
    m = wxyz_to_rot(quat_wxyz).as_matrix()
    return np.arctan2(m[..., 1, 0], m[..., 0, 0])


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def append_aligned(a: Poses, b: Poses, blend_s: float) -> Poses:
    """Append ``b`` to ``a``: ``b`` is rotated about z and translated so its first frame's root
    position (x, y) and heading equal ``a``'s last frame's, and ``b``'s first frame is dropped (it takes
    the place of ``a``'s last). The remaining mismatch at the join -- hinge angles, root height, root
    tilt -- is split: both sides meet halfway, the offsets fading out with a smoothstep weight over
    ``blend_s`` seconds before the join (in ``a``) and after it (in ``b``)."""
    if a.rate_hz != b.rate_hz:
        raise ValueError("cannot join motions of different rates")
    dpsi = heading(a.root_quat[-1]) - heading(b.root_quat[0])
    rz = Rotation.from_rotvec([0.0, 0.0, dpsi])
    pos_b = (b.root_pos - b.root_pos[0] * np.array([1.0, 1.0, 0.0])) @ rz.as_matrix().T
    pos_b[:, :2] += a.root_pos[-1, :2]
    rot_b = rz * wxyz_to_rot(b.root_quat)
    rot_a = wxyz_to_rot(a.root_quat)
    h_a, h_b, pos_a = a.hinges.copy(), b.hinges.copy(), a.root_pos.copy()
    # shift b's angles by whole turns so they start near a's end, then split the rest
    h_b += 2 * np.pi * np.round((h_a[-1] - h_b[0]) / (2 * np.pi))
    d_h = (h_a[-1] - h_b[0]) / 2
    d_z = (pos_a[-1, 2] - pos_b[0, 2]) / 2
    half = (rot_a[-1] * rot_b[0].inv()).as_rotvec() / 2  # world-frame tilt residual, half each side
    n = max(blend_s * a.rate_hz, 1e-9)
    w_b = 1.0 - _smoothstep(np.arange(b.frames) / n)  # 1 at the join, 0 after blend_s
    w_a = (1.0 - _smoothstep(np.arange(a.frames) / n))[::-1]
    h_b += w_b[:, None] * d_h
    h_a -= w_a[:, None] * d_h
    pos_b[:, 2] += w_b * d_z
    pos_a[:, 2] -= w_a * d_z
    rot_b = Rotation.from_rotvec(w_b[:, None] * half[None, :]) * rot_b
    rot_a = Rotation.from_rotvec(-w_a[:, None] * half[None, :]) * rot_a
    quat = np.concatenate([rot_to_wxyz(rot_a)[:-1], rot_to_wxyz(rot_b)])
    return Poses(a.rate_hz, np.concatenate([pos_a[:-1], pos_b]), quat_continuous(quat),
                 np.concatenate([h_a[:-1], h_b]))


def compose(parts: list[Poses], blend_s: float) -> Poses:
    out = parts[0]
    for p in parts[1:]:
        out = append_aligned(out, p, blend_s)
    return out


def cycle(p: Poses, n: int, blend_s: float) -> Poses:
    """A looping clip cycled ``n`` times with the root carried forward (position and heading)."""
    if n < 1:
        raise ValueError(f"loop_cycles must be >= 1, got {n}")
    return compose([p] * n, blend_s)


# ----------------------------------------------------------------------------- velocities and FK
def finite_diff_qvel(qpos: np.ndarray, rate_hz: float) -> np.ndarray:
    """qvel by central differences (one-sided at the ends): root linear velocity in the world frame,
    root angular velocity in the LOCAL body frame (MuJoCo free joint), hinge velocities."""
    dt = 1.0 / rate_hz
    lin = np.gradient(qpos[:, :3], dt, axis=0)
    hin = np.gradient(qpos[:, 7:], dt, axis=0)
    r = wxyz_to_rot(qpos[:, 3:7])
    ang_local = angular_velocity_local(r, dt)
    return np.concatenate([lin, ang_local, hin], axis=1)


def angular_velocity_world(r: Rotation, dt: float) -> np.ndarray:
    n = len(r)
    if n < 2:
        return np.zeros((n, 3))
    w = np.zeros((n, 3))
    w[1:-1] = (r[2:] * r[:-2].inv()).as_rotvec() / (2 * dt)
    w[0] = (r[1] * r[0].inv()).as_rotvec() / dt
    w[-1] = (r[-1] * r[-2].inv()).as_rotvec() / dt
    return w


def angular_velocity_local(r: Rotation, dt: float) -> np.ndarray:
    return r.inv().apply(angular_velocity_world(r, dt))


@dataclass
class FK:
    xpos: np.ndarray
    xquat: np.ndarray
    site_xpos: np.ndarray
    site_xmat: np.ndarray
    geom_low: np.ndarray  # (T, ngeom) lowest z of each geom


def forward_kinematics(model, qpos: np.ndarray) -> FK:
    """``mj_kinematics`` per frame: body and site poses, and each geom's lowest point (for the floor)."""
    d = mujoco.MjData(model)
    T = len(qpos)
    xpos = np.zeros((T, model.nbody, 3))
    xquat = np.zeros((T, model.nbody, 4))
    sp = np.zeros((T, model.nsite, 3))
    sm = np.zeros((T, model.nsite, 9))
    low = np.zeros((T, model.ngeom))
    types, size = model.geom_type, model.geom_size
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    for t in range(T):
        d.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, d)
        xpos[t], xquat[t], sp[t], sm[t] = d.xpos, d.xquat, d.site_xpos, d.site_xmat
        gz = d.geom_xpos[:, 2]
        gm = d.geom_xmat.reshape(-1, 3, 3)
        for g in range(model.ngeom):
            ty = types[g]
            if ty == mujoco.mjtGeom.mjGEOM_PLANE:
                low[t, g] = np.inf
            elif ty == mujoco.mjtGeom.mjGEOM_SPHERE:
                low[t, g] = gz[g] - size[g, 0]
            elif ty == mujoco.mjtGeom.mjGEOM_CAPSULE:
                low[t, g] = gz[g] - abs(gm[g, 2, 2]) * size[g, 1] - size[g, 0]
            elif ty == mujoco.mjtGeom.mjGEOM_BOX:
                low[t, g] = gz[g] + (corners * size[g]) @ gm[g, 2] .min() if False else gz[g] + ((corners * size[g]) @ gm[g, 2]).min()
            else:
                low[t, g] = gz[g]
    return FK(xpos, xquat, sp, sm, low)


def site_velocities(site_xpos: np.ndarray, site_xmat: np.ndarray, rate_hz: float) -> np.ndarray:
    """World-frame site velocities (T, nsite, 6) = [angular, linear], by central differences."""
    dt = 1.0 / rate_hz
    T, ns = site_xpos.shape[:2]
    lin = np.gradient(site_xpos, dt, axis=0) if T > 1 else np.zeros_like(site_xpos)
    ang = np.zeros((T, ns, 3))
    for s in range(ns):
        ang[:, s] = angular_velocity_world(Rotation.from_matrix(site_xmat[:, s].reshape(-1, 3, 3)), dt)
    return np.concatenate([ang, lin], axis=2)


def floor_offset(model, qpos: np.ndarray) -> float:
    """Height to subtract from the root so the lowest point of the body over the whole motion touches
    the floor (z = 0). For locomotion clips that point is a foot in stance; for rolls and get-ups it is
    whatever body part lies on the ground, so no clip penetrates."""
    fk = forward_kinematics(model, qpos)
    return float(np.min(fk.geom_low))


def with_floor(p: Poses, model) -> Poses:
    off = floor_offset(model, p.qpos())
    pos = p.root_pos.copy()
    pos[:, 2] -= off
    return replace(p, root_pos=pos)


def poses_to_trajectory(p: Poses, model, name: str, collection: str, loop: bool, source_fps: float,
                        floor: bool = True):
    """Finish a motion: optional floor shift, qvel by finite differences, FK, site velocities."""
    if floor:
        p = with_floor(p, model)
    qpos = p.qpos()
    qvel = finite_diff_qvel(qpos, p.rate_hz)
    fk = forward_kinematics(model, qpos)
    cvel = site_velocities(fk.site_xpos, fk.site_xmat, p.rate_hz)
    return Trajectory(name=name, collection=collection, qpos=qpos, qvel=qvel, xpos=fk.xpos, xquat=fk.xquat,
                      site_xpos=fk.site_xpos, site_xmat=fk.site_xmat, site_cvel=cvel, loop=loop,
                      source_fps=source_fps, rate_hz=p.rate_hz)


def clip_trajectory(clip: RawClip, model, rate_hz: float = 100.0, mirror: bool = False, loop_cycles: int = 1,
                    blend_s: float = 0.1):
    """A DeepMimic clip as a :class:`~sdo.data.dataset.Trajectory` on the humanoid model
    (mirrored copies are named ``<name>_mirror``; looping clips cycled ``loop_cycles`` times)."""
    p = clip_poses(clip, rate_hz, mirror=mirror)
    if clip.loop and loop_cycles > 1:
        p = cycle(p, loop_cycles, blend_s)
    return poses_to_trajectory(p, model, clip.name + ("_mirror" if mirror else ""), clip.collection,
                               clip.loop, clip.fps)
