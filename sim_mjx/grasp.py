"""Where the fingers go down: a grasp whose open fingers clear the objects beside the target.

The expert's default grasp closes the fingers from full open (a 10 cm gap, for the
widest classes) across the object's narrow side. Beside another object, e.g. two
bananas stowed side by side in the bin, a finger pad then lands on the neighbour
and the hand stops centimetres above its target. So before every grasp the expert
scores the default against alternatives and keeps the default whenever its pads
clear every other object by `CLEAR`:

* the opening pre-shaped to the object's width across the fingers plus `MARGIN`
  per side (instead of full open);
* for round objects (sphere, cup) the finger line turned in 30 degree steps;
* for elongated ones (capsule, box) the grasp point moved half the long axis's
  half length along it, either way.

Each object's horizontal footprint is a segment with a radius (a sphere: a point;
a capsule: its axis; a box: its longest horizontal half axis, with the next one
as radius; a cup: its rim radius), and a finger pad a disc of its half width at
its centre; objects centred `ABOVE` over the target's top (in the other hand,
parked) are not counted. Pure functions of one env (vmap over envs); no Python control flow
on traced values.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sim_mjx import objects

CLEAR = 0.003     # m of pad clearance that keeps the default grasp
MARGIN = 0.012    # m between a pre-shaped pad's inner face and the object, per side
ABOVE = 0.08      # m: objects centred this far above the target's top are not in the fingers' way
TURNS = np.deg2rad(np.arange(0, 180, 30))        # finger-line turns tried for round objects
SHIFTS = (0.0, 0.5, -0.5)                        # grasp-point moves, in long-axis half lengths


def footprints(kind: jax.Array, pos: jax.Array, rot: jax.Array, size: jax.Array, cup_radius: float):
    """Horizontal footprints of S objects: (centre [S,2], half axis [S,2], radius [S]).

    kind [S] index into objects.KINDS; pos [S,3]; rot [S,3,3] body frames (columns = local axes);
    size [S,3] geom sizes. The footprint is the segment centre +/- half axis, thickened by radius.
    """
    kinds = objects.KINDS
    axes = jnp.swapaxes(rot[:, :2, :], 1, 2) * size[:, :, None]        # [S,3,2] local axes in xy, scaled
    lens = jnp.linalg.norm(axes, axis=-1)                                # [S,3]
    k = jnp.argmax(lens, axis=-1)
    longest = jnp.sum(jnp.where((jnp.arange(3) == k[:, None])[..., None], axes, 0.0), axis=1)
    second = jnp.max(jnp.where(jnp.arange(3) == k[:, None], -1.0, lens), axis=-1)   # the next longest
    cap_axis = rot[:, :2, 2] * size[:, 1:2]                              # capsule: half length along local z
    is_ = lambda name: kind == kinds.index(name)                        # noqa: E731
    half = jnp.where(is_("capsule")[:, None], cap_axis, jnp.where(is_("box")[:, None], longest, 0.0))
    radius = jnp.select([is_("capsule"), is_("box"), is_("hull")], [size[:, 0], second, cup_radius], size[:, 0])
    return pos[:, :2], half, radius


def _segment_distance(p: jax.Array, centre: jax.Array, half: jax.Array) -> jax.Array:
    """[..., S] distance from points p [..., 2] to the segments centre [S,2] +/- half [S,2]."""
    d = p[..., None, :] - centre
    h2 = jnp.sum(half * half, axis=-1)
    t = jnp.clip(jnp.sum(d * half, axis=-1) / jnp.maximum(h2, 1e-12), -1.0, 1.0)
    return jnp.linalg.norm(d - t[..., None] * half, axis=-1)


def clearance(grasp_xy, spread, opening, others, skip, pad_offset, pad_radius) -> jax.Array:
    """Least gap (m) between the two open finger pads and the other objects' footprints.

    grasp_xy [..., 2]: pinch points; spread [..., 2]: unit finger closing directions; opening [...]:
    each finger's travel from closed (m); others: footprints(...) of all slots; skip [S] bool: slots
    to ignore (the target itself). pad_offset: pad centre beyond the finger travel; pad_radius: its
    half width. Returns [...] (one gap per grasp).
    """
    centre, half, radius = others
    reach = (jnp.asarray(opening) + pad_offset)[..., None, None] * jnp.stack([spread, -spread], axis=-2)
    pads = grasp_xy[..., None, :] + reach                                # [..., 2 pads, 2]
    gap = _segment_distance(pads, centre, half) - radius - pad_radius    # [..., 2, S]
    return jnp.min(jnp.where(skip, jnp.inf, gap), axis=(-2, -1))


def choose(kind, pos, spread, half_axis, half_across, others, skip, full_open, pad_offset, pad_radius):
    """The grasp to use: (grasp point [3], spread [3], opening in m).

    kind: the target's index into objects.KINDS; pos [3] its centre; spread [3] the default finger
    direction (horizontal unit); half_axis [2] its long horizontal half axis (zeros if round);
    half_across: its half width across `spread`; others / skip: as `clearance`; full_open: the
    fingers' full travel. The default (pos, spread, full_open) unless its clearance is under CLEAR;
    then the candidate with the most clearance (the default among them).
    """
    kinds = objects.KINDS
    round_ = (kind == kinds.index("sphere")) | (kind == kinds.index("hull"))
    # a move along the long axis only where the fingers close across it (not a near-square box
    # taken along its longer side: the pads would move onto the object itself)
    across_axis = jnp.abs(spread[:2] @ half_axis) < 0.5 * jnp.linalg.norm(half_axis)
    narrow = jnp.clip(half_across + MARGIN, 0.005, full_open)
    # One set of candidates for both kinds, each at full and at the narrow opening: candidate i
    # turns a round object's finger line by TURNS[i], or moves an elongated object's grasp by
    # SHIFTS[i] (the default where that list is shorter).
    n = len(TURNS)
    shifts = np.zeros(n)
    shifts[:len(SHIFTS)] = SHIFTS
    turn = jnp.where(round_, jnp.asarray(TURNS), 0.0)                    # [n]
    c, s = jnp.cos(turn), jnp.sin(turn)
    sp = jnp.stack([c * spread[0] - s * spread[1], s * spread[0] + c * spread[1]], axis=-1)   # [n,2]
    xy = pos[:2] + jnp.where(round_, 0.0, jnp.asarray(shifts))[:, None] * half_axis          # [n,2]
    ok = round_ | (jnp.asarray(shifts) == 0.0) | across_axis                                 # [n]
    opening = jnp.stack([jnp.full((n,), full_open), jnp.full((n,), narrow)], axis=1)       # [n,2]
    gaps = clearance(xy[:, None], sp[:, None], opening, others, skip, pad_offset, pad_radius)   # [n,2]
    gaps = jnp.where(ok[:, None], gaps, -jnp.inf).reshape(-1)            # candidate-major, full first
    best = jnp.where(gaps[0] >= CLEAR, 0, jnp.argmax(gaps))
    i = best // 2
    return (pos.at[:2].set(xy[i]), jnp.concatenate([sp[i], jnp.zeros((1,))]),
            opening.reshape(-1)[best].astype(jnp.float32))
