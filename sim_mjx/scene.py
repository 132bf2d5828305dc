"""The dual-arm world as MJCF generated in code, and the `Scene` handle everyone codes against.

Layout (world frame, metres): the table top is the plane z = 0 (collision is a
plane, so objects never fall off an edge; the visible table is a box). Both
arms face +y and stand on the table's back edge at x = -/+ ARM_X (left, right
as seen by the robot), 0.5 m apart with ~0.6 m reach, so their workspaces
overlap in the middle and they can collide. Receptacles sit in front of them.

Contact filtering (contype / conaffinity bits), so the JAX impl's candidate
pair list stays small:
  STATIC  1  table plane, receptacle walls   (collides with objects)
  OBJECT  2  object slots                    (collides with all below)
  LEFT    4  left arm links, palm, fingers   (collides with objects and the right arm)
  RIGHT   8  right arm links, palm, fingers  (collides with objects and the left arm)
An arm never collides with itself, the table or the receptacles (the expert
keeps above them), so the arm-arm pairs are 6 x 6. Visual-only geoms have contype=conaffinity=0.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import os
from typing import Optional

import mujoco
import numpy as np

from arms_jax.plumbing.errors import ConfigError, SimError
from sim_mjx import objects
from sim_mjx.config import SimConfig

JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
ARMS = ("left", "right")
ARM_X = 0.25           # |x| of each arm base
ARM_Y = 0.0            # y of the arm bases (table back edge)
FINGER_TRAVEL = 0.05  # m per finger from closed (0) to open (1); a 10 cm gap fits the widest classes (8 cm)
TABLE_HALF = (0.60, 0.50, 0.02)  # visual table box half extents
TABLE_CENTER_Y = 0.35
HOME_JOINTS = (0.0, -0.6, 0.9, 0.0, 0.9, 0.0)  # gripper raised in front of the base, pointing down-forward

# ViperX-300-like kinematics in the arm's own frame (x forward, z up): offsets of
# each child body from its parent.
_LINK_OFFSETS = {
    "shoulder_link": (0.0, 0.0, 0.079),
    "upper_arm_link": (0.0, 0.0, 0.04),
    "upper_forearm_link": (0.06, 0.0, 0.30),
    "lower_forearm_link": (0.20, 0.0, 0.0),
    "wrist_link": (0.10, 0.0, 0.0),
    "gripper_link": (0.07, 0.0, 0.0),
}
_JOINT_AXIS = {"waist": "0 0 1", "shoulder": "0 1 0", "elbow": "0 1 0",
               "forearm_roll": "1 0 0", "wrist_angle": "0 1 0", "wrist_rotate": "1 0 0"}
_JOINT_RANGE = {"waist": (-3.14158, 3.14158), "shoulder": (-1.85, 1.26), "elbow": (-1.76, 1.61),
                "forearm_roll": (-3.14158, 3.14158), "wrist_angle": (-1.87, 2.23),
                "wrist_rotate": (-3.14158, 3.14158)}
_KP = {"waist": 80, "shoulder": 160, "elbow": 120, "forearm_roll": 30, "wrist_angle": 40, "wrist_rotate": 20}
_KV = {"waist": 8, "shoulder": 16, "elbow": 12, "forearm_roll": 2, "wrist_angle": 3, "wrist_rotate": 1.5}
_LINK_MASS = {"shoulder_link": 0.8, "upper_arm_link": 0.8, "upper_forearm_link": 0.5,
              "lower_forearm_link": 0.3, "wrist_link": 0.2, "gripper_link": 0.3}

# Receptacles: name -> (centre x, centre y, inner half x, inner half y, wall half height, rgba).
_RECEPTACLES = {
    "bin": (0.0, 0.52, 0.10, 0.08, 0.045, "0.35 0.35 0.38 1"),
    "box": (-0.26, 0.44, 0.10, 0.07, 0.035, "0.62 0.45 0.28 1"),  # two cups side by side (8 cm rims)
    "tray": (0.26, 0.44, 0.10, 0.07, 0.012, "0.15 0.45 0.55 1"),
}
WALL_T = 0.006  # wall half thickness

STATIC, OBJECT, LEFT, RIGHT = 1, 2, 4, 8
_LINK_BITS = {"left": (LEFT, 0), "right": (RIGHT, LEFT)}  # (contype, conaffinity)


@dataclasses.dataclass(frozen=True)
class Receptacle:
    """A fixed open container. pos: centre of its inner volume [3]; half_size: inner half extents [3];
    drop_height: height above the table from which a held object is released into it."""
    pos: np.ndarray
    half_size: np.ndarray
    drop_height: float


def _v(x) -> str:
    return " ".join(f"{float(a):.6g}" for a in x)


def _look_at(pos, target) -> str:
    """MuJoCo camera xyaxes looking from `pos` at `target` with world z up."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    return _v(np.concatenate([r, u]))


def _arm_xml(side: str, wrist_camera: bool) -> str:
    """One arm: six hinges, a palm and two slide fingers, in its own frame rotated to face +y."""
    sign = -1.0 if side == "left" else 1.0
    ct, ca = _LINK_BITS[side]
    link_col = f'contype="{ct}" conaffinity="{ca}"'
    vis = 'contype="0" conaffinity="0" group="1"'
    p = side
    # collision capsules per link (from, to in the link frame), None = visual only
    shapes = {
        "shoulder_link": (None, "0 0 -0.06 0 0 0.04", 0.045),
        "upper_arm_link": ("cap", "0 0 0.02 0.06 0 0.28", 0.032),
        "upper_forearm_link": ("cap", "0.03 0 0 0.20 0 0", 0.028),
        "lower_forearm_link": ("cap", "0 0 0 0.08 0 0", 0.025),
        "wrist_link": (None, "0 0 0 0.05 0 0", 0.022),
    }
    xml = [f'<body name="{p}/base_link" pos="{sign * ARM_X} {ARM_Y} 0" quat="0.7071068 0 0 0.7071068">',
           f'<geom name="{p}/base_vis" type="box" size="0.06 0.06 0.02" pos="0 0 0.02" rgba="0.1 0.1 0.1 1" {vis}/>']
    close = ["</body>"]
    for joint, body in zip(JOINTS, list(_LINK_OFFSETS)):
        lo, hi = _JOINT_RANGE[joint]
        xml.append(f'<body name="{p}/{body}" pos="{_v(_LINK_OFFSETS[body])}" gravcomp="1">')
        xml.append(f'<joint name="{p}/{joint}" axis="{_JOINT_AXIS[joint]}" range="{lo} {hi}"/>')
        if body in shapes:
            kind, fromto, radius = shapes[body]
            attrs = link_col if kind else vis
            xml.append(f'<geom name="{p}/{body}_geom" type="capsule" fromto="{fromto}" size="{radius}" '
                       f'mass="{_LINK_MASS[body]}" rgba="0.15 0.15 0.17 1" {attrs}/>')
        close.append("</body>")
    # gripper_link: palm, two fingers, pinch site, optional wrist camera
    xml.append(f'<geom name="{p}/palm" type="box" size="0.025 0.045 0.02" pos="0.045 0 0" '
               f'mass="{_LINK_MASS["gripper_link"]}" rgba="0.2 0.2 0.22 1" {link_col}/>')
    xml.append(f'<site name="{p}/ee" pos="0.115 0 0" size="0.006" rgba="1 0 0 0.5" group="3"/>')
    if wrist_camera:
        xml.append(f'<camera name="{p}/wrist_cam" pos="0.04 0 0.045" xyaxes="0 -1 0 0.34 0 0.94" fovy="75"/>')
    for finger, s in (("finger_a", 1.0), ("finger_b", -1.0)):
        xml.append(f'<body name="{p}/{finger}" pos="0.07 0 0" gravcomp="1">'
                   f'<joint name="{p}/{finger}" type="slide" axis="0 {s:g} 0" range="0 {FINGER_TRAVEL}" '
                   f'damping="2" armature="0.01"/>'
                   f'<geom name="{p}/{finger}_pad" type="box" size="0.03 0.006 0.014" pos="0.035 {s * 0.006:g} 0" '
                   f'mass="0.05" friction="1.5 0.01 0.001" rgba="0.3 0.3 0.32 1" '
                   f'{link_col}/></body>')
    return "\n".join(xml + close[::-1])


def _receptacle_xml(name: str) -> str:
    cx, cy, hx, hy, hz, rgba = _RECEPTACLES[name]
    walls = [((cx - hx - WALL_T, cy), (WALL_T, hy + 2 * WALL_T)),
             ((cx + hx + WALL_T, cy), (WALL_T, hy + 2 * WALL_T)),
             ((cx, cy - hy - WALL_T), (hx, WALL_T)),
             ((cx, cy + hy + WALL_T), (hx, WALL_T))]
    out = [f'<geom name="{name}/wall{i}" type="box" pos="{x:.6g} {y:.6g} {hz:.6g}" size="{sx:.6g} {sy:.6g} {hz:.6g}" '
           f'rgba="{rgba}" contype="{STATIC}" conaffinity="0"/>' for i, ((x, y), (sx, sy)) in enumerate(walls)]
    out.append(f'<geom name="{name}/floor_vis" type="box" pos="{cx} {cy} 0.0005" size="{hx} {hy} 0.0005" '
               f'rgba="{rgba}" contype="0" conaffinity="0" group="1"/>')
    return "\n".join(out)


def park_positions(num_slots: int) -> np.ndarray:
    """[S,3] where absent objects wait: in the air behind the robot, out of the head camera's view."""
    return np.array([[-0.9 + 0.3 * s, -1.5, 0.3] for s in range(num_slots)], np.float64)


def _slot_xml(slot: int, park: np.ndarray) -> str:
    kind = objects.KINDS[slot % len(objects.KINDS)]
    first = objects.CLASSES[int(objects.class_ids_of_kind(kind)[0])]
    inertia = first.inertia
    if kind == "hull":
        geom = 'type="mesh" mesh="cup"'
    else:
        geom = f'type="{kind}" size="{_v(first.size[:{"sphere": 1, "capsule": 2, "box": 3}[kind]])}"'
    return (f'<body name="slot{slot}" pos="{_v(park)}">'
            f'<freejoint name="slot{slot}"/>'
            f'<inertial pos="0 0 0" mass="{first.mass}" diaginertia="{_v(inertia)}"/>'
            f'<geom name="slot{slot}_geom" {geom} rgba="{_v(first.rgba)}" '
            f'contype="{OBJECT}" conaffinity="{STATIC | OBJECT | LEFT | RIGHT}" '
            f'friction="1.0 0.01 0.001"/></body>')


def _actuator_xml(side: str) -> str:
    p = side
    out = [f'<position name="{p}/{j}" joint="{p}/{j}" kp="{_KP[j]}" kv="{_KV[j]}" '
           f'ctrlrange="{_JOINT_RANGE[j][0]} {_JOINT_RANGE[j][1]}" forcerange="-40 40"/>' for j in JOINTS]
    kp, kv = 800.0, 20.0
    # normalised gripper: force = kp * (travel * ctrl - q) - kv * qdot, ctrl 0 closed .. 1 open
    out.append(f'<general name="{p}/gripper" joint="{p}/finger_a" ctrlrange="0 1" ctrllimited="true" '
               f'forcerange="-25 25" forcelimited="true" gaintype="fixed" biastype="affine" '
               f'gainprm="{kp * FINGER_TRAVEL:g}" biasprm="0 {-kp:g} {-kv:g}"/>')
    return "\n".join(out)


def generate_mjcf(cfg: SimConfig) -> str:
    """The scene's MJCF text for `cfg` (physics options, arms, table, receptacles, object slots)."""
    park = park_positions(cfg.num_slots)
    cup = " ".join(_v(v) for v in objects.cup_vertices(cfg.cup_sides))
    head_pos, head_target = (0.0, -0.32, 0.62), (0.0, 0.38, 0.0)
    return f"""<mujoco model="arms_dual_arm">
<compiler angle="radian" autolimits="true"/>
<option timestep="{cfg.physics_dt}" iterations="{cfg.solver_iterations}" ls_iterations="{cfg.ls_iterations}"
        solver="{cfg.solver}" integrator="implicitfast" cone="pyramidal">
  <flag eulerdamp="disable"/>
</option>
<size memory="4M"/>
<visual><global offwidth="640" offheight="480"/></visual>
<default>
  <joint damping="0.5" armature="0.05"/>
  <geom solref="0.01 1" solimp="0.9 0.95 0.001"/>
</default>
<asset>
  <material name="table_mat" rgba="0.72 0.62 0.50 1"/>
  <material name="floor_mat" rgba="0.30 0.32 0.35 1"/>
  <mesh name="cup" vertex="{cup}"/>
</asset>
<worldbody>
<light name="sun" pos="0 0.3 2.0" dir="0 0 -1" directional="true"/>
<geom name="table_plane" type="plane" size="2 2 0.1" material="table_mat" contype="{STATIC}" conaffinity="0"/>
<geom name="table_vis" type="box" pos="0 {TABLE_CENTER_Y} {-TABLE_HALF[2] - 0.002}" size="{_v(TABLE_HALF)}"
      material="table_mat" contype="0" conaffinity="0" group="1"/>
<camera name="head_cam" pos="{_v(head_pos)}" xyaxes="{_look_at(head_pos, head_target)}" fovy="{cfg.camera_fovy}"/>
{_receptacle_xml("bin")}
{_receptacle_xml("box")}
{_receptacle_xml("tray")}
{_arm_xml("left", cfg.wrist_cameras)}
{_arm_xml("right", cfg.wrist_cameras)}
{chr(10).join(_slot_xml(s, park[s]) for s in range(cfg.num_slots))}
</worldbody>
<equality>
  <joint name="left/finger_mimic" joint1="left/finger_b" joint2="left/finger_a" polycoef="0 1 0 0 0"/>
  <joint name="right/finger_mimic" joint1="right/finger_b" joint2="right/finger_a" polycoef="0 1 0 0 0"/>
</equality>
<actuator>
{_actuator_xml("left")}
{_actuator_xml("right")}
</actuator>
{_contact_budget_xml(cfg)}
</mujoco>
"""


def _contact_budget_xml(cfg: SimConfig) -> str:
    """MJX's custom numerics for `sim.max_contact_points` / `sim.max_geom_pairs` (0: left out = no limit)."""
    nums = [f'  <numeric name="{name}" data="{n}"/>' for name, n in
            (("max_contact_points", cfg.max_contact_points), ("max_geom_pairs", cfg.max_geom_pairs)) if n > 0]
    return "<custom>\n" + "\n".join(nums) + "\n</custom>" if nums else ""


def _load_override(path: str) -> str:
    if not os.path.isfile(path):
        raise ConfigError(f"sim.mjcf_override: expected a readable MJCF file, got {path!r} (no such file)")
    with open(path, encoding="utf-8") as f:
        return f.read()


def _compile(xml: str, source: str) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:  # MuJoCo's parser/compiler errors
        raise ConfigError(f"{source}: expected an MJCF document MuJoCo can compile, got an error: {e}") from None


def _id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str, source: str) -> int:
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        raise SimError(f"{source}: expected a {obj.name[6:].lower()} named {name!r}, found none")
    return i


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """The compiled world (host-side, never traced; hashable by identity so it can be a static arg).

    Index arrays refer to the MuJoCo model (`model`); field meanings are listed beside each field.
    """
    cfg: SimConfig
    mjcf: str
    model: mujoco.MjModel
    arm_qpos_adr: np.ndarray      # [2,6] int
    arm_dof_adr: np.ndarray       # [2,6] int
    gripper_qpos_adr: np.ndarray  # [2,2] int (finger_a, finger_b)
    gripper_dof_adr: np.ndarray   # [2,2] int
    ctrl_low: np.ndarray          # [14]
    ctrl_high: np.ndarray         # [14]
    home_qpos14: np.ndarray       # [14] ALOHA-order home pose (gripper normalised)
    ee_site: np.ndarray           # [2] site ids
    arm_geoms: tuple              # (left ids, right ids) collision geoms incl. palm and fingers
    slot_body: np.ndarray         # [S]
    slot_qpos_adr: np.ndarray     # [S] start of the 7 free-joint qpos
    slot_dof_adr: np.ndarray      # [S] start of the 6 free-joint dofs
    slot_geom: np.ndarray         # [S]
    slot_kind: tuple              # [S] objects.KINDS entry per slot
    park_pos: np.ndarray          # [S,3]
    receptacles: dict
    head_cam: int
    wrist_cams: tuple
    table_height: float
    dt: float
    substeps: int
    finger_travel: float = FINGER_TRAVEL

    @property
    def num_slots(self) -> int:
        return len(self.slot_body)

    def slot_classes(self, slot: int) -> np.ndarray:
        """Class ids slot `slot` can host (those of its geom kind, filtered by cfg.object_classes)."""
        ids = objects.class_ids_of_kind(self.slot_kind[slot])
        if self.cfg.object_classes:
            allowed = {objects.class_id(n) for n in self.cfg.object_classes}
            ids = np.array([i for i in ids if i in allowed], np.int32)
        return ids

    def slot_for_class(self, class_id: int) -> np.ndarray:
        """Slots whose kind can host `class_id`."""
        kind = objects.CLASSES[class_id].kind
        return np.array([s for s, k in enumerate(self.slot_kind) if k == kind], np.int32)

    def home_qpos(self) -> np.ndarray:
        """[nq] full qpos at home: arms at home_qpos14, every slot parked upright."""
        q = self.model.qpos0.copy()
        for a in range(2):
            q[self.arm_qpos_adr[a]] = self.home_qpos14[7 * a:7 * a + 6]
            q[self.gripper_qpos_adr[a]] = self.home_qpos14[7 * a + 6] * FINGER_TRAVEL
        for s in range(self.num_slots):
            q[self.slot_qpos_adr[s]:self.slot_qpos_adr[s] + 7] = [*self.park_pos[s], 1, 0, 0, 0]
        return q

    def mjx_model(self, impl: Optional[str] = None):
        """The MJX model (cached per impl; default cfg.impl). impl 'warp' needs warp-lang."""
        return _mjx_model(self, impl or self.cfg.impl)

    def mjx_layout_model(self) -> mujoco.MjModel:
        """The C model with the MJX model's Jacobian layout (`sim.mjx_jacobian`): what mjx.make_data /
        put_data must see for their Data to match mjx.step's (a dense qM is [nv, nv], a sparse one [nM])."""
        return _mjx_layout_model(self)


@functools.lru_cache(maxsize=8)
def _mjx_layout_model(scene: Scene) -> mujoco.MjModel:
    jac = {"auto": mujoco.mjtJacobian.mjJAC_AUTO, "dense": mujoco.mjtJacobian.mjJAC_DENSE,
           "sparse": mujoco.mjtJacobian.mjJAC_SPARSE}[scene.cfg.mjx_jacobian]
    if scene.model.opt.jacobian == jac:
        return scene.model
    model = copy.copy(scene.model)     # a copy: the C model (mujoco.rollout, the CPU path) keeps the MJCF's
    model.opt.jacobian = jac
    return model


@functools.lru_cache(maxsize=8)
def _mjx_model(scene: Scene, impl: str):
    from mujoco import mjx
    return mjx.put_model(_mjx_layout_model(scene), impl=impl)


def build_scene(cfg: SimConfig) -> Scene:
    """Compile the world for `cfg` (or `cfg.mjcf_override`) and collect the indices of the contract."""
    from arms_jax.plumbing.sections import check_section
    check_section(cfg, "sim")
    if cfg.mjcf_override:
        xml, source = _load_override(cfg.mjcf_override), f"sim.mjcf_override ({cfg.mjcf_override})"
    else:
        xml, source = generate_mjcf(cfg), "generated scene"
    model = _compile(xml, source)
    J, B, G, S, C, A = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM,
                        mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_CAMERA, mujoco.mjtObj.mjOBJ_ACTUATOR)
    jid = lambda n: _id(model, J, n, source)  # noqa: E731
    arm_j = np.array([[jid(f"{a}/{j}") for j in JOINTS] for a in ARMS])
    fin_j = np.array([[jid(f"{a}/finger_a"), jid(f"{a}/finger_b")] for a in ARMS])
    act_names = [f"{a}/{n}" for a in ARMS for n in (*JOINTS, "gripper")]
    act = np.array([_id(model, A, n, source) for n in act_names])
    if model.nu != 14 or not np.array_equal(act, np.arange(14)):
        raise SimError(f"{source}: expected 14 actuators in ALOHA order {act_names}, got nu={model.nu}")
    n_slots = sum(1 for b in range(model.nbody) if model.body(b).name.startswith("slot"))
    slot_body = np.array([_id(model, B, f"slot{s}", source) for s in range(n_slots)], np.int32)
    slot_geom = np.array([_id(model, G, f"slot{s}_geom", source) for s in range(n_slots)], np.int32)
    slot_j = np.array([model.body_jntadr[b] for b in slot_body], np.int32)
    arm_geoms = []
    for a in ARMS:
        root = _id(model, B, f"{a}/base_link", source)
        bodies = [b for b in range(model.nbody) if _is_below(model, b, root)]
        arm_geoms.append(np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies
                                   and (model.geom_contype[g] | model.geom_conaffinity[g])], np.int32))
    receptacles = {}
    for name, (cx, cy, hx, hy, hz, _) in _RECEPTACLES.items():
        _id(model, G, f"{name}/wall0", source)
        receptacles[name] = Receptacle(np.array([cx, cy, hz]), np.array([hx, hy, hz]), 2 * hz + 0.06)
    home = np.array([*HOME_JOINTS, 1.0, *HOME_JOINTS, 1.0])
    wrist = tuple(mujoco.mj_name2id(model, C, f"{a}/wrist_cam") for a in ARMS)
    substeps = int(round(cfg.ctrl_dt / model.opt.timestep))
    return Scene(
        cfg=cfg, mjcf=xml, model=model,
        arm_qpos_adr=model.jnt_qposadr[arm_j], arm_dof_adr=model.jnt_dofadr[arm_j],
        gripper_qpos_adr=model.jnt_qposadr[fin_j], gripper_dof_adr=model.jnt_dofadr[fin_j],
        ctrl_low=model.actuator_ctrlrange[:, 0].copy(), ctrl_high=model.actuator_ctrlrange[:, 1].copy(),
        home_qpos14=home,
        ee_site=np.array([_id(model, S, f"{a}/ee", source) for a in ARMS]),
        arm_geoms=tuple(arm_geoms),
        slot_body=slot_body, slot_qpos_adr=model.jnt_qposadr[slot_j], slot_dof_adr=model.jnt_dofadr[slot_j],
        slot_geom=slot_geom, slot_kind=tuple(objects.KINDS[s % len(objects.KINDS)] for s in range(n_slots)),
        park_pos=park_positions(n_slots), receptacles=receptacles,
        head_cam=_id(model, C, "head_cam", source), wrist_cams=wrist,
        table_height=0.0, dt=cfg.ctrl_dt, substeps=substeps,
    )


def _is_below(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = model.body_parentid[body]
    return False


def slot_model(scene: Scene, mjx_model, slot_class):
    """The MJX model of one env whose slots host classes `slot_class` [S] int (traceable, vmap over envs).

    Replaces geom_size / geom_rgba / geom_rbound of the slot geoms and body_mass /
    body_inertia of the slot bodies with the class values. Hull slots keep the
    compiled cup mesh (only colour and mass vary). A class of the wrong kind for
    its slot is not checked here (see `env.place_object`).
    """
    import jax.numpy as jnp
    tab = {k: jnp.asarray(v) for k, v in _class_table_np(scene.cfg.cup_sides).items()}
    g, b = jnp.asarray(scene.slot_geom), jnp.asarray(scene.slot_body)
    is_hull = jnp.asarray(np.array([k == "hull" for k in scene.slot_kind]))
    size = jnp.where(is_hull[:, None], mjx_model.geom_size[g], tab["size"][slot_class])
    rbound = jnp.where(is_hull, mjx_model.geom_rbound[g], tab["rbound"][slot_class])
    return mjx_model.replace(
        geom_size=mjx_model.geom_size.at[g].set(size),
        geom_rbound=mjx_model.geom_rbound.at[g].set(rbound),
        geom_rgba=mjx_model.geom_rgba.at[g].set(tab["rgba"][slot_class]),
        body_mass=mjx_model.body_mass.at[b].set(tab["mass"][slot_class]),
        body_inertia=mjx_model.body_inertia.at[b].set(tab["inertia"][slot_class]),
    )


@functools.lru_cache(maxsize=None)
def _class_table_np(cup_sides: int) -> dict[str, np.ndarray]:
    t = objects.class_table(cup_sides)
    rb = []
    for c in objects.CLASSES:  # bounding-sphere radius, as MuJoCo computes it per geom type
        r, h, z = c.size
        rb.append({"sphere": r, "capsule": r + h, "box": float(np.linalg.norm(c.size)),
                   "hull": float(np.linalg.norm(objects.cup_vertices(cup_sides), axis=1).max())}[c.kind])
    t["rbound"] = np.array(rb, np.float32)
    return t
