"""Arm-arm contact queries: signed distance between every left-arm and right-arm collision geom.

Supervision for the embodied-state head's collision flag ("are the arms on a
colliding path given current and intended motion"). Pure JAX, vmappable.

Geometry, per pair of collision geoms (spheres and capsules are treated as
segments with a radius, boxes as boxes), closed forms with no iteration:
  * segment-segment: clamped closest points, minus both radii;
  * segment-box and box-box, separated: the nearest features of a segment and a
    box (or of two boxes) are a segment endpoint or box corner against the other
    shape (the box SDF there) or two edges (segment-segment over every edge
    pair), so the minimum over those is the exact distance;
  * overlapping (no separating axis among the face normals and the edge-edge
    cross products: 6 axes for segment-box, 15 for box-box): minus the least
    overlap over those axes, which is the exact penetration depth of convex
    polytopes (the faces of their Minkowski difference have these normals).
A capsule's value is the segment's minus its radius. Exact to float32 at any
depth; MuJoCo's mj_geomDistance agrees for separated pairs, sphere/capsule pairs
and box-box overlaps, while its capsule-box collider reports a shallower depth
for deep overlaps (tests/test_contacts.py checks all of this, the depths also
against a brute-force maximum over sampled directions).

`plan_distance` runs forward kinematics (`mjx.kinematics`) of intended joint
targets over the look-ahead horizon and labels a collision when the minimum
distance over that horizon drops below `SimConfig.contact_margin`;
`solo_plan_distance` adds, from the same kinematics, each arm's motion alone
against the other arm's current pose (whose motion causes a collision).
"""
from __future__ import annotations

import dataclasses
import threading
from typing import Any, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from arms_jax.plumbing.errors import ConfigError, SimError
from sim_mjx import precision

_G = mujoco.mjtGeom
_SEGMENT = (int(_G.mjGEOM_SPHERE), int(_G.mjGEOM_CAPSULE))
_BOX = int(_G.mjGEOM_BOX)

# 12 box edges as (start, end) sign patterns on the half extents, and the 8 corners
_EDGE_SIGNS = np.array([[[-1 if k == a else sa * (1 if k == b else 0) + sb * (1 if k == c else 0)
                          for k in range(3)],
                         [1 if k == a else sa * (1 if k == b else 0) + sb * (1 if k == c else 0)
                          for k in range(3)]]
                        for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1))
                        for sa in (-1, 1) for sb in (-1, 1)], np.float32)  # [12,2,3]
_CORNER_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32)  # [8,3]


# ----------------------------------------------------------------------------- primitives


def segment_segment_distance(p1, q1, p2, q2):
    """Distance between segments [p1,q1] and [p2,q2] (points [...,3]) -> [...]. Closed form."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = jnp.sum(d1 * d1, -1)
    e = jnp.sum(d2 * d2, -1)
    f = jnp.sum(d2 * r, -1)
    c = jnp.sum(d1 * r, -1)
    b = jnp.sum(d1 * d2, -1)
    eps = 1e-12
    denom = a * e - b * b
    # s on the first segment; degenerate (point) segments handled by the guards
    s = jnp.where(denom > eps * jnp.maximum(a * e, eps), jnp.clip((b * f - c * e) / jnp.maximum(denom, eps), 0, 1), 0.0)
    t = jnp.where(e > eps, (b * s + f) / jnp.maximum(e, eps), 0.0)
    # clamp t, then recompute s for the clamped t
    t_c = jnp.clip(t, 0.0, 1.0)
    s = jnp.where(a > eps, jnp.clip((b * t_c - c) / jnp.maximum(a, eps), 0.0, 1.0), 0.0)
    t = t_c
    diff = (p1 + s[..., None] * d1) - (p2 + t[..., None] * d2)
    return jnp.sqrt(jnp.sum(diff * diff, -1))


def box_sdf(p, half):
    """Signed distance of local points p[...,3] to the box |x_i| <= half_i (negative inside)."""
    q = jnp.abs(p) - half
    outside = jnp.sqrt(jnp.sum(jnp.maximum(q, 0.0) ** 2, -1))
    return outside + jnp.minimum(jnp.max(q, -1), 0.0)


def _to_local(p, pos, mat):
    """Points p [...,K,3] in the frame of a box (pos [...,3], mat [...,3,3])."""
    return jnp.einsum("...ji,...kj->...ki", mat, p - pos[..., None, :])


def segment_box_distance(a, b, box_pos, box_mat, half):
    """Signed distance from segment [a,b] (world [...,3]) to a box (pos [...,3], mat [...,3,3], half [...,3]).

    Separated: exact, as the nearest point pair has a segment endpoint (the box SDF there) or a
    box edge (closed-form segment distance to the 12 edges). Overlapping: minus the penetration
    depth, the least overlap over the 6 separating axes (the box's face normals and the segment
    direction crossed with each box axis: the face normals of their Minkowski difference).
    A zero-length segment (a sphere's centre) reduces to the box SDF at that point.
    """
    ends = _to_local(jnp.stack([a, b], -2), box_pos, box_mat)              # [...,2,3] box frame
    la, lb = ends[..., 0, :], ends[..., 1, :]
    edges = _edges_local(half)                                             # [...,12,2,3] box frame
    d_edge = segment_segment_distance(la[..., None, :], lb[..., None, :], edges[..., 0, :], edges[..., 1, :])
    separated = jnp.minimum(jnp.min(box_sdf(ends, half[..., None, :]), -1), jnp.min(d_edge, -1))
    d = lb - la
    eye = jnp.broadcast_to(jnp.eye(3, dtype=d.dtype), d.shape[:-1] + (3, 3))
    axes = jnp.concatenate([eye, jnp.cross(d[..., None, :], eye)], -2)     # [...,6,3]
    norm = jnp.linalg.norm(axes, axis=-1)
    valid = norm > 1e-3 * jnp.maximum(jnp.linalg.norm(d, axis=-1), 1e-9)[..., None]   # d along an axis
    n = axes / jnp.maximum(norm, 1e-12)[..., None]
    mid = 0.5 * (la + lb)
    sep = (jnp.abs(jnp.sum(n * mid[..., None, :], -1)) - 0.5 * jnp.abs(jnp.sum(n * d[..., None, :], -1))
           - jnp.sum(half[..., None, :] * jnp.abs(n), -1))
    gap = jnp.max(jnp.where(valid, sep, -jnp.inf), -1)
    return jnp.where(gap > 0, separated, gap)


def _edges_local(half):
    """Endpoints [...,12,2,3] of the 12 edges of boxes of half extents [...,3], in the box frame."""
    return jnp.asarray(_EDGE_SIGNS) * half[..., None, None, :]


def box_edges(pos, mat, half):
    """World endpoints [...,12,2,3] of the 12 edges of boxes (pos [...,3], mat [...,3,3], half [...,3])."""
    return pos[..., None, None, :] + jnp.einsum("...ij,...ekj->...eki", mat, _edges_local(half))


def box_corners(pos, mat, half):
    """World positions [...,8,3] of the 8 corners of boxes (pos [...,3], mat [...,3,3], half [...,3])."""
    return pos[..., None, :] + jnp.einsum("...ij,...kj->...ki", mat, jnp.asarray(_CORNER_SIGNS) * half[..., None, :])


def box_box_distance(pos1, mat1, half1, pos2, mat2, half2):
    """Signed distance between two boxes [...] (pos [...,3], mat [...,3,3], half extents [...,3]).

    Separated (some separating axis among the 15 of the SAT): exact, as the nearest features of
    two boxes are a corner and the other box (its SDF at the 8 corners, both ways) or two edges
    (closed-form segment distance over the 12 x 12 edge pairs). Overlapping: minus the
    penetration depth, the least overlap over the 15 axes (face normals of either box and the
    edge-edge cross products), which is exact for convex polytopes.
    """
    d_corner = jnp.minimum(
        jnp.min(box_sdf(_to_local(box_corners(pos1, mat1, half1), pos2, mat2), half2[..., None, :]), -1),
        jnp.min(box_sdf(_to_local(box_corners(pos2, mat2, half2), pos1, mat1), half1[..., None, :]), -1))
    e1, e2 = box_edges(pos1, mat1, half1), box_edges(pos2, mat2, half2)
    d_edge = segment_segment_distance(e1[..., :, None, 0, :], e1[..., :, None, 1, :],
                                      e2[..., None, :, 0, :], e2[..., None, :, 1, :])
    separated = jnp.minimum(d_corner, jnp.min(d_edge, (-2, -1)))
    # SAT: box axes are the columns of mat; separation along a unit axis n is |n.(p2-p1)| - r1 - r2
    a1, a2 = jnp.swapaxes(mat1, -1, -2), jnp.swapaxes(mat2, -1, -2)             # [...,3,3] rows = axes
    cross = jnp.cross(a1[..., :, None, :], a2[..., None, :, :]).reshape(a1.shape[:-2] + (9, 3))
    axes = jnp.concatenate([a1, a2, cross], -2)                                  # [...,15,3]
    norm = jnp.linalg.norm(axes, axis=-1)
    valid = norm > 1e-3                     # near-parallel edges: the face axes already cover them
    n = axes / jnp.maximum(norm, 1e-3)[..., None]
    radius = lambda a, half: jnp.sum(half[..., None, :] * jnp.abs(  # noqa: E731
        jnp.einsum("...ak,...jk->...aj", n, a)), -1)
    sep = jnp.abs(jnp.einsum("...ak,...k->...a", n, pos2 - pos1)) - radius(a1, half1) - radius(a2, half2)
    gap = jnp.max(jnp.where(valid, sep, -jnp.inf), -1)
    return jnp.where(gap > 0, separated, gap)


# ----------------------------------------------------------------------------- pair tables


@dataclasses.dataclass(frozen=True)
class PairTable:
    """Static left x right collision-geom pairs of a scene, grouped by shape kind."""
    seg_seg: np.ndarray   # [N,2] geom ids (left, right), both sphere/capsule
    seg_box: np.ndarray   # [N,2] (segment geom, box geom) -- either arm may own either
    box_box: np.ndarray   # [N,2]
    pairs: np.ndarray     # [P,2] all (left, right) pairs in the order of `pair_distances`
    order: np.ndarray     # [P] index into concat(seg_seg, seg_box, box_box) giving `pairs` order


_CACHE: dict[int, tuple[Any, PairTable]] = {}
_LOCK = threading.Lock()


def pair_table(scene: Any) -> PairTable:
    """The (cached) pair table of `scene`; raises SimError for an unsupported arm geom type."""
    with _LOCK:
        hit = _CACHE.get(id(scene))
        if hit is not None and hit[0] is scene:
            return hit[1]
    m = scene.model
    left, right = (np.asarray(g, np.int64) for g in scene.arm_geoms)
    for g in np.concatenate([left, right]):
        if int(m.geom_type[g]) not in (*_SEGMENT, _BOX):
            raise SimError(f"contacts: arm geom {m.geom(int(g)).name or int(g)} has type "
                           f"{mujoco.mjtGeom(m.geom_type[g]).name}; expected a sphere, capsule or box")
    groups: dict[str, list] = {"seg_seg": [], "seg_box": [], "box_box": []}
    where = []
    for gl in left:
        for gr in right:
            bl, br = m.geom_type[gl] == _BOX, m.geom_type[gr] == _BOX
            if not bl and not br:
                key, pair = "seg_seg", (gl, gr)
            elif bl and br:
                key, pair = "box_box", (gl, gr)
            else:
                key, pair = "seg_box", ((gr, gl) if bl else (gl, gr))
            where.append((key, len(groups[key])))
            groups[key].append(pair)
    offset = {"seg_seg": 0, "seg_box": len(groups["seg_seg"]),
              "box_box": len(groups["seg_seg"]) + len(groups["seg_box"])}
    arr = {k: np.array(v, np.int64).reshape(-1, 2) for k, v in groups.items()}
    t = PairTable(seg_seg=arr["seg_seg"], seg_box=arr["seg_box"], box_box=arr["box_box"],
                  pairs=np.array([(gl, gr) for gl in left for gr in right], np.int64).reshape(-1, 2),
                  order=np.array([offset[k] + i for k, i in where], np.int64))
    with _LOCK:
        _CACHE[id(scene)] = (scene, t)
    return t


def _segment(xpos, xmat, size, g):
    """Endpoints and radius of sphere/capsule geoms g[N] (a sphere is a zero-length segment)."""
    half = jnp.where(jnp.asarray(g[1]), size[g[0], 1], 0.0)
    axis = xmat[g[0]][..., :, 2]
    c = xpos[g[0]]
    return c - half[..., None] * axis, c + half[..., None] * axis, size[g[0], 0]


PAIR_KINDS = ("seg_seg", "seg_box", "box_box")


def pair_distances_by_kind(scene: Any, geom_xpos, geom_xmat, geom_size,
                           kinds: tuple[str, ...] = PAIR_KINDS) -> dict[str, jax.Array]:
    """{kind: f32[N_kind]} signed distances of the (left, right) arm geom pairs of each shape kind in
    `kinds` (PAIR_KINDS; empty kinds left out), in `pair_table(scene)`'s per-kind order.

    geom_xpos [ngeom,3], geom_xmat [ngeom,3,3] (mjx Data), geom_size [ngeom,3] (mjx Model).
    """
    tb = pair_table(scene)
    capsule = scene.model.geom_type == _G.mjGEOM_CAPSULE

    def seg(g):
        return _segment(geom_xpos, geom_xmat, geom_size, (g, capsule[g]))
    out = {}
    if "seg_seg" in kinds and len(tb.seg_seg):
        a1, b1, r1 = seg(tb.seg_seg[:, 0])
        a2, b2, r2 = seg(tb.seg_seg[:, 1])
        out["seg_seg"] = segment_segment_distance(a1, b1, a2, b2) - r1 - r2
    if "seg_box" in kinds and len(tb.seg_box):
        a, b, r = seg(tb.seg_box[:, 0])
        bx = tb.seg_box[:, 1]
        out["seg_box"] = segment_box_distance(a, b, geom_xpos[bx], geom_xmat[bx], geom_size[bx]) - r
    if "box_box" in kinds and len(tb.box_box):
        g1, g2 = tb.box_box[:, 0], tb.box_box[:, 1]
        out["box_box"] = box_box_distance(geom_xpos[g1], geom_xmat[g1], geom_size[g1],
                                          geom_xpos[g2], geom_xmat[g2], geom_size[g2])
    return out


def pair_distances(scene: Any, geom_xpos, geom_xmat, geom_size) -> jax.Array:
    """f32[P] signed distance of every (left, right) arm geom pair, in `pair_table(scene).pairs` order.

    geom_xpos [ngeom,3], geom_xmat [ngeom,3,3] (mjx Data), geom_size [ngeom,3] (mjx Model).
    """
    by_kind = pair_distances_by_kind(scene, geom_xpos, geom_xmat, geom_size)
    return jnp.concatenate([by_kind[k] for k in PAIR_KINDS if k in by_kind])[jnp.asarray(pair_table(scene).order)]


# ----------------------------------------------------------------------------- queries


@precision.physics
def arm_distance(scene: Any, mjx_model: Any, data: Any) -> jax.Array:
    """f32[]: min signed distance (m) between the two arms at the current pose of one env.

    `data` must have up-to-date geom poses (after mjx.step / forward / kinematics).
    """
    return jnp.min(pair_distances(scene, data.geom_xpos, data.geom_xmat, mjx_model.geom_size))


def plan_qpos(scene: Any, qpos, plan):
    """qpos [nq] with the arm joints set to an ALOHA-order target [14] (fingers from the gripper entries)."""
    adr = np.asarray(scene.arm_qpos_adr)
    grip = np.asarray(scene.gripper_qpos_adr)
    travel = float(getattr(scene, "finger_travel"))
    q = qpos.at[adr[0]].set(plan[0:6]).at[adr[1]].set(plan[7:13])
    q = q.at[grip[0]].set(plan[6] * travel).at[grip[1]].set(plan[13] * travel)
    return q


def check_plan(plan_shape: tuple, cfg: Any) -> int:
    """The look-ahead horizon for a plan of `plan_shape` ([P,14]); ConfigError when it does not fit."""
    if len(plan_shape) != 2 or plan_shape[1] != 14:
        raise ConfigError(f"plan: expected joint targets of shape [P, 14] in ALOHA order, got {tuple(plan_shape)}")
    h = int(cfg.contact_horizon)
    if h > plan_shape[0]:
        raise ConfigError(f"sim.contact_horizon: expected at most the plan length {plan_shape[0]}, got {h}")
    return h


def _plan_poses(scene: Any, mjx_model: Any, data: Any, plan, h: int):
    """Geom poses (xpos [h,ngeom,3], xmat [h,ngeom,3,3]) with the arm joints at plan[:h] (forward kinematics)."""
    from mujoco import mjx

    def at(target):
        d = mjx.kinematics(mjx_model, data.replace(qpos=plan_qpos(scene, data.qpos, target)))
        return d.geom_xpos, d.geom_xmat
    return jax.vmap(at)(plan[:h])


@precision.physics
def plan_distance(scene: Any, mjx_model: Any, data: Any, plan, cfg: Optional[Any] = None):
    """Arm-arm distance along the intended motion of one env.

    plan: f32[P,14] ALOHA-order joint targets for the next P ticks (P >= cfg.contact_horizon).
    Returns (min_dist f32[H], collide bool[]) with H = cfg.contact_horizon: the min signed
    distance at each intended pose (forward kinematics with the arm joints at the targets),
    and whether the current pose or any of them is closer than cfg.contact_margin.
    cfg defaults to scene.cfg.
    """
    cfg = scene.cfg if cfg is None else cfg
    h = check_plan(tuple(plan.shape), cfg)
    geom_size = mjx_model.geom_size
    xpos, xmat = _plan_poses(scene, mjx_model, data, plan, h)
    min_dist = jax.vmap(lambda x, m: jnp.min(pair_distances(scene, x, m, geom_size)))(xpos, xmat)
    now = arm_distance(scene, mjx_model, data)
    collide = (jnp.minimum(now, jnp.min(min_dist)) < cfg.contact_margin)
    return min_dist, collide


@precision.physics
def solo_plan_distance(scene: Any, mjx_model: Any, data: Any, plan, cfg: Optional[Any] = None):
    """`plan_distance` plus each arm's intended motion alone, against the other arm where it is now.

    plan: f32[P,14] as in `plan_distance`. Returns (min_dist f32[H], collide bool[], solo f32[2,H],
    now f32[]): min_dist and collide exactly as `plan_distance`; solo[a, h] the min signed distance
    with arm a at plan[h] and the other arm at its current pose (data's geom poses); now the
    distance at the current pose. Costs what `plan_distance` costs in kinematics (H poses): an
    arm's geom poses depend on its own joints only (both chains hang from the fixed world), so a
    solo pose takes one arm's geoms from the planned pose and the other's from `data`; only the
    2H pair-distance evaluations are extra.
    """
    cfg = scene.cfg if cfg is None else cfg
    h = check_plan(tuple(plan.shape), cfg)
    geom_size = mjx_model.geom_size
    xpos, xmat = _plan_poses(scene, mjx_model, data, plan, h)
    left = np.zeros(scene.model.ngeom, bool)
    left[np.asarray(scene.arm_geoms[0], np.int64)] = True
    own = np.stack([left, ~left])                                  # [2, ngeom]: arm a's geoms move

    def dist(x, m):
        return jnp.min(pair_distances(scene, x, m, geom_size))

    def solo(mask):
        mx = jnp.where(mask[None, :, None], xpos, data.geom_xpos[None])
        mm = jnp.where(mask[None, :, None, None], xmat, data.geom_xmat[None])
        return jax.vmap(dist)(mx, mm)

    min_dist = jax.vmap(dist)(xpos, xmat)
    solo_dist = jnp.stack([solo(own[0]), solo(own[1])])
    now = arm_distance(scene, mjx_model, data)
    collide = (jnp.minimum(now, jnp.min(min_dist)) < cfg.contact_margin)
    return min_dist, collide, solo_dist, now
