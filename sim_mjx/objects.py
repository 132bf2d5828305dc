"""The object library: household items the person places on the table.

Every class is one collision geom whose kind is MJX-JAX safe (sphere, capsule,
box, or a convex hull of at most 32 vertices built with trimesh). Appearance is
that geom itself (shape, size, colour), so two objects of the same class are
indistinguishable and two classes always differ in shape, size or colour.

A scene allocates a few object *slots* (free bodies). MJX cannot change a
geom's type per environment, so each slot has a fixed kind and hosts only the
classes of that kind; size, colour, mass and inertia are per-environment model
fields (see `sim_mjx.scene.slot_model`). Hull classes share one mesh (the cup
lathe below) because a mesh's vertices are compiled into the model.

Mass properties come from trimesh (solid of uniform density scaled to the
class mass), about the geom's centre, which is also the body origin.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from arms_jax.plumbing.errors import ConfigError, did_you_mean

KINDS = ("sphere", "capsule", "box", "hull")

# The cup lathe shared by all hull classes: two rings of CUP_RINGS points (the
# default of sim.cup_sides), bottom radius 3.0 cm, top radius 4.0 cm, height 9 cm
# (24 vertices <= 32).
CUP_RINGS = 12
CUP_BOTTOM_R, CUP_TOP_R, CUP_HEIGHT = 0.030, 0.040, 0.090


@dataclasses.dataclass(frozen=True)
class ObjectClass:
    """One object class.

    size: MuJoCo geom size (sphere (r,0,0); capsule (r, half_length, 0); box
      half extents; hull: the cup mesh's half extents, informational only).
    rest_quat: (w,x,y,z) body orientation for a stable resting pose on a flat
      surface (capsules lie along the world x axis).
    rest_half_height: height of the body origin above the surface in that pose.
    grasp_width: object width across the fingers when grasped from above in the
      rest pose with the fingers closing along world y (m).
    """
    name: str
    category: str
    kind: str
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    mass: float

    @property
    def rest_quat(self) -> tuple[float, float, float, float]:
        if self.kind == "capsule":  # rotate local z onto world x: 90 deg about y
            h = float(np.sqrt(0.5))
            return (h, 0.0, h, 0.0)
        return (1.0, 0.0, 0.0, 0.0)

    @property
    def rest_half_height(self) -> float:
        if self.kind in ("sphere", "capsule"):
            return self.size[0]
        if self.kind == "box":
            return self.size[2]
        # hull origin is its centre of mass, whose height does not depend on the sides (every
        # cross-section is the same regular polygon, scaled), so neither does this
        return float(-cup_vertices()[:, 2].min())

    @property
    def grasp_width(self) -> float:
        if self.kind in ("sphere", "capsule"):
            return 2 * self.size[0]
        if self.kind == "box":
            return 2 * self.size[1]
        return 2 * CUP_BOTTOM_R + (CUP_TOP_R - CUP_BOTTOM_R)  # mid-height diameter

    @property
    def inertia(self) -> np.ndarray:
        """Principal moments of inertia [3] about the body origin (kg m^2), the default cup hull."""
        return _mass_properties(self.kind, self.size, self.mass, CUP_RINGS)


def _rgba(r: int, g: int, b: int) -> tuple[float, float, float, float]:
    return (r / 255.0, g / 255.0, b / 255.0, 1.0)


CLASSES: tuple[ObjectClass, ...] = (
    # spheres
    ObjectClass("apple", "fruit", "sphere", (0.040, 0.0, 0.0), _rgba(200, 20, 30), 0.18),
    ObjectClass("orange", "fruit", "sphere", (0.037, 0.0, 0.0), _rgba(255, 140, 0), 0.16),
    ObjectClass("lime", "fruit", "sphere", (0.026, 0.0, 0.0), _rgba(90, 200, 40), 0.07),
    ObjectClass("plum", "fruit", "sphere", (0.030, 0.0, 0.0), _rgba(110, 30, 120), 0.08),
    ObjectClass("tennis_ball", "toy", "sphere", (0.033, 0.0, 0.0), _rgba(215, 240, 60), 0.06),
    # capsules
    ObjectClass("banana", "fruit", "capsule", (0.018, 0.060, 0.0), _rgba(250, 220, 50), 0.12),
    ObjectClass("carrot", "vegetable", "capsule", (0.014, 0.055, 0.0), _rgba(240, 110, 20), 0.07),
    ObjectClass("cucumber", "vegetable", "capsule", (0.021, 0.055, 0.0), _rgba(30, 110, 40), 0.20),
    ObjectClass("soda_can", "can", "capsule", (0.032, 0.030, 0.0), _rgba(190, 195, 205), 0.25),
    ObjectClass("marker", "tool", "capsule", (0.009, 0.055, 0.0), _rgba(20, 20, 20), 0.02),
    # boxes
    ObjectClass("red_block", "block", "box", (0.025, 0.025, 0.025), _rgba(230, 40, 40), 0.10),
    ObjectClass("blue_block", "block", "box", (0.020, 0.020, 0.035), _rgba(40, 70, 230), 0.09),
    ObjectClass("milk_carton", "carton", "box", (0.030, 0.030, 0.060), _rgba(245, 245, 240), 0.25),
    ObjectClass("sponge", "cleaning", "box", (0.045, 0.030, 0.015), _rgba(255, 230, 90), 0.03),
    ObjectClass("juice_box", "carton", "box", (0.022, 0.016, 0.040), _rgba(150, 60, 200), 0.15),
    # convex hulls (shared cup mesh)
    ObjectClass("mug", "cup", "hull", (CUP_TOP_R, CUP_TOP_R, CUP_HEIGHT / 2), _rgba(180, 40, 60), 0.25),
    ObjectClass("paper_cup", "cup", "hull", (CUP_TOP_R, CUP_TOP_R, CUP_HEIGHT / 2), _rgba(235, 225, 200), 0.04),
)

CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES)


def class_id(name: str) -> int:
    """Index of the class called `name` in CLASSES; ConfigError naming the choices otherwise."""
    if name not in CLASS_NAMES:
        raise ConfigError(f"object class: expected one of {', '.join(CLASS_NAMES)}, got {name!r}"
                          + did_you_mean(name, CLASS_NAMES))
    return CLASS_NAMES.index(name)


def class_ids_of_kind(kind: str) -> np.ndarray:
    """int32 ids of every class of geom `kind`."""
    if kind not in KINDS:
        raise ConfigError(f"object kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    return np.array([i for i, c in enumerate(CLASSES) if c.kind == kind], np.int32)


@functools.lru_cache(maxsize=None)
def cup_vertices(sides: int = CUP_RINGS) -> np.ndarray:
    """[2 * sides, 3] float64 vertices of the cup hull (a frustum of a regular `sides`-gon, the
    corners on the lathe's circles), centred on its centre of mass."""
    if not 3 <= sides <= 16:
        raise ConfigError(f"sim.cup_sides: expected 3..16 (the hull's 2 x sides vertices <= 32), got {sides}")
    ang = np.arange(sides) * 2 * np.pi / sides
    rings = [np.stack([r * np.cos(ang), r * np.sin(ang), np.full_like(ang, z)], -1)
             for r, z in ((CUP_BOTTOM_R, 0.0), (CUP_TOP_R, CUP_HEIGHT))]
    hull = trimesh.convex.convex_hull(np.concatenate(rings))
    return np.asarray(hull.vertices - hull.center_mass)


def _trimesh_of(kind: str, size: tuple[float, float, float], sides: int) -> trimesh.Trimesh:
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=3, radius=size[0])
    if kind == "capsule":
        return trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[16, 16])
    if kind == "box":
        return trimesh.creation.box(extents=2 * np.asarray(size))
    return trimesh.convex.convex_hull(cup_vertices(sides))


@functools.lru_cache(maxsize=None)
def _mass_properties(kind: str, size: tuple[float, float, float], mass: float, sides: int) -> np.ndarray:
    mesh = _trimesh_of(kind, size, sides)
    mesh.density = mass / mesh.volume
    moments = np.linalg.eigvalsh(mesh.moment_inertia)
    # trimesh's principal axes of a symmetric solid are the geom axes; sort them so
    # that the moments line up with x, y, z of the geom frame.
    diag = np.diag(mesh.moment_inertia)
    return diag if np.allclose(np.sort(diag), moments, rtol=1e-6, atol=1e-12) else moments


def class_table(cup_sides: int = CUP_RINGS) -> dict[str, np.ndarray]:
    """Per-class arrays for batched model fields: size [C,3], rgba [C,4], mass [C], inertia [C,3], kind [C].

    cup_sides: the cup hull's sides (sim.cup_sides), which the hull classes' inertia follows."""
    return {
        "size": np.array([c.size for c in CLASSES], np.float32),
        "rgba": np.array([c.rgba for c in CLASSES], np.float32),
        "mass": np.array([c.mass for c in CLASSES], np.float32),
        "inertia": np.array([_mass_properties(c.kind, c.size, c.mass, cup_sides) for c in CLASSES], np.float32),
        "kind": np.array([KINDS.index(c.kind) for c in CLASSES], np.int32),
        "rest_half_height": np.array([c.rest_half_height for c in CLASSES], np.float32),
        "rest_quat": np.array([c.rest_quat for c in CLASSES], np.float32),
    }


def rest_heights(slot_class) -> jax.Array:
    """f32[S]: resting centre height above the table of each slot's class (slot_class i32[S])."""
    return jnp.asarray(class_table()["rest_half_height"])[slot_class]
