"""Dataset building, roles, the formal reference, the portable file and the CLI."""
import json
import subprocess
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("pybullet_data")

from sdo.config import DatasetConfig, ReferenceConfig, RolesConfig
from sdo.data.build import build_dataset, default_dataset_config
from sdo.data.dataset import DatasetError, MotionDataset
from sdo.data.humanoid import load_model


@pytest.fixture(scope="module")
def ds():
    return build_dataset(default_dataset_config())


@pytest.fixture(scope="module")
def saved(ds, tmp_path_factory):
    p = tmp_path_factory.mktemp("ds") / "corpus.npz"
    ds.save(p)
    return p


def test_default_roles(ds):
    assert len(ds.trajectories) == 21
    assert ds.layout.state_dim() == 69 and ds.layout.nq == 35 and ds.layout.nv == 34
    assert set(ds.roles["validation"]).isdisjoint(ds.roles["pretrain"])
    assert set(ds.roles["validation"]).isdisjoint(ds.roles["calibration"])
    # issue 18: calibration and validation are never pretrained on, and neither is a source clip of the
    # formal reference (the five walker clips)
    assert set(ds.roles["calibration"]).isdisjoint(ds.roles["pretrain"])
    walker = {n for n, t in ds.trajectories.items() if t.collection == "walker"}
    assert walker and walker.isdisjoint(ds.roles["calibration"]) and walker.isdisjoint(ds.roles["validation"])
    assert ds.roles["formal"] == ("walk_turn",)
    assert ds.roles["calibration"] == ("walk",) and ds.roles["validation"] == ("run",)
    assert len(ds.roles["pretrain"]) + len(ds.roles["validation"]) + len(ds.roles["calibration"]) == 20


def test_formal_reference(ds):
    ref = ds.trajectories["walk_turn"]
    assert ref.collection == "reference" and ref.duration_s >= 10.0
    src = max(np.abs(np.diff(ds.trajectories[n].qpos[:, 7:], axis=0)).max()
              for n in ("0walk_forward", "turn_left0", "turn_left1", "turn_right0", "turn_right1"))
    jump = np.abs(np.diff(ref.qpos[:, 7:], axis=0)).max()
    assert jump <= src + 1e-9, (jump, src)
    # root position continuous: no step longer than within the walker clips
    step = np.linalg.norm(np.diff(ref.qpos[:, :3], axis=0), axis=1).max()
    assert step < 0.02


def test_fk_matches_mujoco(ds):
    model = load_model(ds.model_xml)
    d = mujoco.MjData(model)
    ref = ds.trajectories["walk_turn"]
    err = 0.0
    for t in range(0, ref.frames, 7):
        d.qpos[:] = ref.qpos[t]
        mujoco.mj_kinematics(model, d)
        err = max(err, np.abs(d.xpos - ref.xpos[t]).max(), np.abs(d.site_xpos - ref.site_xpos[t]).max(),
                  np.abs(d.site_xmat - ref.site_xmat[t]).max())
    assert err < 1e-12


def test_qvel_frames_are_mujocos(ds):
    """Integrating qvel with MuJoCo's own mj_integratePos moves qpos to the next frame (to O(dt^2))."""
    model = load_model(ds.model_xml)
    tr = ds.trajectories["0walk_forward"]
    dt = 1.0 / tr.rate_hz
    errs = []
    for t in range(1, tr.frames - 1):
        q = tr.qpos[t - 1].copy()
        v = (tr.qvel[t - 1] + tr.qvel[t]) / 2
        mujoco.mj_integratePos(model, q, v, dt)
        errs.append(np.abs(q[:3] - tr.qpos[t, :3]).max())
        errs.append(1 - abs(np.dot(q[3:7], tr.qpos[t, 3:7])))
    assert max(errs) < 1e-3
    # a wrong frame (world instead of local angular velocity) would be caught:
    assert np.abs(tr.qvel[:, 3:6]).max() > 0.1


def test_feet_on_floor(ds):
    sites = list(ds.layout.site_names)
    f = [sites.index("right_foot"), sites.index("left_foot")]
    for n in ("walk", "0walk_forward", "walk_turn"):
        fz = ds.trajectories[n].site_xpos[:, f, 2]
        assert 0.0 <= fz.min() < 0.03


def test_file_reloads_bit_identically(ds, saved):
    back = MotionDataset.load(saved)
    assert back.sha256() == ds.sha256()
    assert back.model_xml == ds.model_xml and back.roles == ds.roles
    for n, t in ds.trajectories.items():
        for k, a in t.arrays().items():
            b = getattr(back.trajectories[n], k)
            assert a.dtype == b.dtype and np.array_equal(a, b)


def test_load_needs_numpy_only(saved):
    code = ("import sys; sys.modules['mujoco']=None; sys.modules['pybullet']=None; sys.modules['pybullet_data']=None;"
            "sys.modules['scipy']=None; from sdo.data.dataset import MotionDataset;"
            f"d=MotionDataset.load({str(saved)!r}); print(len(d.trajectories))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "21"


def test_corrupted_file_refused(saved, tmp_path):
    raw = bytearray(saved.read_bytes())
    bad = tmp_path / "bad.npz"
    raw[len(raw) // 2] ^= 0xFF
    bad.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="bad.npz"):
        MotionDataset.load(bad)
    (tmp_path / "trunc.npz").write_bytes(saved.read_bytes()[:1000])
    with pytest.raises(DatasetError, match="corrupted or truncated"):
        MotionDataset.load(tmp_path / "trunc.npz")


def test_edited_array_refused(saved, tmp_path):
    with np.load(saved) as z:
        arrays = {k: z[k] for k in z.files}
    orig = arrays["t/walk/qpos"]
    arrays["t/walk/qpos"] = orig + 1e-9
    np.savez(tmp_path / "edited.npz", **arrays)
    with pytest.raises(DatasetError, match="checksum mismatch for 't/walk/qpos'"):
        MotionDataset.load(tmp_path / "edited.npz")
    arrays["t/walk/qpos"] = orig
    del arrays["t/walk/qvel"]
    np.savez(tmp_path / "missing.npz", **arrays)
    with pytest.raises(DatasetError, match="'t/walk/qvel' is missing"):
        MotionDataset.load(tmp_path / "missing.npz")


def test_trajectory_shapes_validated(ds):
    t = ds.trajectories["walk"]
    from sdo.data.dataset import Trajectory
    args = {k: getattr(t, k) for k in ("name", "collection", "qpos", "qvel", "xpos", "xquat", "site_xpos",
                                        "site_xmat", "site_cvel", "loop", "source_fps")}
    with pytest.raises(DatasetError, match="qvel has 10 frames"):
        Trajectory(**{**args, "qvel": t.qvel[:10]})
    bad = t.qpos.copy()
    bad[5, 2] = np.nan
    with pytest.raises(DatasetError, match="non-finite value at frame 5"):
        Trajectory(**{**args, "qpos": bad})
    with pytest.raises(DatasetError, match="do not match the layout"):
        MotionDataset(ds.model_xml, ds.layout, {"walk": Trajectory(**{**args, "qpos": t.qpos[:, :30]})})


def _roles(**kw):
    base = dict(pretrain=["deepmimic/*"], calibration=["walker/*"], validation=["deepmimic/walk"])
    base.update(kw)
    return RolesConfig(**base)


def test_role_overlap_is_an_error(ds):
    from sdo.data.build import resolve_roles
    with pytest.raises(DatasetError, match="clip 'walk' is in both 'pretrain' and 'validation'"):
        resolve_roles(_roles(), ds.trajectories)
    ok = resolve_roles(_roles(allow_overlap=[("validation", "pretrain")]), ds.trajectories)
    assert "walk" in ok["pretrain"] and ok["validation"] == ("walk",)
    with pytest.raises(DatasetError, match="matches no clip; available: deepmimic/backflip"):
        resolve_roles(_roles(validation=["deepmimic/moonwalk"]), ds.trajectories)


def test_reference_with_unknown_segment():
    from sdo.data.clips import load_collection_clips
    from sdo.data.reference import ReferenceError, build_reference
    with pytest.raises(ReferenceError, match="unknown clip 'walker/fly'"):
        build_reference(ReferenceConfig(segments=["walker/fly"]), load_collection_clips(["walker"]), None)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "sdo.data.cli", *args], capture_output=True, text=True)


def test_cli_list_json():
    r = _cli("list", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert len(out["clips"]) == 20
    assert {c["collection"] for c in out["clips"]} == {"deepmimic", "walker"}
    assert out["state_dim"] == 69 and out["nq"] == 35 and out["nv"] == 34
    assert set(out["clips"][0]) >= {"name", "collection", "duration_s", "fps", "loop", "frames"}
    formal = [r for r in out["references"] if r["role"] == "formal"]
    assert formal and formal[0]["duration_s"] >= 10.0


def test_cli_export_spec_and_errors(tmp_path, saved):
    spec = tmp_path / "spec.yaml"
    spec.write_text("stages:\n  - kind: pretrain\n    data: {}\n  - kind: dataset\n    data:\n"
                    f"      from_file: {saved}\n"
                    "      roles:\n        pretrain: ['walker/*']\n        calibration: ['walker/turn_left0']\n"
                    "        validation: ['deepmimic/walk']\n        allow_overlap: [[pretrain, calibration]]\n")
    out = tmp_path / "o.npz"
    # calibration on a clip the formal walk_turn is composed from: refused, one line naming file and field
    r = _cli("export", str(spec), "-o", str(out))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert f"{spec}: data.roles.calibration: clip 'turn_left0' is a source clip of the formal reference" in r.stderr
    spec.write_text(spec.read_text().replace("[[pretrain, calibration]]", "[[pretrain, calibration], [calibration, formal]]"))
    r = _cli("export", str(spec), "-o", str(out))
    assert r.returncode == 0, r.stderr
    d = MotionDataset.load(out)
    assert d.roles["calibration"] == ("turn_left0",) and len(d.roles["pretrain"]) == 5
    spec.write_text("kind: dataset\ndata:\n  roles: {pretrain: [], calibration: []}\n")
    r = _cli("export", str(spec), "-o", str(out))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "validation" in r.stderr
    assert "Traceback" not in r.stderr
    r = _cli("plot", "nope", "-o", str(tmp_path / "x.png"), "--dataset", str(saved))
    assert r.returncode == 2 and "unknown clip 'nope'" in r.stderr


def test_cli_check_and_plot(tmp_path, saved):
    r = _cli("check", "--json", "--dataset", str(saved), "-o", str(tmp_path / "c.csv"))
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["summary"]["trajectories"] == 21 and res["summary"]["replay_max_err"] < 1e-9
    assert not res["summary"]["penetrating"] and res["summary"]["limit_violations"] == 0
    assert (tmp_path / "c.md").exists() and (tmp_path / "c.csv").read_text().count("\n") == 22
    r = _cli("plot", "reference/walk_turn", "-o", str(tmp_path / "w.png"), "--dataset", str(saved), "--frames", "4")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "w.png").read_bytes()[:4] == b"\x89PNG"
