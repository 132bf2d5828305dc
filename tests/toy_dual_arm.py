"""A small two-arm MJCF with the fields of sim_mjx.scene.Scene that camera/contacts read.

Independent of sim_mjx.scene so the camera and contact tests also cover
geom kinds (box fingers, sphere wrist, cylinder, ellipsoid, mesh) the real
scene may not use.
"""
from __future__ import annotations

import types

import mujoco
import numpy as np

_ARM = """
<body name="{p}_base" pos="{x} 0 0.0" euler="0 0 {yaw}">
  <geom name="{p}_base_g" type="cylinder" size="0.05 0.03" rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>
  <joint name="{p}_waist" type="hinge" axis="0 0 1" range="-1.5 1.5"/>
  <body name="{p}_upper" pos="0 0 0.05">
    <joint name="{p}_shoulder" type="hinge" axis="0 1 0" range="-1.2 1.2"/>
    <geom name="{p}_upper_g" type="capsule" fromto="0 0 0 0 0 0.25" size="0.025" rgba="{c}"/>
    <body name="{p}_fore" pos="0 0 0.25">
      <joint name="{p}_elbow" type="hinge" axis="0 1 0" range="-1.5 1.5"/>
      <geom name="{p}_fore_g" type="capsule" fromto="0 0 0 0.22 0 0" size="0.02" rgba="{c}"/>
      <body name="{p}_wrist" pos="0.22 0 0">
        <joint name="{p}_forearm_roll" type="hinge" axis="1 0 0" range="-2 2"/>
        <joint name="{p}_wrist_angle" type="hinge" axis="0 1 0" range="-1.5 1.5"/>
        <joint name="{p}_wrist_rotate" type="hinge" axis="0 0 1" range="-2 2"/>
        <geom name="{p}_wrist_g" type="sphere" size="0.03" rgba="{c}"/>
        <geom name="{p}_palm_g" type="box" pos="0.04 0 0" size="0.015 0.035 0.012" rgba="{c}"/>
        <site name="{p}_pinch" pos="0.09 0 0"/>
        <body name="{p}_finger_a" pos="0.06 0.02 0">
          <joint name="{p}_finger_a" type="slide" axis="0 1 0" range="0 0.02"/>
          <geom name="{p}_finger_a_g" type="box" pos="0.025 0 0" size="0.025 0.006 0.01" rgba="{c}"/>
        </body>
        <body name="{p}_finger_b" pos="0.06 -0.02 0">
          <joint name="{p}_finger_b" type="slide" axis="0 -1 0" range="0 0.02"/>
          <geom name="{p}_finger_b_g" type="box" pos="0.025 0 0" size="0.025 0.006 0.01" rgba="{c}"/>
        </body>
      </body>
    </body>
  </body>
</body>
"""

_MJCF = """
<mujoco model="toy_dual_arm">
  <option timestep="0.005"/>
  <asset>
    <material name="floor_mat" rgba="0.45 0.45 0.5 1"/>
    <material name="table_mat" rgba="0.6 0.45 0.3 1"/>
    <mesh name="hull" vertex="0 0 0  0.04 0 0  0 0.04 0  0 0 0.05  0.04 0.04 0.05  0.04 0 0.05  0 0.04 0.05  0.04 0.04 0"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 2" dir="0.2 0.3 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" pos="0 0 -0.75" material="floor_mat"/>
    <geom name="table" type="box" size="0.6 0.4 0.02" pos="0.0 0.3 -0.02" material="table_mat"/>
    <camera name="head" pos="0 -0.35 0.65" xyaxes="1 0 0 0 0.6 0.8" fovy="60"/>
    {left}
    {right}
    <body name="bin" pos="0.3 0.45 0.0">
      <geom name="bin_floor" type="box" size="0.08 0.08 0.005" rgba="0.2 0.5 0.2 1"/>
      <geom name="bin_wall" type="box" pos="0.08 0 0.03" size="0.005 0.08 0.03" rgba="0.2 0.5 0.2 1"/>
    </body>
    <body name="slot0" pos="-0.1 0.35 0.04">
      <freejoint/><geom name="slot0_g" type="box" size="0.03 0.03 0.04" rgba="0.9 0.1 0.1 1"/>
    </body>
    <body name="slot1" pos="0.05 0.3 0.03">
      <freejoint/><geom name="slot1_g" type="sphere" size="0.03" rgba="0.1 0.3 0.9 1"/>
    </body>
    <body name="slot2" pos="0.12 0.2 0.03">
      <freejoint/><geom name="slot2_g" type="ellipsoid" contype="0" conaffinity="0" size="0.04 0.025 0.02" rgba="0.9 0.8 0.1 1"/>
    </body>
    <body name="slot3" pos="-0.25 0.25 0.0">
      <freejoint/><geom name="slot3_g" type="mesh" contype="0" conaffinity="0" mesh="hull" rgba="0.7 0.2 0.8 1"/>
    </body>
    <body name="slot4" pos="-0.05 0.15 0.03">
      <freejoint/><geom name="slot4_g" type="cylinder" contype="0" conaffinity="0" size="0.025 0.03" rgba="0.1 0.8 0.8 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def toy_scene() -> types.SimpleNamespace:
    """A Scene-shaped namespace: mjcf, model, head_cam, arm_* fields, slot_* fields."""
    left = _ARM.format(p="left", x=-0.3, yaw=90, c="0.85 0.85 0.85 1")
    right = _ARM.format(p="right", x=0.3, yaw=90, c="0.3 0.3 0.3 1")
    xml = _MJCF.format(left=left, right=right)
    m = mujoco.MjModel.from_xml_string(xml)

    def jid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)

    def gid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)

    def bid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)

    names = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
    arm_q = np.array([[m.jnt_qposadr[jid(f"{p}_{n}")] for n in names] for p in ("left", "right")])
    arm_d = np.array([[m.jnt_dofadr[jid(f"{p}_{n}")] for n in names] for p in ("left", "right")])
    grip = np.array([[m.jnt_qposadr[jid(f"{p}_finger_{f}")] for f in "ab"] for p in ("left", "right")])
    arm_geoms = tuple(np.array([gid(f"{p}_{g}_g") for g in ("upper", "fore", "wrist", "palm", "finger_a", "finger_b")])
                      for p in ("left", "right"))
    slots = [f"slot{i}" for i in range(5)]
    slot_body = np.array([bid(s) for s in slots])
    return types.SimpleNamespace(
        mjcf=xml, model=m, head_cam=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "head"),
        arm_qpos_adr=arm_q, arm_dof_adr=arm_d, gripper_qpos_adr=grip, arm_geoms=arm_geoms,
        slot_body=slot_body, slot_geom=np.array([gid(f"{s}_g") for s in slots]),
        slot_qpos_adr=np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in slot_body]),
        receptacles={}, ee_site=np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{p}_pinch")
                                          for p in ("left", "right")]))
