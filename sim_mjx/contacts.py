"""Arm-arm contact queries: signed distance between every left-arm and right-arm collision geom.

Supervision for the embodied-state head's collision flag ("are the arms on a
colliding path given current and intended motion"). Pure JAX, vmappable.

Geometry, per pair of collision geoms (spheres and capsules are treated as
segments with a radius, boxes as boxes), closed forms with no iteration:
  * segment-segment: clamped closest points, minus both radii;
  * segment-box and box-box, separated: the nearest features of a segment and a
    box (or of two boxes) are a segment endpoint or box corner against the other
    shape (the box SDF there) or two edges. Of the edge pairs only one per pair
    of edge directions can be nearest: the facet of the Minkowski difference
    with normal n = u x v is the u-edge of one shape extreme along n against the
    v-edge of the other extreme along -n. So segment-box takes 3 box edges
    (not 12) and box-box 9 edge pairs (not 144), each with its runner-up kept
    (the edge across the coordinate where n is nearly in a face plane and the
    sign is unreliable); the minimum over these is the exact distance;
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
import functools
import operator
import threading
from typing import Any, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from arms_jax.plumbing.errors import ConfigError, SimError
from sim_mjx import precision, vec3

_G = mujoco.mjtGeom
_SEGMENT = (int(_G.mjGEOM_SPHERE), int(_G.mjGEOM_CAPSULE))
_BOX = int(_G.mjGEOM_BOX)

# the 8 corners of a box as sign patterns on its half extents
_CORNER_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32)  # [8,3]


# ----------------------------------------------------------------------------- primitives
# Internally vectors are component tuples (sim_mjx.vec3) so that each query is elementwise and
# fuses; the public functions take and return [...,3] arrays.

_EPS_LEVI = np.zeros((3, 3, 3), np.float32)      # Levi-Civita: (u x v)_c = eps[c,a,b] u_a v_b
for _c, _a, _b in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS_LEVI[_c, _a, _b], _EPS_LEVI[_c, _b, _a] = 1.0, -1.0
_EYE = np.eye(3, dtype=np.float32)
_CAND = np.array([0.0, 1.0], np.float32)          # candidate 0: the extreme edge; 1: its runner-up


def _sum(xs):
    """Sum of an iterable of arrays without Python's leading 0 + (one op fewer per sum)."""
    return functools.reduce(operator.add, xs)


def _sign(x):
    return jnp.where(x >= 0, 1.0, -1.0)


def _seg_seg(p1, q1, p2, q2):
    """Distance between segments [p1,q1] and [p2,q2] (component tuples) -> [...]."""
    d1, d2, r = vec3.sub(q1, p1), vec3.sub(q2, p2), vec3.sub(p1, p2)
    a, e, b = vec3.dot(d1, d1), vec3.dot(d2, d2), vec3.dot(d1, d2)
    f, c = vec3.dot(d2, r), vec3.dot(d1, r)
    eps = 1e-12
    denom = a * e - b * b
    # s on the first segment; degenerate (point) segments handled by the guards
    s = jnp.where(denom > eps * jnp.maximum(a * e, eps), jnp.clip((b * f - c * e) / jnp.maximum(denom, eps), 0, 1), 0.0)
    t = jnp.clip(jnp.where(e > eps, (b * s + f) / jnp.maximum(e, eps), 0.0), 0.0, 1.0)
    s = jnp.where(a > eps, jnp.clip((b * t - c) / jnp.maximum(a, eps), 0.0, 1.0), 0.0)  # for the clamped t
    return vec3.norm(vec3.sub(vec3.add(p1, vec3.scale(d1, s)), vec3.add(p2, vec3.scale(d2, t))))


def _box_sdf(p, half):
    """Signed distance of local points p (tuple) to the box |x_i| <= half_i (negative inside)."""
    q = tuple(jnp.abs(pc) - hc for pc, hc in zip(p, half))
    outside = vec3.norm(vec3.lift(q, lambda c: jnp.maximum(c, 0.0)))
    return outside + jnp.minimum(jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), 0.0)


def segment_segment_distance(p1, q1, p2, q2):
    """Distance between segments [p1,q1] and [p2,q2] (points [...,3]) -> [...]. Closed form."""
    return _seg_seg(*(vec3.split(x) for x in (p1, q1, p2, q2)))


def box_sdf(p, half):
    """Signed distance of local points p[...,3] to the box |x_i| <= half_i (negative inside)."""
    return _box_sdf(vec3.split(p), vec3.split(half))


def _extreme_edge(n, axis, half):
    """Start and end (component tuples, [..., 2]: candidate) of the box edge along the axis whose
    one-hot is `axis` (tuple of 0/1 arrays) that is extreme along n (tuple, box frame): its other
    two coordinates are sign(n) * half. Candidate 1 is the same edge with the other coordinate of
    smaller |n| flipped: when n lies (nearly) in a face plane that sign is a tie and either edge of
    the face may be the nearest; at most one coordinate can tie, so the two include the right one.
    """
    m = tuple(jnp.where(ax > 0, jnp.inf, jnp.abs(nc)) for ax, nc in zip(axis, n))
    f0 = (m[0] <= m[1]) & (m[0] <= m[2])                                    # argmin, one-hot
    f1 = ~f0 & (m[1] <= m[2])
    flip = (f0, f1, ~f0 & ~f1)
    s = tuple((_sign(nc) * (1.0 - ax) * hc)[..., None] * (1.0 - 2.0 * fl[..., None] * _CAND)
              for nc, ax, hc, fl in zip(n, axis, half, flip))
    along = tuple((ax * hc)[..., None] for ax, hc in zip(axis, half))
    return vec3.sub(s, along), vec3.add(s, along)


def segment_box_distance(a, b, box_pos, box_mat, half):
    """Signed distance from segment [a,b] (world [...,3]) to a box (pos [...,3], mat [...,3,3], half [...,3]).

    Separated: exact, as the nearest point pair has a segment endpoint (the box SDF there) or a
    box edge; of the edges along box axis i only the one extreme toward the segment along
    n_i = d x e_i can be nearest (`_extreme_edge`: 3 axes x 2 candidates, not all 12 edges).
    Overlapping: minus the penetration depth, the least overlap over the 6 separating axes (the
    box's face normals and the n_i: the face normals of their Minkowski difference).
    A zero-length segment (a sphere's centre) reduces to the box SDF at that point.
    """
    rot, pos, h = vec3.split_mat(box_mat), vec3.split(box_pos), vec3.split(half)
    la, lb = (vec3.unrotate(rot, vec3.sub(vec3.split(x), pos)) for x in (a, b))   # box frame
    d, mid = vec3.sub(lb, la), vec3.scale(vec3.add(la, lb), 0.5)
    # n_i = d x e_i, with the axis i as a trailing array axis: n_c[..., i] = eps[c,a,i] d_a
    n = tuple(_sum(_EPS_LEVI[c, k, :] * d[k][..., None] for k in range(3) if k != c) for c in range(3))
    mid_i = vec3.lift(mid, lambda x: x[..., None])                        # broadcast over the axis i
    toward_box = _sign(-vec3.dot(n, mid_i))
    start, end = _extreme_edge(vec3.scale(n, -toward_box), tuple(_EYE[:, k] for k in range(3)),
                               vec3.lift(h, lambda x: x[..., None]))
    ends = vec3.lift(la, lambda x: x[..., None, None]), vec3.lift(lb, lambda x: x[..., None, None])
    d_edge = vec3.min_last(_seg_seg(*ends, start, end), 2)
    separated = jnp.minimum(jnp.minimum(_box_sdf(la, h), _box_sdf(lb, h)), d_edge)
    # separating axes: the faces, and the n_i (n_i . d = 0, so the segment adds no extent along them)
    face = [jnp.abs(mid[k]) - 0.5 * jnp.abs(d[k]) - h[k] for k in range(3)]
    norm = vec3.norm(n)
    valid = norm > 1e-3 * jnp.maximum(vec3.norm(d), 1e-9)[..., None]      # d along an axis
    sep = (jnp.abs(vec3.dot(n, mid_i))
           - _sum(h[k][..., None] * jnp.abs(n[k]) for k in range(3))) / jnp.maximum(norm, 1e-12)
    gap = functools.reduce(jnp.maximum, face + [vec3.max_last(jnp.where(valid, sep, -jnp.inf))])
    return jnp.where(gap > 0, separated, gap)


def box_box_distance(pos1, mat1, half1, pos2, mat2, half2):
    """Signed distance between two boxes [...] (pos [...,3], mat [...,3,3], half extents [...,3]).

    Computed in box 1's frame. Separated (some separating axis among the 15 of the SAT): exact,
    as the nearest features of two boxes are a corner and the other box (its SDF at the 8
    corners, both ways) or two edges; for edges along axes e_i of box 1 and b_j of box 2 only box
    1's e_i-edge extreme along n = e_i x b_j (n pointing to box 2) against box 2's b_j-edge
    extreme along -n can be nearest (`_extreme_edge`: 9 direction pairs x 2 x 2 candidates
    instead of all 12 x 12 edge pairs; parallel e_i, b_j give n = 0 and are covered by the
    corners). Overlapping: minus the penetration depth, the least overlap over the 15 axes (face
    normals of either box and the edge-edge cross products), exact for convex polytopes.
    """
    r1 = vec3.split_mat(mat1)
    h1, h2 = vec3.split(half1), vec3.split(half2)
    t = vec3.unrotate(r1, vec3.sub(vec3.split(pos2), vec3.split(pos1)))   # box 2's centre in frame 1
    # bj[k][..., j] = e_k . b_j (box 2's axes in frame 1, as arrays over j: no stack), rel[k][j] the same
    bj = tuple(_sum(mat1[..., c, k, None] * mat2[..., c, :] for c in range(3)) for k in range(3))
    rel = tuple(vec3.split(row) for row in bj)
    b = tuple(tuple(rel[k][j] for k in range(3)) for j in range(3))        # b[j]: box 2's axis j
    # corners: box 2's in frame 1 against box 1, box 1's in frame 2 against box 2
    signs = _CORNER_SIGNS                                                  # [8,3]
    coef2 = tuple(signs[:, j] * h2[j][..., None] for j in range(3))        # [...,8]
    c2 = tuple(t[c][..., None] + _sum(coef2[j] * b[j][c][..., None] for j in range(3)) for c in range(3))
    c1 = tuple(signs[:, k] * h1[k][..., None] - t[k][..., None] for k in range(3))
    c1 = tuple(_sum(b[j][k][..., None] * c1[k] for k in range(3)) for j in range(3))
    d_corner = jnp.minimum(vec3.min_last(_box_sdf(c2, vec3.lift(h1, lambda x: x[..., None]))),
                           vec3.min_last(_box_sdf(c1, vec3.lift(h2, lambda x: x[..., None]))))
    # n_ij = e_i x b_j as [...,3(i),3(j)]: n_c = eps[c,i,k] b_j,k
    n = tuple(_sum(_EPS_LEVI[c, :, k][:, None] * bj[k][..., None, :] for k in range(3) if k != c)
              for c in range(3))
    n = vec3.scale(n, _sign(vec3.dot(n, vec3.lift(t, lambda x: x[..., None, None]))))   # toward box 2
    n2 = tuple(_sum(n[c] * rel[c][j][..., None, None] for c in range(3)) for j in range(3))  # in frame 2
    s1, e1 = _extreme_edge(n, tuple(_EYE[:, k][:, None] for k in range(3)), vec3.lift(h1, lambda x: x[..., None, None]))
    l0, l1 = _extreme_edge(vec3.scale(n2, -1.0), tuple(_EYE[:, k] for k in range(3)),
                           vec3.lift(h2, lambda x: x[..., None, None]))
    to1 = lambda coef: tuple(t[c][..., None, None, None] + _sum(  # noqa: E731
        coef[j] * rel[c][j][..., None, None, None] for j in range(3)) for c in range(3))
    s2, e2 = to1(l0), to1(l1)
    cand1, cand2 = (lambda x: x[..., :, None]), (lambda x: x[..., None, :])
    d_edge = vec3.min_last(_seg_seg(vec3.lift(s1, cand1), vec3.lift(e1, cand1),
                                    vec3.lift(s2, cand2), vec3.lift(e2, cand2)), 4)
    separated = jnp.minimum(d_corner, d_edge)
    # SAT: box 1's faces, box 2's faces, the 9 edge-edge cross products
    abs_rel = tuple(tuple(jnp.abs(x) for x in row) for row in rel)
    face1 = [jnp.abs(t[k]) - h1[k] - _sum(h2[j] * abs_rel[k][j] for j in range(3)) for k in range(3)]
    face2 = [jnp.abs(vec3.dot(b[j], t)) - h2[j] - _sum(h1[k] * abs_rel[k][j] for k in range(3)) for j in range(3)]
    norm = vec3.norm(n)
    valid = norm > 1e-3                     # near-parallel edges: the face axes already cover them
    extent = (_sum(h1[k][..., None, None] * jnp.abs(n[k]) for k in range(3))
              + _sum(h2[j][..., None, None] * jnp.abs(n2[j]) for j in range(3)))
    cross = (jnp.abs(vec3.dot(n, vec3.lift(t, lambda x: x[..., None, None]))) - extent) / jnp.maximum(norm, 1e-3)
    gap = functools.reduce(jnp.maximum, face1 + face2 + [vec3.max_last(jnp.where(valid, cross, -jnp.inf), 2)])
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
    xpos, xmat = _plan_poses(scene, mjx_model, data, plan, h)
    d = _min_distances(scene, mjx_model, data, [xpos], [xmat])
    min_dist, now = d[:h], d[h]
    collide = (jnp.minimum(now, jnp.min(min_dist)) < cfg.contact_margin)
    return min_dist, collide


def _min_distances(scene: Any, mjx_model: Any, data: Any, xpos: list, xmat: list) -> jax.Array:
    """f32[K+1]: the min pair distance at each of the poses xpos [k_i,ngeom,3] / xmat [k_i,ngeom,3,3]
    (concatenated, K = sum k_i) and, last, at data's current pose. One vmapped pair_distances over
    all of them, so a program holds the pair geometry once (it is most of the compile)."""
    allx = jnp.concatenate([*xpos, data.geom_xpos[None]])
    allm = jnp.concatenate([*xmat, data.geom_xmat[None]])
    size = mjx_model.geom_size
    return jax.vmap(lambda x, m: jnp.min(pair_distances(scene, x, m, size)))(allx, allm)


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
    xpos, xmat = _plan_poses(scene, mjx_model, data, plan, h)
    left = np.zeros(scene.model.ngeom, bool)
    left[np.asarray(scene.arm_geoms[0], np.int64)] = True
    own = [left, ~left]                                            # [ngeom]: arm a's geoms move
    solo_x = [jnp.where(m[None, :, None], xpos, data.geom_xpos[None]) for m in own]
    solo_m = [jnp.where(m[None, :, None, None], xmat, data.geom_xmat[None]) for m in own]
    d = _min_distances(scene, mjx_model, data, [xpos, *solo_x], [xmat, *solo_m])
    min_dist, solo_dist, now = d[:h], d[h:3 * h].reshape(2, h), d[3 * h]
    collide = (jnp.minimum(now, jnp.min(min_dist)) < cfg.contact_margin)
    return min_dist, collide, solo_dist, now
