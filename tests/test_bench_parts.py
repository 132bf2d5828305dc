"""eval.bench expert_parts: the physics step's MJX stages, composed, are the step itself."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest


@pytest.fixture(scope="module")
def world():
    """(env, batched state of one env with 4 objects on the table, action, data before each stage, after)."""
    from eval.bench import expert_parts as P
    from sim_mjx import objects
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv

    env = DualArmEnv(SimConfig(num_slots=4))
    s = env.reset(jax.random.PRNGKey(0))
    for slot in range(4):
        cls = int(env.scene.slot_classes(slot)[0])
        c = objects.CLASSES[cls]
        s = env.place_object(s, slot, cls, (-0.15 + 0.1 * slot, 0.3, c.rest_half_height), c.rest_quat)
    s = jax.tree.map(lambda x: x[None], s)                       # a batch of one
    act = jnp.asarray(env.scene.home_qpos14, jnp.float32) + 0.05
    before, after = P.stage_inputs(env, s, act)
    return env, s, act, before, after


def test_physics_stages_compose_to_mjx_step(world):
    """Stage by stage (`expert_parts.physics_stages`, each fed what the one before left) one physics
    step of a world with objects resting on the table equals `mjx.step` bit for bit, so the stage
    timings split the `physics` row's work and nothing else; the first stage starts from the
    env's own data with the action's targets."""
    from mujoco import mjx

    from eval.bench import expert_parts as P
    from sim_mjx import precision
    env, s, act, before, after = world

    @precision.physics
    def ref(s):
        d = s.pipeline_state.replace(ctrl=jnp.clip(act, env._low, env._high))
        return mjx.step(env.model_for(s.info), d)
    want = jax.jit(jax.vmap(ref))(s)           # vmapped as the stages are: the same rounding

    assert [n for n, _ in P.physics_stages()] == ["position", "collision", "constraint", "dynamics", "solve",
                                                   "integrate"]
    np.testing.assert_array_equal(np.asarray(before[0].ctrl[0]), np.clip(act, env._low, env._high))
    assert float(np.abs(np.asarray(before[-1].qfrc_constraint[0])).max()) > 0   # objects rest on contacts
    for k in ("qpos", "qvel", "qacc", "qfrc_constraint", "act", "time"):
        np.testing.assert_array_equal(np.asarray(getattr(after, k)[0]), np.asarray(getattr(want, k)[0]), err_msg=k)


def test_collision_groups_split_the_collision_stage(world):
    """`collide_group` over every group of `collision_groups` gives the contacts the collision stage
    keeps: the groups cover every candidate pair, and the deepest `max_contact_points` of their
    contacts are the stage's (one condim here, so MJX keeps one budget over all of them)."""
    from mujoco.mjx._src import collision_driver as cd

    from eval.bench import expert_parts as P
    env, s, _, before, _ = world
    stage = [n for n, _ in P.physics_stages()].index("collision")
    d0, d1 = jax.tree.map(lambda x: x[0], before[stage]), jax.tree.map(lambda x: x[0], before[stage + 1])

    groups = P.collision_groups(env.scene.model)
    labels = [g[0] for g in groups]
    assert len(set(labels)) == len(labels) and {"capsule-box", "box-box", "box-mesh:cup"} <= set(labels)
    assert sum(g[2] for g in groups) == len(list(cd.geom_pairs(env.scene.model)))
    assert len({g[1].condim for g in groups}) == 1
    info = jax.tree.map(lambda x: x[0], s.info)
    dist = jax.jit(lambda info, d: jnp.concatenate([P.collide_group(env.model_for(info), d, g[1])[0]
                                                    for g in groups]))(info, d0)
    budget = env.cfg.max_contact_points
    assert dist.shape[0] > budget and (np.asarray(d1._impl.contact.dist) < 0).any()
    np.testing.assert_array_equal(np.sort(np.asarray(-jax.lax.top_k(-dist, budget)[0])),
                                  np.sort(np.asarray(d1._impl.contact.dist)))


@pytest.mark.parametrize("num_slots", [4, 8, 16])
def test_bench_layout_puts_every_object_apart_and_clear_of_the_receptacles(num_slots):
    """The sim benches' states (`eval.bench.sim.bench_layout`): every object's footprint on the table
    (its axis-aligned box in the rest pose) overlaps no other object's and no receptacle's (walls
    included), so the timed world starts at rest rather than objects pushing each other apart."""
    from eval.bench.sim import bench_layout
    from sim_mjx import objects
    from sim_mjx.config import SimConfig
    from sim_mjx.scene import WALL_T, build_scene

    sc = build_scene(SimConfig(num_slots=num_slots))
    boxes = []
    for slot, cls, pos, quat in bench_layout(sc):
        c = objects.CLASSES[cls]
        r = c.size[0]
        half = {"sphere": (r, r), "capsule": (c.size[1] + r, r), "box": c.size[:2],
                "hull": (objects.CUP_TOP_R, objects.CUP_TOP_R)}[c.kind]   # capsules lie along x
        assert slot in range(num_slots) and int(cls) in sc.slot_classes(slot) and pos[2] == c.rest_half_height
        boxes.append((np.array(pos[:2]), np.array(half)))
    walls = [(np.array(rc.pos[:2]), np.array(rc.half_size[:2]) + 2 * WALL_T) for rc in sc.receptacles.values()]
    for i, (p, h) in enumerate(boxes):
        for q, g in boxes[i + 1:] + walls:
            assert (np.abs(p - q) >= h + g).any(), (i, p, q)
