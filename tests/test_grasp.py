"""sim_mjx.grasp: the open fingers' clearance from neighbouring objects, and the grasp chosen from it."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from sim_mjx import grasp, objects

K = objects.KINDS
PAD_OFFSET, PAD_RADIUS, FULL = 0.006, 0.014, 0.05
ALONG_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])   # a capsule's local z on world x
PARKED = ([0.9, -1.5, 0.3], np.eye(3), [0.03, 0.0, 0.0], "sphere")


def _world(*objs):
    """objs: (pos [3], rot [3,3], size [3], kind name) -> (kind [S], footprints)."""
    kind = jnp.array([K.index(o[3]) for o in objs])
    pos = jnp.array([o[0] for o in objs], jnp.float32)
    rot = jnp.array(np.stack([o[1] for o in objs]), jnp.float32)
    size = jnp.array([o[2] for o in objs], jnp.float32)
    return kind, pos, grasp.footprints(kind, pos, rot, size, 0.04)


def _choose(kind, pos, others, spread, across, target=0):
    skip = jnp.arange(pos.shape[0]) == target
    return grasp.choose(kind[target], pos[target], jnp.asarray(spread, jnp.float32), others[1][target], across,
                        others, skip, FULL, PAD_OFFSET, PAD_RADIUS)


def _gap(g, sp, opening, pos, others, target=0):
    skip = jnp.arange(pos.shape[0]) == target
    return float(grasp.clearance(g[:2], sp[:2], opening, others, skip, PAD_OFFSET, PAD_RADIUS))


def test_footprints_are_the_objects_horizontal_extent():
    kind, pos, (centre, half, radius) = _world(([0.1, 0.5, 0.018], ALONG_X, [0.018, 0.06, 0.0], "capsule"),
                                               ([0.0, 0.4, 0.015], np.eye(3), [0.045, 0.03, 0.015], "box"),
                                               ([0.2, 0.3, 0.03], np.eye(3), [0.03, 0.0, 0.0], "sphere"))
    np.testing.assert_allclose(np.abs(half[0]), [0.06, 0.0], atol=1e-6)      # capsule axis along x, half length h
    np.testing.assert_allclose(np.abs(half[1]), [0.045, 0.0], atol=1e-6)     # box: longest half side...
    np.testing.assert_allclose(radius[:3], [0.018, 0.03, 0.03], atol=1e-6)   # ...thickened by the next one
    np.testing.assert_allclose(half[2], [0.0, 0.0])


def test_a_lone_object_keeps_the_default_grasp():
    for obj in (([0.0, 0.5, 0.018], ALONG_X, [0.018, 0.06, 0.0], "capsule"),
                ([0.0, 0.5, 0.03], np.eye(3), [0.03, 0.0, 0.0], "sphere"),
                ([0.0, 0.5, 0.015], np.eye(3), [0.045, 0.03, 0.015], "box")):
        kind, pos, others = _world(obj, PARKED)
        g, sp, opening = _choose(kind, pos, others, [0.0, 1.0, 0.0], 0.03)
        np.testing.assert_array_equal(g, pos[0])
        np.testing.assert_array_equal(sp, [0.0, 1.0, 0.0])
        assert float(opening) == np.float32(FULL)


def test_a_neighbour_under_a_finger_moves_the_grasp_off_it():
    # a plum beside one end of a banana, under the default grasp's far finger
    banana = ([0.0, 0.5, 0.018], ALONG_X, [0.018, 0.06, 0.0], "capsule")
    kind, pos, others = _world(banana, ([0.03, 0.56, 0.03], np.eye(3), [0.03, 0.0, 0.0], "sphere"), PARKED)
    spread = jnp.array([0.0, 1.0, 0.0])
    assert _gap(pos[0], spread, FULL, pos, others) < grasp.CLEAR
    g, sp, opening = _choose(kind, pos, others, spread, 0.018)
    np.testing.assert_array_equal(sp, spread)                  # a capsule is still taken across its axis
    assert abs(float(g[1]) - 0.5) < 1e-6 and float(g[0]) < 0.0  # moved along the axis, away from the plum
    assert _gap(g, sp, opening, pos, others) >= grasp.CLEAR


def test_a_round_object_turns_its_finger_line_past_a_neighbour():
    kind, pos, others = _world(([0.0, 0.5, 0.03], np.eye(3), [0.03, 0.0, 0.0], "sphere"),
                               ([0.0, 0.59, 0.03], np.eye(3), [0.03, 0.0, 0.0], "sphere"), PARKED)
    spread = jnp.array([0.0, 1.0, 0.0])                         # the default line runs through the neighbour
    g, sp, opening = _choose(kind, pos, others, spread, 0.03)
    np.testing.assert_array_equal(g, pos[0])
    assert abs(float(sp[1])) < 0.9                              # turned
    assert _gap(g, sp, opening, pos, others) > _gap(pos[0], spread, FULL, pos, others)
    assert _gap(g, sp, opening, pos, others) >= grasp.CLEAR


def test_touching_parallel_capsules_narrow_the_opening():
    # two bananas side by side 4.8 cm apart (as two stows into the bin leave them): no line is clear,
    # the pre-shaped opening is the least bad
    kind, pos, others = _world(([0.0, 0.5, 0.018], ALONG_X, [0.018, 0.06, 0.0], "capsule"),
                               ([0.0, 0.548, 0.018], ALONG_X, [0.018, 0.06, 0.0], "capsule"), PARKED)
    g, sp, opening = _choose(kind, pos, others, [0.0, 1.0, 0.0], 0.018)
    assert abs(float(opening) - (0.018 + grasp.MARGIN)) < 1e-6
    assert _gap(g, sp, opening, pos, others) > _gap(pos[0], jnp.array([0.0, 1.0, 0.0]), FULL, pos, others)


def test_no_move_along_the_finger_line():
    # a square block taken along one side: moving the grasp along that side would put a pad on it
    block = ([0.0, 0.5, 0.025], np.eye(3), [0.025, 0.025, 0.025], "box")
    kind, pos, others = _world(block, ([0.0, 0.585, 0.03], np.eye(3), [0.03, 0.0, 0.0], "sphere"), PARKED)
    spread = jnp.array([0.0, 1.0, 0.0])
    g, sp, opening = _choose(kind, pos, others, spread, 0.025)
    half = np.asarray(others[1][0])
    moved = np.asarray(g[:2]) - np.asarray(pos[0, :2])
    assert abs(moved @ np.asarray(sp[:2])) < 1e-6               # never along the fingers' own line
    assert abs(moved @ half) < 1e-6 or abs(np.asarray(sp[:2]) @ half) < 0.5 * np.linalg.norm(half)
