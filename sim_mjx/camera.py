"""The head camera: RGB-D and per-pixel object ids by ray casting, in pure JAX.

`render(scene, mjx_model, data, cfg)` images one env (vmap it, or call
`render_batch`, for many). Every pixel casts one ray from the head camera;
each ray is intersected in closed form with every rendered geom (plane,
sphere, capsule, cylinder, ellipsoid, box, convex mesh) in the geom's own
frame, the nearest hit wins, and its colour is shaded Lambert + ambient from
the geom's (or its material's) rgba and the model's first light.
Measured against `mjx.ray` vmapped over the same rays: see
docs/BENCHMARKS.md "World throughput" (this closed-form path also yields the
surface normal that shading needs, which `mjx.ray` does not return).

Segmentation codes (`seg`, int32):
  * 0 .. S-1: the object slot whose body owns the hit geom,
  * BACKGROUND (-1): nothing hit, or the static world (floor, table, walls),
  * LEFT_ARM (-2), RIGHT_ARM (-3): any geom on a body of that arm,
  * RECEPTACLE_CODES: "bin" -4, "box" -5, "tray" -6.
Depth is z-depth along the camera's optical axis in metres (MuJoCo's
convention), FAR where nothing is hit.

`impl="warp"` (MuJoCo Warp, `mjx.render_with_segmentation`) renders a whole
batch with the MJX batch renderer and maps its geom ids through the same code
table, so both paths agree on object ids.

Run `python -m sim_mjx.camera --grid docs/camera_grid.png` for a picture of
what the policy sees.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from arms_jax.plumbing.errors import ConfigError, SimError, did_you_mean
from arms_jax.plumbing.sections import check_section
from sim_mjx import precision, vec3

BACKGROUND = -1
LEFT_ARM = -2
RIGHT_ARM = -3
RECEPTACLE_CODES = {"bin": -4, "box": -5, "tray": -6}
FAR = 10.0            # depth (m) written where a ray hits nothing
RENDER_GROUPS = (0, 1, 2)  # geom groups the camera sees (MuJoCo's visible-by-default groups)
AMBIENT = 0.35
IMPLS = ("jax", "warp")

_G = mujoco.mjtGeom
_SUPPORTED = {int(_G.mjGEOM_PLANE), int(_G.mjGEOM_SPHERE), int(_G.mjGEOM_CAPSULE),
              int(_G.mjGEOM_ELLIPSOID), int(_G.mjGEOM_CYLINDER), int(_G.mjGEOM_BOX),
              int(_G.mjGEOM_MESH)}


# ----------------------------------------------------------------------------- static tables


def check_camera_config(cfg: Any, impl: str | None = None) -> str:
    """Validate the camera fields of `cfg` (a SimConfig); return the impl to use."""
    check_section(cfg, "sim")
    impl = cfg.impl if impl is None else impl
    if impl not in IMPLS:
        raise ConfigError(f"sim.impl: expected one of {', '.join(map(repr, IMPLS))}, got {impl!r}"
                          + did_you_mean(str(impl), IMPLS))
    return impl


def seg_codes(scene: Any) -> np.ndarray:
    """int32[ngeom]: the segmentation code of every geom of `scene.model` (see module doc)."""
    m = scene.model
    codes = np.full(m.ngeom, BACKGROUND, np.int32)
    body_code = np.full(m.nbody, BACKGROUND, np.int32)
    for name, code in RECEPTACLE_CODES.items():
        for b in range(m.nbody):
            bname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
            if bname == name or bname.startswith((name + "_", name + "/")):
                body_code[b] = code
        for g in range(m.ngeom):
            gname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if gname == name or gname.startswith((name + "_", name + "/")):
                codes[g] = code
    for arm, code in ((0, LEFT_ARM), (1, RIGHT_ARM)):
        # the whole kinematic tree the arm's collision geoms hang from, visual links included
        roots = np.unique(m.body_rootid[m.geom_bodyid[np.asarray(scene.arm_geoms[arm])]])
        body_code[np.isin(m.body_rootid, roots) & (np.arange(m.nbody) > 0)] = code
    for s, b in enumerate(np.asarray(scene.slot_body)):
        body_code[b] = s
    from_body = body_code[m.geom_bodyid]
    return np.where(from_body != BACKGROUND, from_body, codes).astype(np.int32)


@dataclasses.dataclass(frozen=True)
class _Tables:
    """Everything static about one (scene, resolution, fov): numpy, baked into the trace."""
    geoms: np.ndarray        # int[G] rendered geom ids
    types: np.ndarray        # int[G] their mjtGeom
    codes: np.ndarray        # int32[G] segmentation code per rendered geom
    all_codes: np.ndarray    # int32[ngeom] code per model geom (for the warp path)
    rays: np.ndarray         # f32[H*W,3] unit ray directions in the camera frame
    zscale: np.ndarray       # f32[H*W] z-depth per unit ray length
    light: np.ndarray        # f32[3] unit direction the light travels (world frame)
    face_n: np.ndarray       # f32[G,F,3] convex-mesh face normals (zeros for non-mesh)
    face_d: np.ndarray       # f32[G,F] face offsets (n . x <= d inside); -inf pads
    height: int
    width: int


def _ray_dirs(width: int, height: int, fovy_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays through pixel centres in MuJoCo's camera frame (x right, y up, looking along -z)."""
    half = np.tan(np.deg2rad(fovy_deg) / 2.0)
    ys = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * half
    xs = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * half * (width / height)
    x, y = np.meshgrid(xs, ys)
    v = np.stack([x, y, -np.ones_like(x)], -1).reshape(-1, 3)
    norm = np.linalg.norm(v, axis=-1)
    return (v / norm[:, None]).astype(np.float32), (1.0 / norm).astype(np.float32)


def _mesh_planes(m: mujoco.MjModel, mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Face planes (normal, offset) of the convex hull of one mesh, in the geom frame."""
    v0 = m.mesh_vertadr[mesh_id]
    verts = m.mesh_vert[v0:v0 + m.mesh_vertnum[mesh_id]].astype(np.float64)
    f0 = m.mesh_faceadr[mesh_id]
    faces = m.mesh_face[f0:f0 + m.mesh_facenum[mesh_id]]
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = np.cross(b - a, c - a)
    keep = np.linalg.norm(n, axis=-1) > 1e-12
    n = n[keep] / np.linalg.norm(n[keep], axis=-1, keepdims=True)
    centre = verts.mean(0)
    d = np.einsum("fi,fi->f", n, a[keep])
    flip = np.einsum("fi,i->f", n, centre) > d  # orient every normal outward
    n[flip], d[flip] = -n[flip], -d[flip]
    return n, d


_CACHE: dict[tuple, tuple[Any, _Tables]] = {}
_LOCK = threading.Lock()


def tables(scene: Any, cfg: Any) -> _Tables:
    """The static ray/geom tables for `scene` at `cfg`'s resolution and fov (cached)."""
    key = (id(scene), cfg.camera_width, cfg.camera_height, float(cfg.camera_fovy))
    with _LOCK:
        hit = _CACHE.get(key)
        if hit is not None and hit[0] is scene:
            return hit[1]
    m = scene.model
    group_ok = np.isin(m.geom_group, RENDER_GROUPS)
    geoms = np.nonzero(group_ok)[0]
    # grouped by type (stable: id order within a type), so each type's geoms are one slice
    geoms = geoms[np.argsort(m.geom_type[geoms], kind="stable")]
    bad = [g for g in geoms if int(m.geom_type[g]) not in _SUPPORTED]
    if bad:
        g = bad[0]
        raise SimError(f"camera: geom {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or g} has type "
                       f"{mujoco.mjtGeom(m.geom_type[g]).name}; expected a plane, sphere, capsule, "
                       "ellipsoid, cylinder, box or convex mesh")
    planes = [(_mesh_planes(m, m.geom_dataid[g]) if m.geom_type[g] == _G.mjGEOM_MESH
               else (np.zeros((0, 3)), np.zeros(0))) for g in geoms]
    nf = max([1] + [len(p[1]) for p in planes])
    face_n = np.zeros((len(geoms), nf, 3), np.float32)
    face_d = np.full((len(geoms), nf), -np.inf, np.float32)
    for i, (n, d) in enumerate(planes):
        face_n[i, :len(d)], face_d[i, :len(d)] = n, d
    rays, zscale = _ray_dirs(cfg.camera_width, cfg.camera_height, cfg.camera_fovy)
    light = np.array([0.3, 0.2, -1.0])
    if m.nlight > 0:
        light = np.asarray(m.light_dir[0], np.float64)
    light = (light / np.linalg.norm(light)).astype(np.float32)
    all_codes = seg_codes(scene)
    t = _Tables(geoms=geoms, types=m.geom_type[geoms].astype(np.int32), codes=all_codes[geoms],
                all_codes=all_codes, rays=rays, zscale=zscale, light=light, face_n=face_n,
                face_d=face_d, height=cfg.camera_height, width=cfg.camera_width)
    with _LOCK:
        _CACHE[key] = (scene, t)
    return t


# ----------------------------------------------------------------------------- ray-primitive hits
# Each takes the local-frame ray origin o and unit direction d as component tuples (sim_mjx.vec3;
# o per geom [1,G], d per ray and geom [R,G]) and the geom size s (tuple [1,G]), and returns the
# first positive hit distance [R,G] (inf on a miss or from inside). Component tuples keep the
# R x G work elementwise, so XLA fuses it instead of materialising [R,G,3] reductions.

_INF = jnp.inf


def _sphere_t(o, d, r):
    b = vec3.dot(o, d)
    c = vec3.dot(o, o) - r * r
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where((disc >= 0) & (t > 0) & (c > 0), t, _INF)


def _side_t(o, d, r, h):
    """Hit of the open cylinder x^2 + y^2 = r^2, |z| <= h."""
    a = d[0] * d[0] + d[1] * d[1]
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - r * r
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, 1e-12)
    z = o[2] + t * d[2]
    return jnp.where((disc >= 0) & (a > 1e-12) & (t > 0) & (jnp.abs(z) <= h) & (c > 0), t, _INF)


def _capsule_t(o, d, s):
    r, h = s[0], s[1]
    return jnp.minimum(_side_t(o, d, r, h), jnp.minimum(_sphere_t((o[0], o[1], o[2] - h), d, r),
                                                        _sphere_t((o[0], o[1], o[2] + h), d, r)))


def _cylinder_t(o, d, s):
    r, h = s[0], s[1]
    best = _side_t(o, d, r, h)
    dz = jnp.where(jnp.abs(d[2]) < 1e-12, 1e-12, d[2])
    for sgn in (1.0, -1.0):
        t = (sgn * h - o[2]) / dz
        x, y = o[0] + t * d[0], o[1] + t * d[1]
        ok = (t > 0) & (x * x + y * y <= r * r) & (sgn * o[2] > h)
        best = jnp.minimum(best, jnp.where(ok, t, _INF))
    return best


def _box_t(o, d, s):
    near, far = [], []
    for k in range(3):
        dd = jnp.where(jnp.abs(d[k]) < 1e-12, 1e-12, d[k])
        t1, t2 = (-s[k] - o[k]) / dd, (s[k] - o[k]) / dd
        near.append(jnp.minimum(t1, t2))
        far.append(jnp.maximum(t1, t2))
    tmin = jnp.maximum(jnp.maximum(near[0], near[1]), near[2])
    tmax = jnp.minimum(jnp.minimum(far[0], far[1]), far[2])
    return jnp.where((tmin <= tmax) & (tmin > 0), tmin, _INF)


def _ellipsoid_t(o, d, s):
    os_, ds = tuple(a / b for a, b in zip(o, s)), tuple(a / b for a, b in zip(d, s))
    a = vec3.dot(ds, ds)
    b = vec3.dot(os_, ds)
    c = vec3.dot(os_, os_) - 1.0
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    return jnp.where((disc >= 0) & (t > 0) & (c > 0), t, _INF)


def _plane_t(o, d, s):
    dz = jnp.where(jnp.abs(d[2]) < 1e-12, -1e-12, d[2])
    t = -o[2] / dz
    x, y = o[0] + t * d[0], o[1] + t * d[1]
    inside = ((s[0] <= 0) | (jnp.abs(x) <= s[0])) & ((s[1] <= 0) | (jnp.abs(y) <= s[1]))
    return jnp.where((o[2] > 0) & (d[2] < 0) & (t > 0) & inside, t, _INF)


def _mesh_t(o, d, fn, fd):
    """Convex hull as an intersection of half-spaces n.x <= off: fn (tuple [G,F]) and fd [G,F]
    constants, o tuple [1,G], d tuple [R,G]; the face axis F is reduced last."""
    o, d = vec3.lift(o, lambda x: x[..., None]), vec3.lift(d, lambda x: x[..., None])
    num = fd - vec3.dot(fn, o)                                     # >= 0 where o is inside that face
    den = vec3.dot(fn, d)
    valid = np.isfinite(fd)
    t = num / jnp.where(jnp.abs(den) < 1e-12, 1e-12, den)
    enter = vec3.max_last(jnp.where(valid & (den < 0), t, -_INF))
    leave = vec3.min_last(jnp.where(valid & (den > 0), t, _INF))
    parallel_out = vec3.max_last(valid & (jnp.abs(den) < 1e-12) & (num < 0))
    outside = vec3.max_last(valid & (num < 0))
    return jnp.where((enter <= leave) & (enter > 0) & outside & ~parallel_out, enter, _INF)


_T_FN = {int(_G.mjGEOM_SPHERE): lambda o, d, s: _sphere_t(o, d, s[0]),
         int(_G.mjGEOM_CAPSULE): _capsule_t, int(_G.mjGEOM_CYLINDER): _cylinder_t,
         int(_G.mjGEOM_BOX): _box_t, int(_G.mjGEOM_ELLIPSOID): _ellipsoid_t,
         int(_G.mjGEOM_PLANE): _plane_t}


def _nearest(t, first: int):
    """(min, argmin) of t [R,K] over K, the argmin as a geom index (the group starts at `first`)."""
    k = jnp.argmin(t, -1)
    return jnp.take_along_axis(t, k[:, None], -1)[:, 0], k.astype(jnp.int32) + first


def _merge(parts):
    """Tree-combine (t, index) pairs [R] keeping the smaller t, the lower index on ties (the
    result does not depend on the order of `parts`)."""
    while len(parts) > 1:
        nxt = []
        for k in range(0, len(parts) - 1, 2):
            (ta, ia), (tb, ib) = parts[k], parts[k + 1]
            a = (ta < tb) | ((ta == tb) & (ia <= ib))
            nxt.append((jnp.where(a, ta, tb), jnp.where(a, ia, ib)))
        if len(parts) % 2:
            nxt.append(parts[-1])
        parts = nxt
    return parts[0]


def _local_normal(p, typ, size, fn, fd):
    """Outward unit normal at local hit point p[R,3] on a geom of type typ[R]."""
    h = size[..., 1:2]
    n_sphere = p
    n_capsule = p - jnp.concatenate([jnp.zeros_like(p[..., :2]), jnp.clip(p[..., 2:3], -h, h)], -1)
    on_disk = jnp.abs(p[..., 2:3]) >= h - 1e-5 * jnp.maximum(h, 1e-3)
    n_cyl = jnp.where(on_disk, jnp.concatenate([jnp.zeros_like(p[..., :2]), jnp.sign(p[..., 2:3])], -1),
                      jnp.concatenate([p[..., :2], jnp.zeros_like(p[..., 2:3])], -1))
    q = jnp.abs(p) / jnp.maximum(size, 1e-9)
    axis = jax.nn.one_hot(jnp.argmax(q, -1), 3)
    n_box = axis * jnp.sign(p)
    n_ell = p / jnp.maximum(size * size, 1e-12)
    n_plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), p.shape)
    face = jnp.argmax(jnp.einsum("...fi,...i->...f", fn, p) - fd, -1)
    n_mesh = jnp.take_along_axis(fn, face[..., None, None], -2)[..., 0, :]
    t = typ[..., None]
    kinds = [int(k) for k in (_G.mjGEOM_SPHERE, _G.mjGEOM_CAPSULE, _G.mjGEOM_CYLINDER,
                              _G.mjGEOM_BOX, _G.mjGEOM_ELLIPSOID, _G.mjGEOM_PLANE)]
    n = jnp.select([t == k for k in kinds],
                   [n_sphere, n_capsule, n_cyl, n_box, n_ell, n_plane], n_mesh)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _albedo(mjx_model: Any, geoms: np.ndarray) -> jax.Array:
    """rgba[G,4] per rendered geom: its material's rgba when it has one, else its own."""
    matid = jnp.asarray(mjx_model.geom_matid)[geoms]
    geom_rgba = jnp.asarray(mjx_model.geom_rgba)[geoms]
    mat_rgba = jnp.asarray(mjx_model.mat_rgba)
    if mat_rgba.shape[0] == 0:
        return geom_rgba
    return jnp.where((matid >= 0)[:, None], mat_rgba[jnp.maximum(matid, 0)], geom_rgba)


# ----------------------------------------------------------------------------- render


def camera_pose(scene: Any, data: Any, cam: int) -> tuple[jax.Array, jax.Array]:
    """World position [3] and rotation [3,3] of camera `cam`.

    A fixed camera is placed from its body's pose (valid right after mjx.kinematics,
    which does not update cam_xpos); other modes read data.cam_xpos / cam_xmat.
    """
    m = scene.model
    if m.cam_mode[cam] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
        return data.cam_xpos[cam], data.cam_xmat[cam].reshape(3, 3)
    local = np.zeros(9)
    mujoco.mju_quat2Mat(local, m.cam_quat[cam])
    b = int(m.cam_bodyid[cam])
    body_mat = data.xmat[b].reshape(3, 3)
    return (data.xpos[b] + body_mat @ jnp.asarray(m.cam_pos[cam], jnp.float32),
            body_mat @ jnp.asarray(local.reshape(3, 3), jnp.float32))


def _render_jax(scene: Any, mjx_model: Any, data: Any, tb: _Tables, cam: int):
    geoms = tb.geoms
    xpos = data.geom_xpos[geoms]                       # [G,3]
    xmat = data.geom_xmat[geoms]                       # [G,3,3]
    size = jnp.asarray(mjx_model.geom_size)[geoms]     # [G,3]
    rgba = _albedo(mjx_model, geoms)                   # [G,4]
    visible = rgba[:, 3] > 0                           # alpha 0 hides a geom
    origin, cam_mat = camera_pose(scene, data, cam)
    rays_w = vec3.rotate(vec3.split_mat(cam_mat), vec3.split(jnp.asarray(tb.rays)))   # world, [R] each
    o_all = vec3.unrotate(vec3.split_mat(xmat), vec3.sub(vec3.split(origin), vec3.split(xpos)))   # [G]
    ray_col = vec3.lift(rays_w, lambda x: x[:, None])                                  # [R,1]
    rows = vec3.split_mat(xmat)
    parts = []
    for typ, fn in [*_T_FN.items(), (int(_G.mjGEOM_MESH), None)]:
        idx = np.nonzero(tb.types == typ)[0]
        if not idx.size:
            continue
        cut = slice(int(idx[0]), int(idx[-1]) + 1)          # contiguous: `tables` groups by type
        row = lambda v: tuple(c[cut][None] for c in v)  # noqa: E731  ([1,G_k]: this type's geoms)
        o_loc = row(o_all)
        d_loc = vec3.unrotate(tuple(row(r) for r in rows), ray_col)                   # [R,G_k]
        if fn is None:
            t = _mesh_t(o_loc, d_loc, tuple(tb.face_n[cut][..., k] for k in range(3)), tb.face_d[cut])
        else:
            t = fn(o_loc, d_loc, row(vec3.split(size)))
        parts.append(_nearest(jnp.where(visible[cut][None], t, _INF), cut.start))
    t_hit, hit = _merge(parts)                                      # [R]: nearest hit, geom index
    miss = ~jnp.isfinite(t_hit)
    t_safe = jnp.where(miss, 0.0, t_hit)
    d_hit = vec3.join(vec3.unrotate(vec3.split_mat(xmat[hit]), rays_w))
    p_loc = vec3.join(o_all)[hit] + t_safe[:, None] * d_hit
    n_loc = _local_normal(p_loc, jnp.asarray(tb.types)[hit], size[hit],
                          jnp.asarray(tb.face_n)[hit], jnp.asarray(tb.face_d)[hit])
    n_w = jnp.einsum("rij,rj->ri", xmat[hit], n_loc)
    lambert = jnp.maximum(0.0, -n_w @ jnp.asarray(tb.light))
    shade = AMBIENT + (1.0 - AMBIENT) * lambert
    col = jnp.where(miss[:, None], 0.0, rgba[hit, :3] * shade[:, None])
    rgb = jnp.clip(jnp.round(col * 255.0), 0, 255).astype(jnp.uint8)
    depth = jnp.where(miss, FAR, t_safe * jnp.asarray(tb.zscale)).astype(jnp.float16)
    seg = jnp.where(miss, BACKGROUND, jnp.asarray(tb.codes)[hit]).astype(jnp.int32)
    h, w = tb.height, tb.width
    return rgb.reshape(h, w, 3), depth.reshape(h, w), seg.reshape(h, w)


@precision.physics
def render(scene: Any, mjx_model: Any, data: Any, cfg: Any, *, impl: str | None = None):
    """One env's head-camera frame.

    Args: scene (sim_mjx.scene.Scene), mjx_model / data (mjx, one env, after
    kinematics), cfg (SimConfig: camera_width W, camera_height H, camera_fovy,
    impl). `impl` overrides cfg.impl.
    Returns: rgb u8[H,W,3], depth f16[H,W] (z-depth, metres; FAR on a miss),
    seg i32[H,W] (slot index or a negative code, see module doc).
    """
    impl = check_camera_config(cfg, impl)
    if impl == "warp":
        rgb, depth, seg = render_batch(scene, mjx_model, jax.tree.map(lambda x: x[None], data), cfg, impl="warp")
        return rgb[0], depth[0], seg[0]
    return _render_jax(scene, mjx_model, data, tables(scene, cfg), scene.head_cam)


@precision.physics
def render_batch(scene: Any, mjx_model: Any, data: Any, cfg: Any, *, impl: str | None = None):
    """Frames of a batch of envs: `data` has a leading axis B; returns [B,H,W,3], [B,H,W], [B,H,W]."""
    impl = check_camera_config(cfg, impl)
    if impl == "jax":
        tb = tables(scene, cfg)
        return jax.vmap(lambda d: _render_jax(scene, mjx_model, d, tb, scene.head_cam))(data)
    return _render_warp(scene, mjx_model, data, cfg)


# ----------------------------------------------------------------------------- warp path

_WARP_CTX: dict[tuple, tuple[Any, Any]] = {}


def warp_available() -> tuple[bool, str]:
    """(usable, reason): whether the MuJoCo Warp batch renderer can run here."""
    try:
        import warp as wp  # noqa: F401
        import mujoco.mjx.warp as mjxw
    except Exception as e:  # pragma: no cover - depends on the install
        return False, f"warp-lang not importable ({e})"
    if not mjxw.WARP_INSTALLED:
        return False, "mujoco.mjx.warp reports MuJoCo Warp not installed"
    if not any(d.platform == "gpu" for d in jax.devices()):
        return False, "the MJX batch renderer needs an NVIDIA GPU under JAX"
    return True, ""


def _render_warp(scene: Any, mjx_model: Any, data: Any, cfg: Any):
    from mujoco import mjx
    ok, why = warp_available()
    if not ok:
        raise SimError(f"sim.impl='warp' camera: {why}")
    nworld = int(data.qpos.shape[0])
    key = (id(scene), nworld, cfg.camera_width, cfg.camera_height, float(cfg.camera_fovy))
    hit = _WARP_CTX.get(key)
    if hit is None or hit[0] is not scene:
        m = scene.model
        m_cam = mujoco.MjModel.from_xml_string(scene.mjcf) if getattr(scene, "mjcf", None) else m
        m_cam.cam_fovy[:] = m.cam_fovy
        m_cam.cam_fovy[scene.head_cam] = cfg.camera_fovy  # same intrinsics as the JAX path
        ctx = mjx.create_render_context(
            m_cam, nworld=nworld, cam_res=(cfg.camera_width, cfg.camera_height),
            render_rgb=True, render_depth=True, render_seg=True, use_textures=False,
            use_shadows=False, enabled_geom_groups=list(RENDER_GROUPS), cam_active=[scene.head_cam])
        _WARP_CTX[key] = hit = (scene, ctx)
    ctx = hit[1]
    rgb_p, depth_p, seg_p, _ = mjx.render_with_segmentation(mjx_model, data, ctx)
    cam = scene.head_cam
    rgb = mjx.get_rgb(ctx, cam, rgb_p)
    depth = mjx.get_depth(ctx, cam, depth_p, FAR)[..., 0] * FAR
    gid = mjx.get_segmentation(ctx, cam, seg_p)
    codes = jnp.asarray(tb_codes := tables(scene, cfg).all_codes)
    seg = jnp.where(gid >= 0, codes[jnp.clip(gid, 0, tb_codes.shape[0] - 1)], BACKGROUND)
    depth = jnp.where(gid >= 0, depth, FAR)
    return ((jnp.clip(jnp.round(rgb * 255), 0, 255)).astype(jnp.uint8), depth.astype(jnp.float16),
            seg.astype(jnp.int32))


# ----------------------------------------------------------------------------- picture for readers


def save_grid(path: str, frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], titles: list[str]) -> None:
    """A PNG with one column per frame: rgb, depth (m), segmentation codes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arms_jax.plumbing.rundir import atomic_write_bytes
    import io

    n = len(frames)
    fig, ax = plt.subplots(3, n, figsize=(2.4 * n, 7.4), squeeze=False)
    for j, ((rgb, depth, seg), title) in enumerate(zip(frames, titles)):
        ax[0, j].imshow(rgb, interpolation="nearest")
        ax[0, j].set_title(title, fontsize=8)
        im = ax[1, j].imshow(np.asarray(depth, np.float32), cmap="viridis_r", interpolation="nearest",
                             vmin=0.0, vmax=float(np.max(np.where(depth < FAR, depth, 0.0))) + 1e-3)
        fig.colorbar(im, ax=ax[1, j], fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
        im = ax[2, j].imshow(seg, cmap="tab20", interpolation="nearest", vmin=-6, vmax=13)
        fig.colorbar(im, ax=ax[2, j], fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
        for i in range(3):
            ax[i, j].set_xticks([])
            ax[i, j].set_yticks([])
    ax[0, 0].set_ylabel("rgb")
    ax[1, 0].set_ylabel("depth (m)")
    ax[2, 0].set_ylabel("seg: slot / -1 bg / -2,-3 arms / -4.. recept.")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def demo_frames(seed: int = 0, cfg: Any = None) -> tuple[list, list[str]]:
    """Frames of the real scene for readers: objects on the table, arms at a few poses.

    Poses are set directly (forward kinematics, no physics), so this is quick on a CPU.
    Returns ([(rgb, depth, seg)], [title]).
    """
    from mujoco import mjx

    from sim_mjx import objects
    from sim_mjx.config import SimConfig
    from sim_mjx.scene import build_scene, slot_model

    cfg = cfg or SimConfig(num_slots=4)
    scene = build_scene(cfg)
    rng = np.random.default_rng(seed)
    base = scene.home_qpos()
    spots = np.array([[-0.15, 0.30], [0.0, 0.25], [0.14, 0.32], [0.02, 0.40]])
    poses = {"home": scene.home_qpos14,
             "left reaches": np.array([-0.5, 0.3, 0.3, 0.0, 1.0, 0.0, 1.0, *scene.home_qpos14[7:]]),
             "both reach in": np.array([-0.7, 0.4, 0.2, 0.0, 1.1, 0.0, 0.0, 0.7, 0.4, 0.2, 0.0, 1.1, 0.0, 0.0])}
    frames, titles = [], []
    mx = scene.mjx_model("jax")
    kin = jax.jit(lambda mm, q: mjx.kinematics(mm, mjx.make_data(mm).replace(qpos=q)))
    fn = jax.jit(lambda mm, d: render(scene, mm, d, cfg, impl="jax"))
    for k, (title, q14) in enumerate(list(poses.items()) + [("other objects", scene.home_qpos14)]):
        q = base.copy()
        classes = np.array([rng.choice(scene.slot_classes(s)) for s in range(scene.num_slots)])
        for a in range(2):
            q[scene.arm_qpos_adr[a]] = q14[7 * a:7 * a + 6]
            q[scene.gripper_qpos_adr[a]] = q14[7 * a + 6] * scene.finger_travel
        for s in range(scene.num_slots):
            c = objects.CLASSES[int(classes[s])]
            xy = spots[s] + rng.uniform(-0.03, 0.03, 2)
            q[scene.slot_qpos_adr[s]:scene.slot_qpos_adr[s] + 7] = [*xy, c.rest_half_height, *c.rest_quat]
        mm = slot_model(scene, mx, jnp.asarray(classes))
        d = kin(mm, jnp.asarray(q, jnp.float32))
        frames.append(tuple(np.asarray(x) for x in fn(mm, d)))
        titles.append(f"{title}: " + ", ".join(objects.CLASSES[int(c)].name for c in classes))
    return frames, titles


def main(argv: list[str] | None = None) -> int:
    """`python -m sim_mjx.camera --grid PATH`: render a few states of the real scene to a PNG."""
    p = argparse.ArgumentParser(prog="python -m sim_mjx.camera", description=main.__doc__)
    p.add_argument("--grid", required=True, help="output PNG path")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    frames, titles = demo_frames(args.seed)
    save_grid(args.grid, frames, [t.replace(": ", ":\n", 1) for t in titles])
    print(f"wrote {args.grid}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
