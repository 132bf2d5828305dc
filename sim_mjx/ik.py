"""Kinematics of one 6-DoF arm: forward kinematics from the compiled model, and closed-form IK.

The arm is a ViperX-300-like chain (waist about z; shoulder, elbow and
wrist_angle about a common horizontal axis; forearm_roll and wrist_rotate about
the link axis). With forearm_roll held at 0 the shoulder, elbow and wrist_angle
move the gripper in the vertical plane the waist selects, so a gripper pose
"point at p, pitched phi below the horizontal, fingers closing along s" has a
closed-form solution: waist from atan2, shoulder/elbow from the two-link law
of cosines, wrist_angle from the pitch sum, wrist_rotate from s.

`ArmGeometry` holds the numbers read from the MuJoCo model (nothing is
hard-coded), so the IK follows the scene if link lengths change; `arm_geometry`
checks the structural assumptions and raises SimError naming what differs.
`fk` is a general chain product (body offsets, quats, joint axes), independent
of the closed form; tests compare both against MuJoCo C.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from arms_jax.plumbing.errors import SimError

CHAIN = ("shoulder_link", "upper_arm_link", "upper_forearm_link", "lower_forearm_link", "wrist_link",
         "gripper_link")
_EXPECT_AXIS = ((0, 0, 1), (0, 1, 0), (0, 1, 0), (1, 0, 0), (0, 1, 0), (1, 0, 0))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ArmGeometry:
    """Constants of one arm (arrays, so the two arms stack on a leading axis for vmap).

    base_pos [3], base_rot [3,3]: arm base frame in the world (x forward, z up).
    body_pos [6,3], body_rot [6,3,3], axis [6,3]: each chain body's offset/rotation in its parent, joint axis.
    site_pos [3], site_rot [3,3]: the pinch site in the gripper link.
    shoulder_z: shoulder joint height in the base frame; upper [2]: elbow offset (x, z) from the shoulder;
    forearm: elbow -> wrist_angle length; wrist: wrist_angle -> pinch site length.
    q_lo, q_hi [6]: joint ranges.
    """
    base_pos: jax.Array
    base_rot: jax.Array
    body_pos: jax.Array
    body_rot: jax.Array
    axis: jax.Array
    site_pos: jax.Array
    site_rot: jax.Array
    shoulder_z: jax.Array
    upper: jax.Array
    forearm: jax.Array
    wrist: jax.Array
    q_lo: jax.Array
    q_hi: jax.Array


def _quat_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3)


def arm_geometry(model: mujoco.MjModel, side: str) -> ArmGeometry:
    """Read arm `side` ("left"/"right") from `model`; SimError if the chain is not the expected shape."""
    def bid(name):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{side}/{name}")
        if i < 0:
            raise SimError(f"arm IK: expected a body named '{side}/{name}', found none")
        return i

    base = bid("base_link")
    if model.body_parentid[base] != 0:
        raise SimError(f"arm IK: expected '{side}/base_link' to be a child of the world")
    bodies = [bid(n) for n in CHAIN]
    pos = np.array([model.body_pos[b] for b in bodies])
    rot = np.array([_quat_mat(model.body_quat[b]) for b in bodies])
    axis = []
    for k, b in enumerate(bodies):
        j = model.body_jntadr[b]
        if model.body_jntnum[b] != 1 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise SimError(f"arm IK: expected one hinge in '{side}/{CHAIN[k]}'")
        if not np.allclose(model.jnt_pos[j], 0, atol=1e-9):
            raise SimError(f"arm IK: expected joint of '{side}/{CHAIN[k]}' at its body origin")
        axis.append(model.jnt_axis[j])
    axis = np.array(axis)
    planar = np.allclose(pos[:, 1], 0, atol=1e-9) and np.allclose(pos[:2, 0], 0, atol=1e-9) \
        and np.allclose(pos[3:, 2], 0, atol=1e-9)
    if not (planar and np.allclose(rot, np.eye(3), atol=1e-9) and np.allclose(axis, _EXPECT_AXIS, atol=1e-9)):
        raise SimError(f"arm IK: expected a ViperX-like planar chain for arm '{side}' (axes {_EXPECT_AXIS}, "
                       "no lateral offsets, identity body quats)")
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{side}/ee")
    if site < 0 or model.site_bodyid[site] != bodies[-1]:
        raise SimError(f"arm IK: expected site '{side}/ee' on '{side}/gripper_link'")
    site_pos = model.site_pos[site]
    if not np.allclose(site_pos[1:], 0, atol=1e-9):
        raise SimError(f"arm IK: expected site '{side}/ee' on the gripper axis, got offset {site_pos}")
    jnt = [model.body_jntadr[b] for b in bodies]
    f = lambda x: np.asarray(x, np.float32)  # host constants: safe to cache across traces  # noqa: E731
    return ArmGeometry(
        base_pos=f(model.body_pos[base]), base_rot=f(_quat_mat(model.body_quat[base])),
        body_pos=f(pos), body_rot=f(rot), axis=f(axis),
        site_pos=f(site_pos), site_rot=f(_quat_mat(model.site_quat[site])),
        shoulder_z=f(pos[0, 2] + pos[1, 2]), upper=f(pos[2, [0, 2]]),
        forearm=f(pos[3, 0] + pos[4, 0]), wrist=f(pos[5, 0] + site_pos[0]),
        q_lo=f(model.jnt_range[jnt, 0]), q_hi=f(model.jnt_range[jnt, 1]),
    )


def stack(geoms) -> ArmGeometry:
    """Stack per-arm geometries on a leading axis (for vmap over arms)."""
    return jax.tree_util.tree_map(lambda *x: np.stack(x), *geoms)  # host arrays: safe to cache across traces


def _axis_rot(axis, angle):
    """Rodrigues rotation matrix [3,3] about unit `axis` [3]."""
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def fk(g: ArmGeometry, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World pose of the pinch site for joints q [6]: (pos [3], rot [3,3]; columns = site x, y, z axes)."""
    p, r = g.base_pos, g.base_rot
    for k in range(6):
        p = p + r @ g.body_pos[k]
        r = r @ g.body_rot[k] @ _axis_rot(g.axis[k], q[k])
    return p + r @ g.site_pos, r @ g.site_rot


def solve(g: ArmGeometry, pos: jax.Array, pitch: jax.Array, spread: jax.Array, margin: float = 0.01):
    """Joints placing the pinch site at `pos` [3] (world), gripper pitched `pitch` rad below horizontal
    (pi/2 = pointing straight down), fingers closing as close as possible to world direction `spread` [3].

    Returns (q [6], ok bool): ok is False when the wrist is out of reach (within `margin` m of full
    extension) or a joint would leave its range; q is then clipped to the ranges and not exact.
    """
    pb = g.base_rot.T @ (pos - g.base_pos)                      # target in the arm base frame
    waist = jnp.arctan2(pb[1], pb[0])
    r, z = jnp.hypot(pb[0], pb[1]), pb[2]
    # wrist_angle joint centre in the (r, z) plane of the arm
    wr, wz = r - g.wrist * jnp.cos(pitch), z + g.wrist * jnp.sin(pitch)
    vr, vz = wr, wz - g.shoulder_z
    la, lb = jnp.hypot(g.upper[0], g.upper[1]), g.forearm
    d = jnp.hypot(vr, vz)
    cos_d = jnp.clip((d ** 2 - la ** 2 - lb ** 2) / (2 * la * lb), -1.0, 1.0)
    delta = -jnp.arccos(cos_d)                                  # elbow up: forearm turned down from upper arm
    sin_d = -jnp.sqrt(jnp.maximum(1.0 - cos_d ** 2, 0.0))       # sin(delta), delta in [-pi, 0]
    ang1 = jnp.arctan2(vz, vr) - jnp.arctan2(lb * sin_d, la + lb * cos_d)
    alpha = jnp.arctan2(g.upper[1], g.upper[0])                 # upper-arm direction at shoulder = 0
    # a positive rotation about the +y axis pitches the link's x axis down (counter-clockwise angle -theta)
    shoulder = alpha - ang1
    elbow = -delta - alpha
    wrist_angle = pitch - shoulder - elbow
    q0 = jnp.stack([waist, shoulder, elbow, 0.0 * waist, wrist_angle, 0.0 * waist])
    # With forearm_roll = wrist_rotate = 0 the gripper's rotation is the waist's turn times one turn
    # by shoulder + elbow + wrist_angle = pitch about the common horizontal axis (arm_geometry
    # checks the chain has that shape): fk(g, q0)'s rotation without the chain product. The spread
    # side is pitch-independent, so solve_steepest's vmap over pitches computes it once.
    u = (spread @ g.base_rot) @ _axis_rot(g.axis[0], waist)     # spread in the waist-turned frame [3]
    yz = _axis_rot(g.axis[1], pitch) @ g.site_rot[:, 1:]        # site y, z axes in that frame [3,2]
    # wrist_rotate turns the finger axis (site y) about the gripper axis (site x): y cos + z sin;
    # the two fingers are symmetric, so the angle is folded into (-pi/2, pi/2]
    a, b = u @ yz[:, 1], u @ yz[:, 0]
    rot6 = jnp.arctan2(jnp.where(b < 0, -a, a), jnp.abs(b))
    q = q0.at[5].set(rot6)
    in_reach = d < la + lb - margin
    in_range = jnp.all((q >= g.q_lo) & (q <= g.q_hi))
    return jnp.clip(q, g.q_lo, g.q_hi), in_reach & in_range


def solve_steepest(g: ArmGeometry, pos: jax.Array, spread: jax.Array, pitches: jax.Array):
    """`solve` at the steepest feasible pitch among `pitches` [P] (ordered steepest first).

    Returns (q [6], pitch [], ok bool); when none is feasible, the last (flattest) candidate.
    """
    qs, oks = jax.vmap(lambda p: solve(g, pos, p, spread))(pitches)
    k = jnp.where(jnp.any(oks), jnp.argmax(oks), pitches.shape[0] - 1)
    return qs[k], pitches[k], jnp.any(oks)
