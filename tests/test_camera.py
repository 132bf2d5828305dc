"""Head camera: ray-cast images checked against MuJoCo C's mj_multiRay, closed-form shading, errors."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from arms_jax.plumbing.errors import ConfigError
from sim_mjx import camera, objects
from sim_mjx.config import SimConfig
from sim_mjx.scene import build_scene, slot_model
from tests.toy_dual_arm import toy_scene

CFG = SimConfig(num_slots=4, camera_width=48, camera_height=40, camera_fovy=70.0)


def _c_reference(scene, d, cfg):
    """Per-pixel (code, z-depth) from MuJoCo C ray casting (float64) through the same pixel rays."""
    m = scene.model
    tb = camera.tables(scene, cfg)
    vec = (tb.rays.astype(np.float64) @ d.cam_xmat[scene.head_cam].reshape(3, 3).T).ravel()
    n = tb.rays.shape[0]
    gid, dist = np.zeros(n, np.int32), np.zeros(n)
    groups = np.array([1 if g in camera.RENDER_GROUPS else 0 for g in range(6)], np.uint8)
    mujoco.mj_multiRay(m, d, d.cam_xpos[scene.head_cam], vec, groups, 1, -1, gid, dist, None, n, 100.0)
    code = np.where(gid >= 0, camera.seg_codes(scene)[np.maximum(gid, 0)], camera.BACKGROUND)
    return code, np.where(gid >= 0, dist * tb.zscale, camera.FAR)


def _check_against_c(scene, mjx_model, d, cfg):
    dx = mjx.put_data(scene.model, d)
    rgb, depth, seg = jax.jit(lambda mm, dd: camera.render(scene, mm, dd, cfg))(mjx_model, dx)
    assert rgb.shape == (cfg.camera_height, cfg.camera_width, 3) and rgb.dtype == jnp.uint8
    assert depth.dtype == jnp.float16 and seg.dtype == jnp.int32
    code, zref = _c_reference(scene, d, cfg)
    seg, depth = np.asarray(seg).ravel(), np.asarray(depth, np.float32).ravel()
    assert (seg == code).mean() >= 0.995, f"seg agreement {(seg == code).mean():.4f}"
    same = seg == code
    np.testing.assert_allclose(depth[same], zref[same], rtol=2e-3, atol=1e-3)  # f16 storage
    return np.asarray(rgb), seg


@pytest.fixture(scope="module")
def real():
    scene = build_scene(CFG)
    m = scene.model
    d = mujoco.MjData(m)
    q = scene.home_qpos()
    classes = np.array([scene.slot_classes(s)[0] for s in range(scene.num_slots)])
    for s, xy in enumerate([(-0.12, 0.30), (0.0, 0.25), (0.12, 0.32), (0.02, 0.42)]):
        c = objects.CLASSES[int(classes[s])]
        q[scene.slot_qpos_adr[s]:scene.slot_qpos_adr[s] + 7] = [*xy, c.rest_half_height, *c.rest_quat]
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    return scene, d, slot_model(scene, scene.mjx_model("jax"), jnp.asarray(classes))


def test_real_scene_matches_mujoco_ray_casting(real):
    scene, d, mm = real
    _, seg = _check_against_c(scene, mm, d, CFG)
    # every placed object, both arms and a receptacle are in view
    for code in [0, 1, 2, 3, camera.LEFT_ARM, camera.RIGHT_ARM, camera.RECEPTACLE_CODES["bin"]]:
        assert (seg == code).any(), code


def test_toy_scene_all_geom_kinds_match_mujoco():
    """Cylinder, ellipsoid, convex mesh, box, sphere, capsule, plane: ids and depth vs MuJoCo C."""
    scene = toy_scene()
    d = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, d)
    cfg = dataclasses.replace(CFG, camera_width=64, camera_height=64, camera_fovy=60.0)
    _, seg = _check_against_c(scene, mjx.put_model(scene.model), d, cfg)
    assert set(range(5)) <= set(seg.tolist())


def test_lambert_shading_closed_form(real):
    """The table faces the overhead light straight on: colour = albedo (ambient + diffuse * 1)."""
    scene, d, mm = real
    rgb, seg = _check_against_c(scene, mm, d, CFG)
    code, z = _c_reference(scene, d, CFG)
    m = scene.model
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_plane")
    albedo = m.mat_rgba[m.geom_matid[table], :3]
    cos = -np.asarray(m.light_dir[0]) @ np.array([0.0, 0.0, 1.0])
    expect = np.round(255 * albedo * (camera.AMBIENT + (1 - camera.AMBIENT) * cos))
    corner = rgb.reshape(-1, 3)[-1]  # bottom-right pixel sees the bare table
    assert seg[-1] == camera.BACKGROUND
    np.testing.assert_allclose(corner, expect, atol=1)


def test_batch_equals_single(real):
    scene, d, mm = real
    dx = mjx.put_data(scene.model, d)
    d2 = jax.tree.map(lambda x: jnp.stack([x, x]), dx)
    rgb_b, depth_b, seg_b = jax.jit(lambda m, dd: camera.render_batch(scene, m, dd, CFG))(mm, d2)
    rgb, depth, seg = jax.jit(lambda m, dd: camera.render(scene, m, dd, CFG))(mm, dx)
    assert rgb_b.shape == (2,) + rgb.shape
    np.testing.assert_array_equal(seg_b[1], seg)
    np.testing.assert_array_equal(rgb_b[0], rgb)


@pytest.mark.parametrize("field,value,match", [
    ("camera_width", 0, "sim.camera_width"), ("camera_height", 0, "sim.camera_height"),
    ("camera_fovy", 0.0, "sim.camera_fovy"), ("camera_fovy", 180.0, "sim.camera_fovy"),
    ("impl", "wrap", "sim.impl")])
def test_bad_config_names_field(real, field, value, match):
    scene, d, mm = real
    cfg = dataclasses.replace(CFG, **{field: value})
    with pytest.raises(ConfigError, match=match):
        camera.render(scene, mm, mjx.put_data(scene.model, d), cfg)


def test_unknown_impl_argument(real):
    scene, d, mm = real
    with pytest.raises(ConfigError, match="sim.impl.*'warp'"):
        camera.render(scene, mm, mjx.put_data(scene.model, d), CFG, impl="opengl")


def test_warp_renderer_agrees_on_object_ids(real):
    ok, why = camera.warp_available()
    if not ok:
        pytest.skip(why)
    scene, d, _ = real
    cfg = dataclasses.replace(CFG, impl="warp")
    classes = jnp.asarray([scene.slot_classes(s)[0] for s in range(scene.num_slots)])
    mw = slot_model(scene, scene.mjx_model("warp"), classes)
    dw = mjx.put_data(scene.model, d, impl="warp")
    dw = jax.tree.map(lambda x: x[None], dw)
    _, _, seg_w = camera.render_batch(scene, mw, dw, cfg)
    _, _, seg_j = camera.render(scene, slot_model(scene, scene.mjx_model("jax"), classes),
                                mjx.put_data(scene.model, d), CFG)
    assert (np.asarray(seg_w[0]) == np.asarray(seg_j)).mean() >= 0.99
