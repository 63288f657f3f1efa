"""Clip reading and validation, hinge round trip, resampling, mirroring, cycling."""
import json

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("pybullet_data")

from sdo.data.clips import CLIP_COLUMNS, ClipError, load_collection_clips, read_clip
from sdo.data.humanoid import R_C, REVOLUTE, SPHERICAL, build_humanoid_xml, load_model
from sdo.data.kinematics import (clip_local_poses, clip_poses, cycle, heading, hinges_to_rotations, mirror_local,
                                 rotations_to_hinges, rot_to_wxyz, wxyz_to_rot)


@pytest.fixture(scope="module")
def clips():
    return load_collection_clips()


@pytest.fixture(scope="module")
def model():
    return load_model(build_humanoid_xml())


def test_twenty_clips_two_collections(clips):
    assert len(clips) == 20
    assert {c.collection for c in clips.values()} == {"deepmimic", "walker"}
    assert sum(c.collection == "walker" for c in clips.values()) == 5


def _quat_err(a, b):
    """Rotation angle between unit quaternions (w,x,y,z), sign-free."""
    return float((wxyz_to_rot(a) * wxyz_to_rot(b).inv()).magnitude())


def test_hinges_round_trip_to_clip_quaternions(clips, model):
    """Hinge angles set in MuJoCo reproduce every clip's local joint quaternions (y-up, as in the file)."""
    d = mujoco.MjData(model)
    worst = 0.0
    rc = wxyz_to_rot(rot_to_wxyz(__import__("scipy.spatial.transform", fromlist=["Rotation"]).Rotation.from_matrix(R_C)))
    for clip in clips.values():
        p = clip_local_poses(clip)
        h = rotations_to_hinges(p.rot, p.ang)
        for t in range(len(p.times)):
            d.qpos[:3] = p.root_pos[t]
            d.qpos[3:7] = rot_to_wxyz(p.root_rot[t])
            d.qpos[7:] = h[t]
            mujoco.mj_kinematics(model, d)
            for j in SPHERICAL + ("right_knee", "left_knee", "right_elbow", "left_elbow"):
                b = model.body(j).id
                par = model.body_parentid[b]
                local = wxyz_to_rot(d.xquat[par]).inv() * wxyz_to_rot(d.xquat[b])
                local_yup = rot_to_wxyz(rc.inv() * local * rc)
                col = CLIP_COLUMNS[j]
                if j in REVOLUTE:
                    ang = clip.frames[t, col][0]
                    want = np.array([np.cos(ang / 2), 0, 0, np.sin(ang / 2)])  # about the URDF z axis
                else:
                    want = clip.frames[t, col]
                worst = max(worst, float(_quat_err(local_yup, want)))
            root_yup = rot_to_wxyz(rc.inv() * wxyz_to_rot(d.xquat[model.body("root").id]) * rc)
            worst = max(worst, float(_quat_err(root_yup, clip.frames[t, 4:8])))
    # measured max error over all 20 clips, every source frame: 1.1e-15 rad
    assert worst < 1e-9, worst


def test_euler_split_inverse(clips):
    p = clip_local_poses(clips["deepmimic/backflip"])
    h = rotations_to_hinges(p.rot, p.ang)
    back = hinges_to_rotations(h)
    for j in SPHERICAL:
        assert (back[j] * p.rot[j].inv()).magnitude().max() < 1e-9


def test_resampled_clip_is_continuous(clips):
    for key in ("walker/0walk_forward", "deepmimic/run", "deepmimic/spin"):
        p = clip_poses(clips[key], 100.0)
        assert p.frames == int(np.floor(clips[key].duration_s * 100 + 1e-6)) + 1
        assert np.abs(np.diff(p.hinges, axis=0)).max() < 0.5
        assert np.all(np.sum(p.root_quat[1:] * p.root_quat[:-1], axis=1) > 0.99)


def test_turn_directions_in_z_up(clips):
    """Left turns turn counter-clockwise seen from above (+yaw), right turns clockwise."""
    for key, sign in (("walker/turn_left0", 1), ("walker/turn_left1", 1), ("walker/turn_right0", -1)):
        p = clip_poses(clips[key], 100.0)
        h = np.unwrap(heading(p.root_quat))
        assert np.sign(h[-1] - h[0]) == sign


def test_mirror_twice_is_identity_and_swaps_sides(clips):
    p = clip_local_poses(clips["deepmimic/kick"])
    m = mirror_local(p)
    mm = mirror_local(m)
    assert np.allclose(mm.root_pos, p.root_pos)
    for j in SPHERICAL:
        assert (mm.rot[j] * p.rot[j].inv()).magnitude().max() < 1e-9
    assert np.allclose(m.ang["left_knee"], p.ang["right_knee"])
    assert np.allclose(m.root_pos[:, 1], -p.root_pos[:, 1])


def test_cycle_carries_root_forward(clips):
    p = clip_poses(clips["walker/turn_left0"], 100.0)
    c = cycle(p, 3, 0.1)
    assert c.frames == 3 * p.frames - 2
    h = np.unwrap(heading(c.root_quat))
    one = np.unwrap(heading(p.root_quat))
    assert h[-1] - h[0] == pytest.approx(3 * (one[-1] - one[0]), abs=0.1)
    steps = np.linalg.norm(np.diff(c.root_pos[:, :2], axis=0), axis=1)
    assert steps.max() < 2 * np.linalg.norm(np.diff(p.root_pos[:, :2], axis=0), axis=1).max()


# ---------------------------------------------------------------------------------- bad files
def _write(tmp_path, obj, name="bad.txt"):
    f = tmp_path / name
    f.write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return f


def _good_frames(n=3):
    row = [0.1] + [0, 0.9, 0] + [1, 0, 0, 0] + [1, 0, 0, 0] * 2 + [1, 0, 0, 0, 0] + [1, 0, 0, 0] * 2 + [0] \
        + [1, 0, 0, 0, 0] + [1, 0, 0, 0] * 2 + [0]
    assert len(row) == 44
    return [list(row) for _ in range(n)]


def test_good_generated_file_reads(tmp_path):
    c = read_clip(_write(tmp_path, {"Loop": "wrap", "Frames": _good_frames()}))
    assert c.loop and c.duration_s == pytest.approx(0.2)


@pytest.mark.parametrize("mutate, message", [
    (lambda o: o.pop("Frames"), "missing key 'Frames'"),
    (lambda o: o["Frames"][1].pop(), "frame 1 has 43 values, expected 44"),
    (lambda o: o["Frames"][2].__setitem__(5, float("nan")), "frame 2 has a non-finite value"),
    (lambda o: o["Frames"][0].__setitem__(0, 0.0), "frame 0 has duration 0.0"),
    (lambda o: o["Frames"][1].__setitem__(0, -0.1), "frame 1 has duration -0.1"),
    (lambda o: o.__setitem__("Loop", "sometimes"), "'Loop' must be"),
    (lambda o: o["Frames"][1].__setitem__(slice(4, 8), [0, 0, 0, 0]), "frame 1 columns 4-7"),
])
def test_bad_files_refused(tmp_path, mutate, message):
    obj = {"Loop": "none", "Frames": _good_frames()}
    mutate(obj)
    f = tmp_path / "bad.txt"
    f.write_text(json.dumps(obj))
    with pytest.raises(ClipError) as ei:
        read_clip(f)
    assert message in str(ei.value) and str(f) in str(ei.value)


def test_not_json_refused(tmp_path):
    with pytest.raises(ClipError, match="not valid JSON"):
        read_clip(_write(tmp_path, "{frames"))
