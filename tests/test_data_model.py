"""The generated humanoid: structure, MuJoCo and MJX loading and stepping, Euler orders."""
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from sdo.data.humanoid import (EULER_ORDER, SITE_NAMES, SPHERICAL, TORQUE_LIMIT, build_humanoid_xml, hinge_body,
                               hinge_names, layout_from_model, load_model)


@pytest.fixture(scope="module")
def model():
    return load_model(build_humanoid_xml())


def test_structure(model):
    assert (model.nq, model.nv, model.nu) == (35, 34, 28)
    hinges = [i for i in range(model.njnt) if model.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == 28
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert [model.joint(i).name for i in hinges] == hinge_names()
    assert layout_from_model(model).state_dim() == 69
    # masses from the URDF (45 kg without the 1e-4 kg base link)
    assert model.body_mass.sum() == pytest.approx(45.0)
    for name in SITE_NAMES:
        assert model.site(name).id >= 0
    for i in range(model.nu):
        j = model.joint(model.actuator_trnid[i, 0]).name
        key = hinge_body(j).split("_")[-1]
        assert model.actuator_gear[i, 0] == TORQUE_LIMIT[key]
        assert tuple(model.actuator_ctrlrange[i]) == (-1.0, 1.0)
    assert model.opt.timestep == 0.002


def test_only_feet_touch_the_floor(model):
    floor = model.geom("floor").id
    touching = []
    for g in range(model.ngeom):
        if g == floor:
            continue
        a = (model.geom_contype[g] & model.geom_conaffinity[floor]) | (model.geom_contype[floor] & model.geom_conaffinity[g])
        if a:
            touching.append(model.body(model.geom_bodyid[g]).name)
        for h in range(model.ngeom):
            if h not in (g, floor):
                assert not ((model.geom_contype[g] & model.geom_conaffinity[h]) | (model.geom_contype[h] & model.geom_conaffinity[g]))
    assert sorted(touching) == ["left_ankle", "right_ankle"]


def test_segment_lengths_match_urdf(model):
    d = mujoco.MjData(model)
    d.qpos[:] = 0
    d.qpos[3] = 1
    mujoco.mj_kinematics(model, d)
    thigh = np.linalg.norm(d.xpos[model.body("right_knee").id] - d.xpos[model.body("right_hip").id])
    shin = np.linalg.norm(d.xpos[model.body("right_ankle").id] - d.xpos[model.body("right_knee").id])
    assert thigh == pytest.approx(1.686184 * 0.25) and shin == pytest.approx(1.639480 * 0.25)
    # z-up: the chest is above the pelvis, the right hip on the -y side, the toe forward (+x)
    assert d.xpos[model.body("chest").id][2] > d.xpos[model.body("root").id][2]
    assert d.xpos[model.body("right_hip").id][1] < 0 < d.xpos[model.body("left_hip").id][1]
    assert d.site_xpos[model.site("right_foot").id][0] > d.xpos[model.body("right_ankle").id][0]


def test_steps_in_mujoco(model):
    d = mujoco.MjData(model)
    mujoco.mj_resetData(model, d)
    rng = np.random.default_rng(0)
    for _ in range(500):
        d.ctrl[:] = rng.uniform(-1, 1, model.nu)
        mujoco.mj_step(model, d)
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    assert d.qpos[2] < 1.0  # fell under gravity from the 1 m start


@pytest.mark.slow
def test_loads_and_steps_in_mjx(model):
    jax = pytest.importorskip("jax")
    mjx = pytest.importorskip("mujoco.mjx")
    mx = mjx.put_model(model)
    dx = mjx.make_data(mx)
    step = jax.jit(mjx.step)
    for _ in range(3):
        dx = step(mx, dx)
    q = np.asarray(dx.qpos)
    assert q.shape == (35,) and np.isfinite(q).all()
    # same physics as MuJoCo on CPU for a few steps (loose: different solvers' float paths)
    d = mujoco.MjData(model)
    for _ in range(3):
        mujoco.mj_step(model, d)
    assert np.abs(q - d.qpos).max() < 1e-3


def test_euler_orders_avoid_gimbal_lock():
    from sdo.data.clips import load_collection_clips
    from sdo.data.kinematics import clip_local_poses

    worst = {}
    for clip in load_collection_clips().values():
        p = clip_local_poses(clip)
        for j in SPHERICAL:
            mid = np.abs(p.rot[j].as_euler(EULER_ORDER[j])[:, 1]).max()
            worst[j] = max(worst.get(j, 0.0), np.degrees(mid))
    # measured: chest 24.7, neck 38.5, hips 55.8, ankles 51.0, shoulders 80.2 degrees
    assert max(worst[j] for j in SPHERICAL if "shoulder" not in j) < 60
    assert max(worst["right_shoulder"], worst["left_shoulder"]) < 85
