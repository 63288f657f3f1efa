"""LocoMuJoCo trajectory files (write + read) and BeyondMimic / mjlab motion files (read)."""
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("pybullet_data")

from sdo.config import AdapterSource
from sdo.data.adapters import AdapterError, read_beyondmimic, read_locomujoco, read_source, write_locomujoco
from sdo.data.clips import load_collection_clips
from sdo.data.humanoid import build_humanoid_xml, layout_from_model, load_model
from sdo.data.kinematics import clip_trajectory


@pytest.fixture(scope="module")
def setup():
    model = load_model(build_humanoid_xml())
    layout = layout_from_model(model)
    clips = load_collection_clips(["walker"])
    trajs = [clip_trajectory(clips[k], model) for k in ("walker/0walk_forward", "walker/turn_left0")]
    return model, layout, trajs


def test_locomujoco_round_trip(setup, tmp_path):
    model, layout, trajs = setup
    p = tmp_path / "loco.npz"
    write_locomujoco(p, trajs, model, layout)
    with np.load(p) as z:
        assert set(z.files) >= {"qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com", "site_xpos", "site_xmat",
                                "split_points", "joint_names", "frequency"}
        assert z["split_points"].tolist() == [0, trajs[0].frames, trajs[0].frames + trajs[1].frames]
        assert z["cvel"].shape == (sum(t.frames for t in trajs), model.nbody, 6)
    back = read_locomujoco(p, layout)
    assert [t.name for t in back] == [t.name for t in trajs]
    for a, b in zip(trajs, back):
        for k, arr in a.arrays().items():
            assert np.array_equal(arr, getattr(b, k)), k
        assert (a.collection, a.loop, a.source_fps) == (b.collection, b.loop, b.source_fps)


def test_locomujoco_bad_files(setup, tmp_path):
    model, layout, trajs = setup
    p = tmp_path / "loco.npz"
    write_locomujoco(p, trajs[:1], model, layout)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    bad = dict(arrays)
    del bad["split_points"]
    np.savez(tmp_path / "a.npz", **bad)
    with pytest.raises(AdapterError, match=r"a.npz: missing LocoMuJoCo key\(s\) \['split_points'\]"):
        read_locomujoco(tmp_path / "a.npz", layout)
    bad = dict(arrays, qpos=arrays["qpos"][:, :30])
    np.savez(tmp_path / "b.npz", **bad)
    with pytest.raises(AdapterError, match="do not fit nq=35"):
        read_locomujoco(tmp_path / "b.npz", layout)
    bad = dict(arrays, frequency=np.array(40.0))
    np.savez(tmp_path / "c.npz", **bad)
    with pytest.raises(AdapterError, match="frequency 40.0 Hz"):
        read_locomujoco(tmp_path / "c.npz", layout)
    bad = dict(arrays, split_points=np.array([0, 5, 3, arrays["qpos"].shape[0]]))
    np.savez(tmp_path / "d.npz", **bad)
    with pytest.raises(AdapterError, match="split_points"):
        read_locomujoco(tmp_path / "d.npz", layout)


def _bm_file(path, tr, fps, nj=None, drop=None):
    nj = nj or tr.qpos.shape[1] - 7
    arrays = {"fps": np.array([fps]), "joint_pos": tr.qpos[:, 7:7 + nj], "joint_vel": tr.qvel[:, 6:6 + nj],
              "body_pos_w": tr.xpos[:, 1:], "body_quat_w": tr.xquat[:, 1:],
              "body_lin_vel_w": np.repeat(tr.qvel[:, None, :3], tr.xpos.shape[1] - 1, axis=1),
              "body_ang_vel_w": np.repeat(
                  np.stack([__import__("sdo.data.kinematics", fromlist=["wxyz_to_rot"]).wxyz_to_rot(q).apply(w)
                            for q, w in zip(tr.qpos[:, 3:7], tr.qvel[:, 3:6])])[:, None], tr.xpos.shape[1] - 1, axis=1)}
    if drop:
        del arrays[drop]
    np.savez(path, **arrays)


def test_beyondmimic_reader(setup, tmp_path):
    model, layout, trajs = setup
    tr = trajs[0]
    p = tmp_path / "bm.npz"
    _bm_file(p, tr, 100.0)
    got = read_beyondmimic(p, layout, model, collection="mjlab")
    assert got.collection == "mjlab" and got.frames == tr.frames
    assert np.allclose(got.qpos, tr.qpos) and np.allclose(got.qvel, tr.qvel, atol=1e-9)
    assert np.allclose(got.site_xpos, tr.site_xpos)
    # other fps: resampled to the layout's rate
    _bm_file(p, tr, 50.0)
    half = read_beyondmimic(p, layout, model)
    assert half.frames == 2 * (tr.frames - 1) + 1 and half.rate_hz == 100.0
    # via the config entry
    _bm_file(p, tr, 100.0)
    [t] = read_source(AdapterSource(format="beyondmimic", path=str(p), name="x"), layout, model)
    assert t.name == "x"


def test_beyondmimic_refuses_mismatch(setup, tmp_path):
    model, layout, trajs = setup
    p = tmp_path / "g1.npz"
    _bm_file(p, trajs[0], 50.0, nj=20)
    with pytest.raises(AdapterError, match="joint_pos has 20 joints, the model has 28"):
        read_beyondmimic(p, layout, model)
    _bm_file(p, trajs[0], 50.0, drop="body_quat_w")
    with pytest.raises(AdapterError, match=r"missing BeyondMimic key\(s\) \['body_quat_w'\]"):
        read_beyondmimic(p, layout, model)
