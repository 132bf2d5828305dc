"""World facts read off the physics state: where each object is and who holds it.

These are what *physically* happened, used by the oracle to resolve tasks, by
the dataset for labels and by evaluation for the rollout log — never a
policy's own claims. One env, unbatched (vmap for a batch).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sim_mjx import language

HOLD_RADIUS = 0.06     # object centre within this distance of a pinch point (m) ...
HOLD_LIFT = 0.01       # ... and lifted this much above its resting height counts as held
RIM_SLACK = 0.03       # an object whose centre is below the rim + this is inside a receptacle (or, if
                       # taller, whose bottom at rest is below the rim: see `containment`)


def receptacle_boxes(scene) -> tuple[np.ndarray, np.ndarray]:
    """(centre [R,3], half extents [R,3]) of each receptacle's inner volume, in `language.RECEPTACLES` order."""
    pos = np.array([scene.receptacles[n].pos for n in language.RECEPTACLES], np.float32)
    half = np.array([scene.receptacles[n].half_size for n in language.RECEPTACLES], np.float32)
    return pos, half


def object_positions(scene, data) -> jax.Array:
    """f32[S,3] centre of each slot's body."""
    return data.xpos[jnp.asarray(scene.slot_body)]


def containment(scene, data, present: jax.Array, rest_height: jax.Array | None = None) -> jax.Array:
    """i32[S]: receptacle index each present slot's object rests in, -1 for none (table, hand, absent).

    Inside = centre within the inner xy extents and centre below the rim + max(RIM_SLACK, the
    class's resting half height). The second term is for objects taller than the slack: a
    12 cm carton standing on the floor of the 2.4 cm-deep tray has its centre 3.6 cm above the
    rim, yet it is in the tray; an object carried over a receptacle has its bottom at least the
    expert's release clearance above the rim, so its centre is above both bounds.
    rest_height: f32[S] resting centre height above the table of each slot's class (as for
    `held_by`); None counts every object as RIM_SLACK tall.
    """
    pos = object_positions(scene, data)
    c, h = (jnp.asarray(a) for a in receptacle_boxes(scene))
    inside_xy = jnp.all(jnp.abs(pos[:, None, :2] - c[None, :, :2]) <= h[None, :, :2], axis=-1)   # [S,R]
    slack = RIM_SLACK if rest_height is None else jnp.maximum(RIM_SLACK, rest_height)[:, None]
    below_rim = pos[:, None, 2] <= (c[None, :, 2] + h[None, :, 2] + slack)
    inside = inside_xy & below_rim & present[:, None]
    return jnp.where(inside.any(-1), jnp.argmax(inside, -1), -1).astype(jnp.int32)


def pinch_points(scene, data) -> jax.Array:
    """f32[2,3] world position of each gripper's pinch point."""
    return data.site_xpos[jnp.asarray(scene.ee_site)]


def held_by(scene, data, present: jax.Array, rest_height: jax.Array, gripper: jax.Array) -> jax.Array:
    """i32[S]: arm (0 left, 1 right) holding each slot's object, -1 for none.

    Held = centre within HOLD_RADIUS of the arm's pinch point, lifted HOLD_LIFT
    above its resting height, and that arm's gripper not open (`gripper` [2],
    normalised 0 closed .. 1 open, below 0.9).
    rest_height: f32[S] resting centre height of each slot's class.
    """
    pos = object_positions(scene, data)
    pinch = pinch_points(scene, data)
    near = jnp.linalg.norm(pos[:, None] - pinch[None], axis=-1) < HOLD_RADIUS              # [S,2]
    lifted = pos[:, 2] > rest_height + scene.table_height + HOLD_LIFT
    closed = gripper < 0.9
    held = near & lifted[:, None] & closed[None] & present[:, None]
    return jnp.where(held.any(-1), jnp.argmax(held, -1), -1).astype(jnp.int32)


def arm_speed(scene, data, prev_pinch: jax.Array) -> jax.Array:
    """f32[2] pinch-point speed (m/s) from the previous tick's pinch points [2,3] (NaN: unknown, speed 0)."""
    v = jnp.linalg.norm(pinch_points(scene, data) - prev_pinch, axis=-1) / scene.dt
    return jnp.where(jnp.isfinite(v), v, 0.0)
