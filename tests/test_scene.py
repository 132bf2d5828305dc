"""The dual-arm scene and object library: loads in MuJoCo C and MJX, properties of the classes, bad input."""
from __future__ import annotations

import dataclasses

import jax
import mujoco
import numpy as np
import pytest

from arms_jax import config
from arms_jax.plumbing.errors import ConfigError, SimError
from arms_jax.plumbing.sections import check_section
from sim_mjx import objects
from sim_mjx.config import PRESETS, SimConfig
from sim_mjx.scene import ARMS, JOINTS, build_scene, slot_model


@pytest.fixture(scope="module")
def scene():
    return build_scene(SimConfig(num_slots=8))


def test_presets_valid():
    for name, cfg in PRESETS.items():
        check_section(cfg, f"sim[{name}]")


def test_scene_contract(scene):
    m = scene.model
    assert m.nu == 14
    assert [m.actuator(i).name for i in range(14)] == [f"{a}/{n}" for a in ARMS for n in (*JOINTS, "gripper")]
    assert scene.arm_qpos_adr.shape == (2, 6) and scene.gripper_qpos_adr.shape == (2, 2)
    assert scene.slot_body.shape == (8,) and scene.park_pos.shape == (8, 3)
    assert set(scene.receptacles) == {"bin", "box", "tray"}
    assert scene.head_cam >= 0 and scene.wrist_cams == (-1, -1)
    assert scene.substeps * m.opt.timestep == pytest.approx(0.02)
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.nmat >= 1  # mjx.ray needs a material
    # visual-only geoms never collide; collision geoms are MJX-JAX safe types
    legal = {int(t) for t in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
                                  mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_MESH)}
    for g in range(m.ngeom):
        if m.geom_group[g] == 1:
            assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0, m.geom(g).name
        if m.geom_contype[g] | m.geom_conaffinity[g]:
            assert int(m.geom_type[g]) in legal, m.geom(g).name
    for a in range(2):
        assert len(scene.arm_geoms[a]) == 6  # 4 link/palm + 2 finger pads


def test_wrist_cameras_optional():
    sc = build_scene(SimConfig(num_slots=1, wrist_cameras=True))
    assert all(c >= 0 for c in sc.wrist_cams)


def test_home_pose_holds_and_workspaces_overlap(scene):
    """Position servos + gravity compensation hold home in MuJoCo C; both grippers reach the table centre."""
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home_qpos()
    d.ctrl[:] = scene.home_qpos14
    for _ in range(200):
        mujoco.mj_step(m, d)
    arm = d.qpos[scene.arm_qpos_adr].reshape(-1)
    np.testing.assert_allclose(arm, np.r_[scene.home_qpos14[:6], scene.home_qpos14[7:13]], atol=2e-3)
    # reachability of the middle: the arm bases are 0.5 m apart, the straight-arm reach exceeds 0.6 m
    base = [d.xpos[m.body(f"{a}/shoulder_link").id] for a in ARMS]
    reach = 0.06 + 0.30 + 0.30 + 0.07 + 0.115
    for b in base:
        assert np.linalg.norm(np.array([0.0, 0.3, 0.05]) - b) < 0.8 * reach


def test_arms_can_collide(scene):
    """Swing both waists toward the middle: some left-right arm contact must appear (filtering keeps it)."""
    m = scene.model
    d = mujoco.MjData(m)
    q = scene.home_qpos()
    q[scene.arm_qpos_adr[0, 0]], q[scene.arm_qpos_adr[1, 0]] = -1.57, 1.57  # grippers point at each other
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    pairs = {(int(c.geom1), int(c.geom2)) for c in d.contact[:d.ncon]}
    left, right = set(scene.arm_geoms[0]), set(scene.arm_geoms[1])
    assert any((a in left and b in right) or (a in right and b in left) for a, b in pairs)


def test_loads_in_mjx_jax(scene):
    from mujoco import mjx
    mx = scene.mjx_model("jax")
    d = mjx.make_data(mx)
    d = d.replace(qpos=jax.numpy.asarray(scene.home_qpos(), jax.numpy.float32))
    d = jax.jit(mjx.kinematics)(mx, d)
    c = mujoco.MjData(scene.model)
    c.qpos[:] = scene.home_qpos()
    mujoco.mj_kinematics(scene.model, c)
    np.testing.assert_allclose(np.asarray(d.site_xpos), c.site_xpos, atol=1e-5)


def test_mjx_jacobian_layout_applies_to_the_mjx_model_only():
    from mujoco.mjx._src import support
    sc = {j: build_scene(SimConfig(num_slots=8, mjx_jacobian=j)) for j in ("auto", "dense", "sparse")}
    assert sc["auto"].model.nv == 64                    # past MJX's nv >= 60 switch to sparse under auto
    assert [support.is_sparse(sc[j].mjx_model("jax")) for j in ("auto", "dense", "sparse")] == [True, False, True]
    for s in sc.values():                               # MuJoCo C (mujoco.rollout) keeps the MJCF's layout
        assert s.model.opt.jacobian == mujoco.mjtJacobian.mjJAC_AUTO
    with pytest.raises(ConfigError, match="sim.mjx_jacobian"):
        check_section(SimConfig(mjx_jacobian="block"), "sim")


def test_solver_reaches_both_backends():
    """sim.solver is the MJCF's option: the C model (mujoco.rollout) and the MJX model both read it."""
    from mujoco import mjx
    for name, enum in (("Newton", mujoco.mjtSolver.mjSOL_NEWTON), ("CG", mujoco.mjtSolver.mjSOL_CG)):
        s = build_scene(SimConfig(solver=name))
        assert s.model.opt.solver == enum
        assert int(mjx.put_model(s.model, impl="jax").opt.solver) == int(enum)
    with pytest.raises(ConfigError, match="sim.solver"):
        check_section(SimConfig(solver="PGS"), "sim")       # MuJoCo C has it, MJX does not


def test_loads_in_mjx_warp(scene):
    import arms_world
    mx = arms_world.warp_model_or_skip(scene.model)
    assert mx.nv == scene.model.nv


# ---- object library -------------------------------------------------------------------------------

def test_library_size_and_kinds():
    assert len(objects.CLASSES) >= 15
    assert len(set(objects.CLASS_NAMES)) == len(objects.CLASSES)
    assert {c.kind for c in objects.CLASSES} <= set(objects.KINDS)
    assert len({c.category for c in objects.CLASSES}) >= 6
    # visually distinct: no two classes share (kind, size, colour)
    looks = {(c.kind, c.size, c.rgba) for c in objects.CLASSES}
    assert len(looks) == len(objects.CLASSES)
    for c in objects.CLASSES:
        assert c.mass > 0 and all(0 <= v <= 1 for v in c.rgba)


def test_hull_vertex_count_and_convexity():
    v = objects.cup_vertices()
    assert len(v) <= 32
    import trimesh
    hull = trimesh.convex.convex_hull(v)
    assert hull.is_convex and len(hull.vertices) == len(v)
    np.testing.assert_allclose(hull.center_mass, 0.0, atol=1e-9)


def test_inertia_matches_closed_form_and_mujoco():
    """trimesh inertia vs closed forms (sphere, box) and vs MuJoCo's own computation for every class."""
    apple = objects.CLASSES[objects.class_id("apple")]
    np.testing.assert_allclose(apple.inertia, 0.4 * apple.mass * apple.size[0] ** 2, rtol=2e-2)
    blk = objects.CLASSES[objects.class_id("blue_block")]
    a, b, c = 2 * np.asarray(blk.size)
    np.testing.assert_allclose(blk.inertia, blk.mass / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b]),
                               rtol=1e-6)
    cup = " ".join(f"{x:.9g}" for x in objects.cup_vertices().ravel())
    for cl in objects.CLASSES:
        geom = {"sphere": f'type="sphere" size="{cl.size[0]}"',
                "capsule": f'type="capsule" size="{cl.size[0]} {cl.size[1]}"',
                "box": f'type="box" size="{cl.size[0]} {cl.size[1]} {cl.size[2]}"',
                "hull": 'type="mesh" mesh="cup"'}[cl.kind]
        xml = (f'<mujoco><asset><mesh name="cup" vertex="{cup}"/></asset><worldbody><body><freejoint/>'
               f'<geom {geom} mass="{cl.mass}"/></body></worldbody></mujoco>')
        m = mujoco.MjModel.from_xml_string(xml)
        np.testing.assert_allclose(np.sort(m.body_inertia[1]), np.sort(cl.inertia), rtol=3e-2, err_msg=cl.name)


def test_cup_sides_change_only_the_hull_shape_and_its_inertia():
    """sim.cup_sides: the hull is the frustum of a regular polygon with 2 x sides vertices; its centre
    of mass, resting height and bounding radius do not depend on the sides (closed form: every
    cross-section is the same polygon scaled, the corners on the lathe's circles); the inertia the
    class table gives is MuJoCo's for that mesh, and a world built with it carries that mesh and
    that inertia (MJX's model and MuJoCo C's)."""
    from sim_mjx.scene import _class_table_np
    hull = objects.CLASS_NAMES.index("mug")
    r1, r2 = objects.CUP_BOTTOM_R, objects.CUP_TOP_R     # a frustum's centroid height, any polygon
    z_com = objects.CUP_HEIGHT * (r1 * r1 + 2 * r1 * r2 + 3 * r2 * r2) / (4 * (r1 * r1 + r1 * r2 + r2 * r2))
    for sides in (6, 8, 12, 16):
        v = objects.cup_vertices(sides)
        assert v.shape == (2 * sides, 3)
        np.testing.assert_allclose(-v[:, 2].min(), z_com, rtol=1e-9)
        np.testing.assert_allclose(_class_table_np(sides)["rbound"][hull], _class_table_np(12)["rbound"][hull],
                                   rtol=1e-6)
        cup = " ".join(f"{x:.9g}" for x in v.ravel())
        m = mujoco.MjModel.from_xml_string(
            f'<mujoco><asset><mesh name="cup" vertex="{cup}"/></asset><worldbody><body><freejoint/>'
            f'<geom type="mesh" mesh="cup" mass="0.25"/></body></worldbody></mujoco>')
        np.testing.assert_allclose(np.sort(m.body_inertia[1]), np.sort(objects.class_table(sides)["inertia"][hull]),
                                   rtol=1e-4, err_msg=str(sides))
    assert not np.allclose(objects.class_table(6)["inertia"][hull], objects.class_table(12)["inertia"][hull])
    sc = build_scene(SimConfig(num_slots=4, cup_sides=8))
    assert sc.model.mesh_vertnum[0] == 16
    cls = np.array([int(sc.slot_classes(s)[0]) for s in range(sc.num_slots)])
    hull_slot = sc.slot_kind.index("hull")
    cls[hull_slot] = hull
    mm = slot_model(sc, sc.mjx_model("jax"), jax.numpy.asarray(cls))
    np.testing.assert_allclose(np.asarray(mm.body_inertia)[sc.slot_body[hull_slot]],
                               objects.class_table(8)["inertia"][hull], rtol=1e-6)
    for bad in (2, 17):
        with pytest.raises(ConfigError, match="sim.cup_sides"):
            config.override(config.preset("tiny"), {"sim.cup_sides": str(bad)})


def test_duplicates_identical(scene):
    """Two slots hosting the same class get identical appearance and mass in the env's model."""
    sphere_slots = [s for s, k in enumerate(scene.slot_kind) if k == "sphere"]
    assert len(sphere_slots) == 2
    cls = np.array([int(scene.slot_classes(s)[0]) for s in range(scene.num_slots)])
    cid = objects.class_id("orange")
    cls[sphere_slots] = cid
    m = slot_model(scene, scene.mjx_model("jax"), jax.numpy.asarray(cls))
    g = scene.slot_geom[sphere_slots]
    b = scene.slot_body[sphere_slots]
    for field, idx in (("geom_size", g), ("geom_rgba", g), ("body_mass", b), ("body_inertia", b)):
        arr = np.asarray(getattr(m, field))[idx]
        np.testing.assert_array_equal(arr[0], arr[1])
    np.testing.assert_allclose(np.asarray(m.geom_size)[g[0], 0], objects.CLASSES[cid].size[0], rtol=1e-6)


def test_slot_classes_filter():
    sc = build_scene(SimConfig(num_slots=4, object_classes=("apple", "lime", "banana")))
    assert set(sc.slot_classes(0)) == {objects.class_id("apple"), objects.class_id("lime")}
    assert list(sc.slot_classes(1)) == [objects.class_id("banana")]


# ---- bad input ------------------------------------------------------------------------------------

def test_unknown_class_names_field():
    with pytest.raises(ConfigError, match=r"object class: expected one of .*got 'bananna'.*did you mean 'banana'"):
        objects.class_id("bananna")
    with pytest.raises(ConfigError, match=r"sim\.object_classes: expected names from .*got 'pinapple'"):
        check_section(SimConfig(object_classes=("apple", "pinapple")), "sim")


def test_mjcf_override_errors(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ConfigError, match=r"sim\.mjcf_override .*bad\.xml.*expected an MJCF document"):
        build_scene(SimConfig(mjcf_override=str(bad)))
    with pytest.raises(ConfigError, match=r"sim\.mjcf_override: expected a readable MJCF file"):
        build_scene(SimConfig(mjcf_override=str(tmp_path / "missing.xml")))
    other = tmp_path / "other.xml"
    other.write_text("<mujoco><worldbody><geom type='sphere' size='0.1'/></worldbody></mujoco>")
    with pytest.raises(SimError, match=r"sim\.mjcf_override .*expected a joint named 'left/waist'"):
        build_scene(SimConfig(mjcf_override=str(other)))


def test_mjcf_override_roundtrip(tmp_path, scene):
    """The generated MJCF, written out and loaded as an override, gives the same world."""
    f = tmp_path / "scene.xml"
    f.write_text(scene.mjcf)
    sc = build_scene(dataclasses.replace(scene.cfg, mjcf_override=str(f)))
    assert sc.model.nq == scene.model.nq and sc.num_slots == scene.num_slots
    np.testing.assert_array_equal(sc.slot_qpos_adr, scene.slot_qpos_adr)


def test_physics_dt_must_divide_ctrl_dt():
    with pytest.raises(ConfigError, match=r"sim\.physics_dt: expected a divisor of sim\.ctrl_dt"):
        check_section(SimConfig(physics_dt=0.003), "sim")
