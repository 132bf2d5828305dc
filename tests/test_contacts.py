"""Arm-arm contact queries checked against MuJoCo C's mj_geomDistance (float64)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from arms_jax.plumbing.errors import ConfigError
from sim_mjx import contacts
from sim_mjx.config import SimConfig
from sim_mjx.scene import build_scene


@pytest.fixture(scope="module")
def scene():
    return build_scene(SimConfig(num_slots=2))


@pytest.fixture(scope="module")
def batched_pairs(scene):
    size = jnp.asarray(scene.model.geom_size, jnp.float32)
    return jax.jit(jax.vmap(lambda x, m: contacts.pair_distances(scene, x, m, size)))


@pytest.fixture(scope="module")
def plan_cfg(scene):
    """The look-ahead of the plan tests: 3 poses, 2 cm margin."""
    return dataclasses.replace(scene.cfg, contact_horizon=3, contact_margin=0.02)


@pytest.fixture(scope="module")
def jitted_plan_distance(scene, plan_cfg):
    """plan_distance on the jax MJX model (one compile for the module)."""
    mm = scene.mjx_model("jax")
    return jax.jit(lambda dd, p: contacts.plan_distance(scene, mm, dd, p, plan_cfg))


@pytest.fixture(scope="module")
def jitted_arm_distance(scene):
    """arm_distance on the jax MJX model (eager it takes ~11 s: thousands of ops one by one)."""
    mm = scene.mjx_model("jax")
    return jax.jit(lambda dd: contacts.arm_distance(scene, mm, dd))


def _random_arm_qpos(scene, rng, n):
    """n qpos with both arms at random joint angles; half the waists turned toward each other."""
    m = scene.model
    q = np.tile(scene.home_qpos(), (n, 1))
    for a in range(2):
        for k, adr in enumerate(scene.arm_qpos_adr[a]):
            j = int(np.nonzero(m.jnt_qposadr == adr)[0][0])
            lo, hi = m.jnt_range[j]
            q[:, adr] = rng.uniform(lo, hi, n)
        inward = -1.0 if a == 0 else 1.0  # waist angle that swings the arm toward the middle
        q[: n // 2, scene.arm_qpos_adr[a][0]] = inward * rng.uniform(0.2, 1.4, n // 2)
        q[: n // 2, scene.arm_qpos_adr[a][1]] = rng.uniform(0.0, 1.2, n // 2)
        q[:, scene.gripper_qpos_adr[a]] = rng.uniform(0, scene.finger_travel, (n, 1))
    return q


def _reference(scene, xpos, xmat):
    """[N,P] mj_geomDistance of every arm pair with geom poses written straight into MjData."""
    m, d = scene.model, mujoco.MjData(scene.model)
    pairs = contacts.pair_table(scene).pairs
    out = np.zeros((len(xpos), len(pairs)))
    for i in range(len(xpos)):
        d.geom_xpos[:] = xpos[i]
        d.geom_xmat[:] = xmat[i].reshape(-1, 9)
        out[i] = [mujoco.mj_geomDistance(m, d, int(a), int(b), 10.0, None) for a, b in pairs]
    return out


def _kinds(scene):
    t = scene.model.geom_type
    box = int(mujoco.mjtGeom.mjGEOM_BOX)
    return np.array([int(t[a] == box) + int(t[b] == box) for a, b in contacts.pair_table(scene).pairs])


def test_matches_mujoco_on_1000_random_arm_configurations(scene, batched_pairs):
    m, d = scene.model, mujoco.MjData(scene.model)
    q = _random_arm_qpos(scene, np.random.default_rng(0), 1000)
    xpos, xmat = [], []
    for qi in q:
        d.qpos[:] = qi
        mujoco.mj_kinematics(m, d)
        xpos.append(d.geom_xpos.copy())
        xmat.append(d.geom_xmat.reshape(-1, 3, 3).copy())
    xpos, xmat = np.array(xpos), np.array(xmat)
    ref = _reference(scene, xpos, xmat)
    got = np.asarray(batched_pairs(xpos.astype(np.float32), xmat.astype(np.float32)))
    assert (ref.min(1) < 0.05).sum() >= 20, "sampler should produce near-contact configurations"
    sep = ref >= 0
    np.testing.assert_array_less(np.abs(got - ref)[sep], 1e-3)
    # per-configuration minimum and the collision label at a 1 cm margin
    assert np.abs(got.min(1) - ref.min(1))[ref.min(1) >= 0].max() <= 1e-3
    np.testing.assert_array_equal(got.min(1) < 0.01, ref.min(1) < 0.01)


def test_matches_mujoco_near_contact_and_penetrating(scene, batched_pairs):
    """Right-arm geoms placed at random poses around the left-arm geoms: covers every pair kind
    separated and penetrating."""
    m, d = scene.model, mujoco.MjData(scene.model)
    rng = np.random.default_rng(1)
    d.qpos[:] = scene.home_qpos()
    mujoco.mj_kinematics(m, d)
    left, right = scene.arm_geoms
    n = 600
    xpos = np.tile(d.geom_xpos, (n, 1, 1))
    xmat = np.tile(d.geom_xmat.reshape(1, -1, 3, 3), (n, 1, 1, 1))
    for i in range(n):
        for g in right:
            xpos[i, g] = d.geom_xpos[rng.choice(left)] + rng.normal(0, 0.03, 3)
            quat = rng.normal(size=4)
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, quat / np.linalg.norm(quat))
            xmat[i, g] = mat.reshape(3, 3)
    ref = _reference(scene, xpos, xmat)
    got = np.asarray(batched_pairs(xpos.astype(np.float32), xmat.astype(np.float32)))
    kinds = np.broadcast_to(_kinds(scene), ref.shape)
    sep, pen = ref >= 0, ref < -1e-4
    assert sep.sum() > 1000 and (pen & (kinds == 2)).sum() > 50 and (pen & (kinds == 0)).sum() > 20
    # separated and shallow (< 2 mm) penetration: within 1 mm of MuJoCo for every pair kind
    np.testing.assert_array_less(np.abs(got - ref)[ref >= -2e-3], 1e-3)
    # sphere/capsule and box-box pairs agree at any depth (both exact penetration depths)
    np.testing.assert_array_less(np.abs(got - ref)[pen & (kinds != 1)], 1e-3)
    # capsule-box: MuJoCo's collider reports a shallower depth when deep; the sign (hence the
    # collision label) agrees, and ours is the deeper one (the exact depth: next test)
    assert (got[pen] < 0).all()
    assert (got - ref)[pen & (kinds == 1)].max() <= 1e-3


def test_penetration_depth_is_the_least_overlap_over_all_directions():
    """Segment-box and box-box overlaps: the value equals minus the penetration depth, the
    smallest overlap of the two shapes' projections over every unit direction (brute force over
    200 000 sampled directions: never above ours, and within the sampling resolution)."""
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(200_000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    cases = []
    for _ in range(120):
        half, mat = rng.uniform(0.01, 0.06, 3), np.linalg.qr(rng.normal(size=(3, 3)))[0]
        pos, c = rng.normal(0, 0.01, 3), rng.normal(0, 0.03, 3)
        d = rng.normal(size=3)
        d *= rng.uniform(0, 0.08) / np.linalg.norm(d)                 # segment c -/+ d (a point when short)
        half2, mat2 = rng.uniform(0.01, 0.06, 3), np.linalg.qr(rng.normal(size=(3, 3)))[0]
        cases.append((half, mat, pos, c, d, half2, mat2))
    half, mat, pos, c, d, half2, mat2 = (np.array(x) for x in zip(*cases))
    f32 = lambda *xs: [jnp.asarray(x, jnp.float32) for x in xs]  # noqa: E731
    seg_box = np.asarray(jax.jit(contacts.segment_box_distance)(*f32(c - d, c + d, pos, mat, half)))
    box_box = np.asarray(jax.jit(contacts.box_box_distance)(*f32(pos, mat, half, c, mat2, half2)))
    checked = [0, 0]
    for i in range(len(cases)):
        if seg_box[i] < 0:
            # separation along n: centre gap - segment half-extent - box support
            sep = (np.abs(dirs @ (c[i] - pos[i])) - np.abs(dirs @ d[i]) - (np.abs(dirs @ mat[i]) * half[i]).sum(1))
            assert sep.max() - 1e-5 <= seg_box[i] <= sep.max() + 1e-3, (seg_box[i], sep.max())
            checked[0] += 1
        if box_box[i] < 0:
            sep = (np.abs(dirs @ (c[i] - pos[i])) - (np.abs(dirs @ mat[i]) * half[i]).sum(1)
                   - (np.abs(dirs @ mat2[i]) * half2[i]).sum(1))
            assert sep.max() - 1e-5 <= box_box[i] <= sep.max() + 1e-3, (box_box[i], sep.max())
            checked[1] += 1
    assert min(checked) >= 30, checked


def _np_segment_distance(p1, q1, p2, q2):
    """float64 reference: min of the four endpoint-to-segment distances and, where the closest
    points of the two lines fall inside both segments, the line-line distance."""
    def point_seg(x, a, b):
        ab = b - a
        t = np.clip(np.sum((x - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0, 1)
        return np.linalg.norm(x - (a + t[..., None] * ab), axis=-1)
    best = np.minimum(np.minimum(point_seg(p1, p2, q2), point_seg(q1, p2, q2)),
                      np.minimum(point_seg(p2, p1, q1), point_seg(q2, p1, q1)))
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, b, e = np.sum(d1 * d1, -1), np.sum(d1 * d2, -1), np.sum(d2 * d2, -1)
    c, f = np.sum(d1 * r, -1), np.sum(d2 * r, -1)
    den = a * e - b * b
    ok = den > 1e-12 * a * e
    s = np.where(ok, (b * f - c * e) / np.where(ok, den, 1), -1)
    t = np.where(ok, (a * f - b * c) / np.where(ok, den, 1), -1)
    inside = ok & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    line = np.linalg.norm(p1 + s[..., None] * d1 - p2 - t[..., None] * d2, axis=-1)
    return np.where(inside, np.minimum(best, line), best)


def _np_box_features(pos, mat, half):
    """Corners [N,8,3] and the 12 edges [N,12,2,3] of boxes, world frame, float64."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    corners = pos[:, None] + np.einsum("nij,nkj->nki", mat, signs * half[:, None])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.abs(signs[a] - signs[b]).sum() == 2]
    return corners, np.stack([np.stack([corners[:, a], corners[:, b]], 1) for a, b in edges], 1)


def _np_box_sdf(x, pos, mat, half):
    q = np.abs(np.einsum("nji,nkj->nki", mat, x - pos[:, None])) - half[:, None]
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def _aligned_rotations(rng, n):
    """Signed permutations, half of them turned about one of their axes: the poses where edge
    directions lie exactly in the other box's face planes (sign ties)."""
    out = []
    for _ in range(n):
        r = np.eye(3)[rng.permutation(3)] * rng.choice([-1, 1], 3)[:, None]
        if rng.random() < 0.5:
            k = rng.integers(3)
            i, j = [x for x in range(3) if x != k]
            t, turn = rng.uniform(0, 2 * np.pi), np.eye(3)
            turn[i, i] = turn[j, j] = np.cos(t)
            turn[i, j], turn[j, i] = -np.sin(t), np.sin(t)
            r = turn @ r
        out.append(r)
    return np.array(out)


def test_nearest_edge_selection_is_exact_at_aligned_and_random_poses():
    """Separated segment-box and box-box distances (which evaluate only the edges that can be
    nearest) against a float64 brute force over every corner and every edge (pair), on poses
    with exact sign ties (axis-aligned boxes, centres on a 1 cm grid, long thin crossing boxes,
    segments along an axis or in a face plane) and on random ones."""
    rng = np.random.default_rng(3)
    n = 3000
    rand = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    m1 = np.where((np.arange(n) % 3 == 0)[:, None, None], rand, _aligned_rotations(rng, n))
    m2 = np.where((np.arange(n) % 3 == 0)[:, None, None], rand[::-1], _aligned_rotations(rng, n))
    h1, h2 = rng.uniform(0.005, 0.06, (n, 3)), rng.uniform(0.005, 0.06, (n, 3))
    long = rng.integers(3, size=n)
    h1[np.arange(n) % 4 == 1, long[np.arange(n) % 4 == 1]] = 0.2
    h2[np.arange(n) % 4 == 2, long[np.arange(n) % 4 == 2]] = 0.2
    p1, p2 = np.zeros((n, 3)), rng.normal(0, 0.08, (n, 3))
    p2[::2] = np.round(p2[::2] / 0.01) * 0.01
    c1, e1 = _np_box_features(p1, m1, h1)
    c2, e2 = _np_box_features(p2, m2, h2)
    ref = np.minimum(np.minimum(_np_box_sdf(c1, p2, m2, h2).min(1), _np_box_sdf(c2, p1, m1, h1).min(1)),
                     _np_segment_distance(e1[:, :, None, 0], e1[:, :, None, 1],
                                          e2[:, None, :, 0], e2[:, None, :, 1]).min((1, 2)))
    f32 = lambda *xs: [jnp.asarray(x, jnp.float32) for x in xs]  # noqa: E731
    got = np.asarray(jax.jit(contacts.box_box_distance)(*f32(p1, m1, h1, p2, m2, h2)))
    sep = (ref > 1e-4) & (got > 0)
    assert sep.sum() > n // 2 and (got > 0).sum() - sep.sum() < 10
    np.testing.assert_allclose(got[sep], ref[sep], atol=1e-5)
    # segments: along a box axis, in a face plane, or random; a tenth of them points
    d = np.eye(3)[rng.integers(3, size=n)] * rng.choice([-1, 1], (n, 1))
    planar = rng.normal(size=(n, 3))
    planar[np.arange(n), rng.integers(3, size=n)] = 0
    d = np.where((np.arange(n) % 3 == 2)[:, None], planar, d)
    d = np.where((np.arange(n) % 3 == 0)[:, None], rng.normal(size=(n, 3)), d)
    d = d / np.linalg.norm(d, axis=1, keepdims=True) * np.where(np.arange(n) % 10 == 0, 0, 0.15)[:, None]
    d = np.einsum("nij,nj->ni", m2, d)                           # in the box's frame as built
    a, b = p2 - d, p2 + d
    ca, cb = _np_box_sdf(a[:, None], p1, m1, h1)[:, 0], _np_box_sdf(b[:, None], p1, m1, h1)[:, 0]
    ref = np.minimum(np.minimum(ca, cb), _np_segment_distance(a[:, None], b[:, None], e1[:, :, 0], e1[:, :, 1]).min(1))
    got = np.asarray(jax.jit(contacts.segment_box_distance)(*f32(a, b, p1, m1, h1)))
    sep = (ref > 1e-4) & (got > 0)
    assert sep.sum() > n // 2 and (got > 0).sum() - sep.sum() < 10
    np.testing.assert_allclose(got[sep], ref[sep], atol=1e-5)


def test_segment_distance_closed_forms():
    z = jnp.zeros(3)
    # parallel segments 1 apart, crossing segments, and a point against a segment
    p = jnp.array([[0, 0, 0], [0, 0, 0], [2, 2, 0.0]])
    q = jnp.array([[1, 0, 0], [1, 1, 0], [2, 2, 0.0]])
    p2 = jnp.array([[0, 1, 0], [1, 0, 1], [0, 0, 0.0]])
    q2 = jnp.array([[1, 1, 0], [0, 1, 1], [1, 0, 0.0]])
    got = contacts.segment_segment_distance(p, q, p2, q2)
    np.testing.assert_allclose(got, [1.0, 1.0, np.sqrt(1 + 4)], atol=1e-6)
    assert float(contacts.box_sdf(z, jnp.ones(3))) == -1.0


def test_plan_distance_matches_per_pose_kinematics(scene, batched_pairs, jitted_plan_distance, jitted_arm_distance):
    m, d = scene.model, mujoco.MjData(scene.model)
    d.qpos[:] = scene.home_qpos()
    mujoco.mj_forward(m, d)
    dx = mjx.put_data(m, d)
    home = np.asarray(scene.home_qpos14, np.float32)
    plan = np.tile(home, (4, 1))
    plan[1:, 0] = -1.2   # left waist swings right, toward the other arm
    plan[1:, 7] = 1.2
    plan[2:, 1] = 0.6
    plan[2:, 8] = 0.6
    min_dist, collide = jitted_plan_distance(dx, jnp.asarray(plan))
    assert min_dist.shape == (3,)
    poses = []
    for k in range(3):
        dk = mujoco.MjData(m)
        dk.qpos[:] = np.asarray(contacts.plan_qpos(scene, jnp.asarray(d.qpos), jnp.asarray(plan[k])))
        mujoco.mj_kinematics(m, dk)
        poses.append((dk.geom_xpos.copy(), dk.geom_xmat.reshape(-1, 3, 3).copy(),
                      min(mujoco.mj_geomDistance(m, dk, int(a), int(b), 10.0, None)
                          for a, b in contacts.pair_table(scene).pairs)))
    # forward kinematics agrees with MuJoCo C's (pair geometry is checked above)
    ref = np.asarray(batched_pairs(jnp.asarray(np.stack([x for x, _, _ in poses]), jnp.float32),
                                   jnp.asarray(np.stack([r for _, r, _ in poses]), jnp.float32))).min(-1)
    np.testing.assert_allclose(min_dist, ref, atol=1e-4)
    assert [mj < 0 for _, _, mj in poses] == [r < 0 for r in ref]
    assert float(min_dist[0]) > 0.02 > float(min_dist[2])  # the plan brings the arms into contact
    now = float(jitted_arm_distance(dx))
    assert bool(collide) == (min(now, float(min_dist.min())) < 0.02)


def test_solo_plan_distance_moves_one_arm_at_a_time(scene, plan_cfg, jitted_plan_distance, jitted_arm_distance):
    """solo[a, h]: arm a at plan[h], the other where it stands, against MuJoCo C on exactly that qpos."""
    mm = scene.mjx_model("jax")
    m, d = scene.model, mujoco.MjData(scene.model)
    q0 = scene.home_qpos()
    q0[scene.arm_qpos_adr[1][0]] = 0.9          # the right arm stands turned toward the middle
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    dx = mjx.put_data(m, d)
    home = np.asarray(scene.home_qpos14, np.float32)
    plan = np.tile(home, (4, 1))
    plan[:, 7] = 0.9                             # the right arm's plan keeps its pose...
    plan[1:, 8] = 0.5                            # ...but leans in
    plan[1:, 0] = -0.7                           # the left arm swings toward it
    plan[2:, 1] = 0.5
    f = jax.jit(lambda dd, p: contacts.solo_plan_distance(scene, mm, dd, p, plan_cfg))
    min_dist, collide, solo, now = f(dx, jnp.asarray(plan))
    ref_joint = jitted_plan_distance(dx, jnp.asarray(plan))
    np.testing.assert_allclose(min_dist, ref_joint[0], atol=1e-6)
    assert bool(collide) == bool(ref_joint[1]) and solo.shape == (2, 3)
    pairs = contacts.pair_table(scene).pairs
    for a in range(2):
        for k in range(3):
            dk = mujoco.MjData(m)
            full = np.asarray(contacts.plan_qpos(scene, jnp.asarray(q0), jnp.asarray(plan[k])))
            q = q0.copy()
            for adr in (*scene.arm_qpos_adr[a], *scene.gripper_qpos_adr[a]):
                q[adr] = full[adr]               # only arm a takes the plan
            dk.qpos[:] = q
            mujoco.mj_kinematics(m, dk)
            mj = min(mujoco.mj_geomDistance(m, dk, int(g1), int(g2), 10.0, None) for g1, g2 in pairs)
            assert abs(float(solo[a, k]) - mj) < 2e-3, (a, k, float(solo[a, k]), mj)
    assert abs(float(now) - float(jitted_arm_distance(dx))) < 1e-6


def test_bad_plan_and_horizon(scene):
    mm = scene.mjx_model("jax")
    d = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, d)
    dx = mjx.put_data(scene.model, d)
    cfg = dataclasses.replace(scene.cfg, contact_horizon=5)
    with pytest.raises(ConfigError, match="sim.contact_horizon"):
        contacts.plan_distance(scene, mm, dx, jnp.zeros((4, 14)), cfg)
    with pytest.raises(ConfigError, match=r"\[P, 14\]"):
        contacts.plan_distance(scene, mm, dx, jnp.zeros((8, 12)), cfg)


def test_world_math_traces_with_full_float32_matmul_precision(scene):
    """GPUs run float32 dots in TF32 by default; the contact queries (and the env step, IK and camera,
    decorated the same way) must trace every dot at HIGHEST precision, whatever the caller's default."""
    from sim_mjx import precision

    @precision.physics
    def f(a, b):
        return a @ b
    x = jnp.ones((3, 3), jnp.float32)
    assert "HIGHEST" in str(jax.make_jaxpr(f)(x, x))
    assert "HIGHEST" not in str(jax.make_jaxpr(lambda a, b: a @ b)(x, x))
    mm = scene.mjx_model("jax")
    m, d = scene.model, mujoco.MjData(scene.model)
    mujoco.mj_forward(m, d)
    dx = mjx.put_data(m, d)
    plan = jnp.tile(jnp.asarray(scene.home_qpos14, jnp.float32), (scene.cfg.contact_horizon, 1))
    with jax.default_matmul_precision("bfloat16"):                    # a caller's low default ...
        closed = jax.make_jaxpr(lambda dd, p: contacts.plan_distance(scene, mm, dd, p))(dx, plan)
    precs = _dot_precisions(closed.jaxpr)
    assert precs and all("HIGHEST" in str(p_) for p_ in precs)        # ... does not reach the world's dots


def _dot_precisions(jaxpr) -> list:
    """The `precision` param of every dot_general in a jaxpr, nested jaxprs included."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append(eqn.params["precision"])
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    out += _dot_precisions(getattr(inner, "jaxpr", inner))
    return out
