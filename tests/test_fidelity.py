"""MJX (impl="jax", float32) against MuJoCo C (mj_step, float64) on the same MJCF and the same controls.

The trajectory is a scripted joint-space pick-and-place: reach down in front,
close the gripper, lift, swing the waist, lower, open, retreat. Each of the 4
envs runs its own variant (different reach depth / swing direction), with a
block and a lime resting on the table in every env.

Tolerance, and why: joints are stiff position servos with gravity compensation,
so tracking errors do not grow; what differs is float32 vs float64 arithmetic
and the few Newton iterations (4) converging to slightly different constraint
forces on the finger joint limits and the mimic equality. Over 200 ticks
(800 physics steps) this measured 3e-7 rad on arm joints, 1e-7 m on the finger
slides and 4e-4 m on the resting objects (contact solver, float32 penetration
depths of ~1e-4 m). The bounds below leave 100x headroom on the joints for
other CPUs / XLA versions and 5x on objects; a wrong actuator gain, joint axis,
timestep, substep count, class size or mass in the MJX path moves the joints
by 1e-2 rad or more.
"""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

import arms_world as w
from sim_mjx import objects

TICKS = 200
ARM_TOL, FINGER_TOL, OBJ_TOL = 5e-5, 2e-5, 2e-3


def scripted_targets(home14: np.ndarray, variant: int) -> np.ndarray:
    """[TICKS,14] joint targets: keyframes joined by cosine-eased segments."""
    depth = 0.15 + 0.05 * variant
    swing = (-1) ** variant * 0.5
    def pose(dw, ds, de, dwa, grip):
        arm = np.array([dw, ds, de, 0.0, dwa, 0.0])
        one = np.r_[home14[:6] + arm, grip]
        other = np.r_[home14[7:13] + arm * np.array([-1, 1, 1, 1, 1, 1]), grip]
        return np.r_[one, other]
    keys = [(0, pose(0, 0, 0, 0, 1.0)), (30, pose(0, depth + 0.3, -0.2, 0.2, 1.0)),
            (55, pose(0, depth + 0.3, -0.2, 0.2, 0.0)), (85, pose(0, 0, 0, 0, 0.0)),
            (120, pose(swing, 0.1, 0, 0, 0.0)), (145, pose(swing, depth + 0.2, -0.2, 0.2, 0.0)),
            (165, pose(swing, depth + 0.2, -0.2, 0.2, 1.0)), (TICKS, pose(0, 0, 0, 0, 1.0))]
    out = np.zeros((TICKS, 14))
    for (t0, a), (t1, b) in zip(keys[:-1], keys[1:]):
        u = (1 - np.cos(np.pi * (np.arange(t0, t1) - t0) / (t1 - t0))) / 2
        out[t0:t1] = a + u[:, None] * (b - a)
    return out.astype(np.float32)


OBJS = ((2, "red_block", (-0.05, 0.42)), (0, "lime", (0.08, 0.40)))


def mujoco_c_rollout(scene, targets: np.ndarray) -> np.ndarray:
    """[TICKS, nq] float64 qpos from MuJoCo C with the same slots, classes, pinning and substeps."""
    m = mujoco.MjModel.from_xml_string(scene.mjcf)
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home_qpos()
    for slot, name, (x, y) in OBJS:
        c = objects.CLASSES[objects.class_id(name)]
        g, b = scene.slot_geom[slot], scene.slot_body[slot]
        m.geom_size[g], m.geom_rgba[g] = c.size, c.rgba
        m.body_mass[b], m.body_inertia[b] = c.mass, c.inertia
        qa = scene.slot_qpos_adr[slot]
        d.qpos[qa:qa + 7] = [x, y, c.rest_half_height + 0.001, *c.rest_quat]
    present = {s for s, _, _ in OBJS}
    out = np.zeros((len(targets), m.nq))
    for t, a in enumerate(targets):
        d.ctrl[:] = np.clip(a, scene.ctrl_low, scene.ctrl_high)
        for _ in range(scene.substeps):
            mujoco.mj_step(m, d)
        for s in range(scene.num_slots):  # absent slots pinned, as the env does
            if s not in present:
                qa, va = scene.slot_qpos_adr[s], scene.slot_dof_adr[s]
                d.qpos[qa:qa + 7] = [*scene.park_pos[s], 1, 0, 0, 0]
                d.qvel[va:va + 6] = 0
        out[t] = d.qpos
    return out


@pytest.fixture(scope="module")
def runs():
    env = w.env()
    sc = env.scene
    targets = np.stack([scripted_targets(sc.home_qpos14, v) for v in range(w.BATCH)], 1)  # [T,B,14]
    s = w.reset()
    for slot, name, (x, y) in OBJS:
        c = objects.CLASSES[objects.class_id(name)]
        s = w.place(s, slot, objects.class_id(name), np.tile([x, y, c.rest_half_height + 0.001], (w.BATCH, 1)),
                    np.tile(c.rest_quat, (w.BATCH, 1)))
    qs = []
    for k in range(0, TICKS, w.CHUNK):
        s, q = w.run_chunk(s, targets[k:k + w.CHUNK])
        qs.append(np.asarray(q))
    mjx_q = np.concatenate(qs)  # [T,B,nq]
    c_q = np.stack([mujoco_c_rollout(sc, targets[:, e]) for e in range(w.BATCH)], 1)
    return sc, targets, mjx_q, c_q


def test_trajectory_moves_the_arms(runs):
    """Guard against a vacuous comparison: the joints travel far and follow the script."""
    sc, targets, _, c_q = runs
    arm = c_q[:, :, sc.arm_qpos_adr.reshape(-1)]
    assert np.ptp(arm, axis=0).max() > 0.4
    tgt = targets[:, :, [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]]
    assert np.abs(arm - tgt)[-1].max() < 0.05  # ends near the final target


def test_mjx_matches_mujoco_c(runs):
    sc, _, mjx_q, c_q = runs
    arm = sc.arm_qpos_adr.reshape(-1)
    fingers = sc.gripper_qpos_adr.reshape(-1)
    err_arm = np.abs(mjx_q[:, :, arm] - c_q[:, :, arm]).max()
    err_fin = np.abs(mjx_q[:, :, fingers] - c_q[:, :, fingers]).max()
    obj = np.concatenate([np.arange(sc.slot_qpos_adr[s], sc.slot_qpos_adr[s] + 3) for s, _, _ in OBJS])
    err_obj = np.abs(mjx_q[:, :, obj] - c_q[:, :, obj]).max()
    print(f"max |dq| arm {err_arm:.2e} rad, fingers {err_fin:.2e} m, objects {err_obj:.2e} m")
    assert err_arm < ARM_TOL and err_fin < FINGER_TOL and err_obj < OBJ_TOL


@pytest.mark.slow
def test_mjx_matches_mujoco_c_under_the_expert():
    """The scripted expert picks a block into the bin (MJX in the loop); MuJoCo C replays its actions.

    Grasping adds finger-object contacts, whose float32 vs float64 solutions
    differ more than free motion. Measured: 6e-5 rad on the arm joints (the
    position servos keep the arm on its targets, so contact-force differences
    barely move the joints) and 6 mm on the block, whose drop into the bin is an
    impact where millimetre differences in the release pose grow. Bounds: 1e-3
    rad on the joints, 1.5 cm on the block.
    """
    ex = pytest.importorskip("sim_mjx.expert")
    import jax
    import jax.numpy as jnp
    env = w.env()
    sc = env.scene
    cid = objects.class_id("red_block")
    c = objects.CLASSES[cid]
    slot = int(sc.slot_for_class(cid)[0])
    pos0 = np.array([-0.25, 0.24, c.rest_half_height + 0.001])
    cmds = ex.stack_commands(ex.command(slot, ex.receptacle_target(sc, "bin"), cmd_id=1),
                             ex.command(0, jnp.zeros(3), cmd_id=-1, active=False))

    @jax.jit
    def episode(key):
        s = env.place_object(env.reset(key), slot, cid, jnp.asarray(pos0, jnp.float32), c.rest_quat)

        def tick(carry, _):
            s, es = carry
            a, es, _ = ex.expert_step(sc, env.model_for(s.info), s.pipeline_state, es, cmds)
            s = env.step(s, a)
            return (s, es), (a, s.pipeline_state.qpos)
        return jax.lax.scan(tick, (s, ex.expert_init(sc)), None, length=TICKS)[1]

    actions, mjx_q = (np.asarray(x) for x in episode(jax.random.PRNGKey(0)))
    m = mujoco.MjModel.from_xml_string(sc.mjcf)
    g, b = sc.slot_geom[slot], sc.slot_body[slot]
    m.geom_size[g], m.geom_rgba[g], m.body_mass[b], m.body_inertia[b] = c.size, c.rgba, c.mass, c.inertia
    d = mujoco.MjData(m)
    d.qpos[:] = sc.home_qpos()
    qa = sc.slot_qpos_adr[slot]
    d.qpos[qa:qa + 7] = [*pos0, *c.rest_quat]
    c_q = np.zeros_like(mjx_q)
    for t, a in enumerate(actions):
        d.ctrl[:] = np.clip(a, sc.ctrl_low, sc.ctrl_high)
        for _ in range(sc.substeps):
            mujoco.mj_step(m, d)
        for s in range(sc.num_slots):
            if s != slot:
                q, v = sc.slot_qpos_adr[s], sc.slot_dof_adr[s]
                d.qpos[q:q + 7] = [*sc.park_pos[s], 1, 0, 0, 0]
                d.qvel[v:v + 6] = 0
        c_q[t] = d.qpos
    arm = sc.arm_qpos_adr.reshape(-1)
    lifted = mjx_q[:, qa + 2].max() - pos0[2]
    assert lifted > 0.03  # the expert really carried the block
    err_arm = np.abs(mjx_q[:, arm] - c_q[:, arm]).max()
    err_obj = np.abs(mjx_q[:, qa:qa + 3] - c_q[:, qa:qa + 3]).max()
    print(f"expert run: max |dq| arm {err_arm:.2e} rad, object {err_obj:.2e} m, lifted {lifted:.3f} m")
    assert err_arm < 1e-3 and err_obj < 0.015
