"""A tiny humanoid-like MJCF model and a kinematic reference for the control tests (shared helpers)."""
from types import SimpleNamespace

import mujoco
import numpy as np

TINY_XML = """
<mujoco model="tiny_walker">
  <compiler angle="radian"/>
  <option timestep="0.002"/>
  <default>
    <joint damping="1" armature="0.01" limited="true" range="-1.5 1.5"/>
    <geom contype="0" conaffinity="0" density="500"/>
    <motor ctrllimited="true" ctrlrange="-1 1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="10 10 0.1" contype="1" conaffinity="0"/>
    <body name="torso" pos="0 0 0.75">
      <freejoint name="root"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.3" size="0.08"/>
      <site name="upper_body" pos="0 0 0.2"/>
      <site name="head" pos="0 0 0.35"/>
      <body name="rleg" pos="0 -0.1 0">
        <joint name="rhip" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.35" size="0.04"/>
        <body name="rshin" pos="0 0 -0.35">
          <joint name="rknee" type="hinge" axis="0 1 0" range="-2 0.1"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.035"/>
          <geom name="rfoot" type="sphere" pos="0 0 -0.33" size="0.05" contype="0" conaffinity="1"/>
          <site name="right_foot" pos="0 0 -0.33"/>
        </body>
      </body>
      <body name="lleg" pos="0 0.1 0">
        <joint name="lhip" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.35" size="0.04"/>
        <body name="lshin" pos="0 0 -0.35">
          <joint name="lknee" type="hinge" axis="0 1 0" range="-2 0.1"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.035"/>
          <geom name="lfoot" type="sphere" pos="0 0 -0.33" size="0.05" contype="0" conaffinity="1"/>
          <site name="left_foot" pos="0 0 -0.33"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="rhip" gear="40"/><motor joint="rknee" gear="40"/>
    <motor joint="lhip" gear="40"/><motor joint="lknee" gear="40"/>
  </actuator>
</mujoco>
"""

SITES = ("upper_body", "head", "right_foot", "left_foot")


def tiny_layout():
    return SimpleNamespace(
        nq=11, nv=10, quat_blocks=np.array([[3, 4, 5, 6]]), pos_idx=np.array([0, 1, 2, 7, 8, 9, 10]),
        site_names=SITES, main_site="upper_body", joint_names=("rhip", "rknee", "lhip", "lknee"), rate_hz=100.0,
    )


def tiny_xml(gravity: bool = True, damping: float = 1.0) -> str:
    """The tiny walker; ``gravity=False`` floats it and a large ``damping`` makes the legs stop
    unless driven (with :func:`ramp_qpos`, an easy tracking task for PPO tests)."""
    xml = TINY_XML.replace('damping="1"', f'damping="{damping}"')
    if not gravity:  # floating in space: no gravity and no floor (no contacts: a smaller program)
        xml = xml.replace('<option timestep="0.002"/>', '<option timestep="0.002" gravity="0 0 0"/>')
        xml = xml.replace('<geom name="floor" type="plane" size="10 10 0.1" contype="1" conaffinity="0"/>', "")
        # and no joint limits: with no constraint rows at all MJX skips its solver (much faster to compile)
        xml = xml.replace('limited="true" ', 'limited="false" ').replace(' range="-2 0.1"', "")
    return xml


def ramp_qpos(T=150):
    """Static floating torso; hips and knees turn at a constant 1 rad/s, the legs in opposite senses
    (so the reaction torques on the floating torso cancel)."""
    t = np.arange(T) / 100.0
    q = np.zeros((T, 11))
    q[:, 2] = 0.72
    q[:, 3] = 1.0
    q[:, 7] = -0.7 + t
    q[:, 9] = 0.7 - t
    q[:, 8] = -0.2 - t
    q[:, 10] = -1.7 + t
    return q


def tiny_qpos(T=120, phase=0.0, yaw_rate=0.3, speed=0.5):
    """A walking-like kinematic trajectory at 100 Hz: forward drift, slow turn, swinging legs."""
    t = np.arange(T) / 100.0
    q = np.zeros((T, 11))
    yaw = yaw_rate * t
    q[:, 0] = speed * t * np.cos(yaw) + 1.0
    q[:, 1] = speed * t * np.sin(yaw) - 2.0
    q[:, 2] = 0.72 + 0.01 * np.sin(2 * np.pi * 2 * t + phase)
    q[:, 3] = np.cos(yaw / 2)
    q[:, 6] = np.sin(yaw / 2)
    w = 2 * np.pi * 1.0 * t + phase
    q[:, 7] = 0.4 * np.sin(w)
    q[:, 8] = -0.4 * (1 + np.sin(w + 1.0)) / 2
    q[:, 9] = -0.4 * np.sin(w)
    q[:, 10] = -0.4 * (1 - np.sin(w + 1.0)) / 2
    return q


def tiny_model():
    return mujoco.MjModel.from_xml_string(TINY_XML)
