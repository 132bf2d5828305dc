"""Scripted expert: IK against MuJoCo C, the schedule's logic, the plan, and real pick-and-place in MJX."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from arms_jax.plumbing.errors import ConfigError, SimError
from arms_jax.plumbing.sections import check_section
from sim_mjx import expert as ex
from sim_mjx import ik, objects
from sim_mjx.config import SimConfig
from sim_mjx.scene import build_scene


@functools.lru_cache(maxsize=1)
def scene():
    return build_scene(SimConfig())


def _mj_site(sc, arm, q):
    d = mujoco.MjData(sc.model)
    d.qpos[:] = sc.home_qpos()
    d.qpos[sc.arm_qpos_adr[arm]] = q
    mujoco.mj_kinematics(sc.model, d)
    return d.site_xpos[sc.ee_site[arm]].copy(), d.site_xmat[sc.ee_site[arm]].reshape(3, 3).copy()


@pytest.mark.parametrize("arm", [0, 1])
def test_fk_matches_mujoco(arm):
    sc = scene()
    g = ik.arm_geometry(sc.model, ("left", "right")[arm])
    rng = np.random.default_rng(arm)
    for q in rng.uniform(-1.5, 1.5, (5, 6)):
        p, r = ik.fk(g, jnp.asarray(q, jnp.float32))
        p_ref, r_ref = _mj_site(sc, arm, q)
        np.testing.assert_allclose(p, p_ref, atol=2e-6)
        np.testing.assert_allclose(r, r_ref, atol=2e-6)


@pytest.mark.parametrize("arm", [0, 1])
def test_ik_reaches_pose_in_mujoco(arm):
    """Closed-form IK -> MuJoCo C kinematics: site at the target, gripper at the pitch, fingers along spread."""
    sc = scene()
    g = ik.arm_geometry(sc.model, ("left", "right")[arm])
    x0 = g.base_pos[0]
    rng = np.random.default_rng(10 + arm)
    for _ in range(8):
        pos = np.array([x0 + rng.uniform(-0.1, 0.1), rng.uniform(0.18, 0.4), rng.uniform(0.02, 0.2)], np.float32)
        pitch = rng.uniform(1.0, np.pi / 2)
        yaw = rng.uniform(0, np.pi)
        spread = np.array([np.cos(yaw), np.sin(yaw), 0.0], np.float32)
        q, ok = ik.solve(g, jnp.asarray(pos), jnp.float32(pitch), jnp.asarray(spread))
        assert bool(ok)
        p_ref, r_ref = _mj_site(sc, arm, np.asarray(q, np.float64))
        np.testing.assert_allclose(p_ref, pos, atol=1e-5)
        # gripper axis (site x) pitched `pitch` below the horizontal
        assert abs(np.arcsin(-r_ref[2, 0]) - pitch) < 1e-4
        # the finger axis (site y) as close to the spread as any wrist_rotate gets it (MuJoCo's frames)
        best = 0.0
        for w in np.linspace(-np.pi, np.pi, 721):
            best = max(best, abs(_mj_site(sc, arm, np.r_[np.asarray(q[:5], np.float64), w])[1][:, 1] @ spread))
        assert abs(r_ref[:, 1] @ spread) > best - 1e-4
        assert abs(float(q[5])) <= np.pi / 2 + 1e-6
    # pointing straight down, the finger axis (site y) can match any horizontal spread (up to sign)
    pos = np.array([x0, 0.28, 0.05], np.float32)
    for yaw in (0.3, 1.2, 2.5):
        spread = np.array([np.cos(yaw), np.sin(yaw), 0.0], np.float32)
        q, ok = ik.solve(g, jnp.asarray(pos), jnp.float32(np.pi / 2), jnp.asarray(spread))
        _, r_ref = _mj_site(sc, arm, np.asarray(q, np.float64))
        assert bool(ok) and abs(abs(r_ref[:, 1] @ spread) - 1.0) < 1e-5


def test_ik_flags_unreachable_and_picks_steepest():
    sc = scene()
    g = ik.arm_geometry(sc.model, "left")
    _, ok = ik.solve(g, jnp.array([-0.25, 1.2, 0.1]), jnp.float32(np.pi / 2), jnp.array([1.0, 0, 0]))
    assert not bool(ok)
    pitches = jnp.linspace(np.pi / 2, np.pi / 6, 13)
    # the bin centre at release height is too far for a vertical gripper, reachable tilted
    q, pitch, ok = ik.solve_steepest(g, jnp.array([0.0, 0.52, 0.18]), jnp.array([1.0, 0, 0]), pitches)
    _, ok_vertical = ik.solve(g, jnp.array([0.0, 0.52, 0.18]), jnp.float32(np.pi / 2), jnp.array([1.0, 0, 0]))
    assert bool(ok) and not bool(ok_vertical) and float(pitch) < np.pi / 2
    np.testing.assert_allclose(_mj_site(sc, 0, np.asarray(q, np.float64))[0], [0.0, 0.52, 0.18], atol=1e-5)


def test_ik_rejects_other_kinematics():
    sc = scene()
    xml = sc.mjcf.replace('name="left/shoulder" axis="0 1 0"', 'name="left/shoulder" axis="1 0 0"')
    assert xml != sc.mjcf
    with pytest.raises(SimError, match="left"):
        ik.arm_geometry(mujoco.MjModel.from_xml_string(xml), "left")


def test_primitive_names_and_config_errors():
    assert ex.PRIMITIVES == ("idle", "reach", "grasp", "lift", "transport", "place", "release", "retreat")
    cfg = ex.ExpertConfig(plan_horizon=10_000)
    with pytest.raises(ConfigError, match="expert.plan_horizon"):
        check_section(cfg, "expert")  # what expert_step runs first
    with pytest.raises(ConfigError, match="expert.reach_ticks"):
        check_section(ex.ExpertConfig(reach_ticks=0), "expert")
    with pytest.raises(ConfigError, match="receptacle"):
        ex.receptacle_target(scene(), "bucket")


def test_min_jerk_schedule_hits_keyframes():
    dur = jnp.array([3, 4, 5, 2, 6, 3, 2, 4], jnp.int32)
    cum = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(dur)])
    keys = jnp.asarray(np.random.default_rng(0).normal(size=(9, 7)), jnp.float32)
    for k in range(9):
        np.testing.assert_allclose(ex._target_at(keys, cum, dur, cum[k]), keys[k], atol=1e-6)
    np.testing.assert_allclose(ex._target_at(keys, cum, dur, cum[-1] + 50), keys[8], atol=1e-6)
    # continuous: no step bigger than the largest keyframe gap
    traj = jnp.stack([ex._target_at(keys, cum, dur, t) for t in range(int(cum[-1]) + 1)])
    gap = jnp.abs(jnp.diff(keys, axis=0)).max()
    assert float(jnp.abs(jnp.diff(traj, axis=0)).max()) <= float(gap) + 1e-6


# ---- the machine on frozen physics (no stepping): plan, labels, retries -------------------------

@functools.lru_cache(maxsize=1)
def _frozen():
    """mjx.Data of a scene with one red block in front of the left arm, and a jitted tick loop."""
    sc = scene()
    m = sc.model
    cid = objects.class_id("red_block")
    slot = int(sc.slot_for_class(cid)[0])
    d = mujoco.MjData(m)
    d.qpos[:] = sc.home_qpos()
    qa = sc.slot_qpos_adr[slot]
    d.qpos[qa:qa + 7] = [-0.27, 0.25, objects.CLASSES[cid].rest_half_height, 1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    mx = sc.mjx_model("jax")
    dx = mjx.put_data(m, d)
    cfg = ex.ExpertConfig(plan_horizon=8, max_retries=1)

    @jax.jit
    def run(cmds):
        def tick(es, _):
            a, es, info = ex.expert_step(sc, mx, dx, es, cmds, cfg)
            return es, (a, info["plan"], info["primitive"], info["event"]["valid"], info["retries"],
                        info["aborted"])
        return jax.lax.scan(tick, ex.expert_init(sc), None, length=2 * cfg.schedule_ticks + 40)

    cmds = ex.stack_commands(ex.command(slot, ex.receptacle_target(sc, "bin"), cmd_id=3),
                             ex.command(0, jnp.zeros(3), cmd_id=-1, active=False))
    return cfg, slot, run(cmds)


def test_plan_is_what_the_expert_then_emits():
    cfg, _, (_, (act, plan, prim, _, retries, _)) = _frozen()
    act, plan = np.asarray(act), np.asarray(plan)
    lift_end = sum(cfg.durations[:4])  # the first hold check (frozen physics: the block is not lifted)
    for t in range(0, lift_end - cfg.plan_horizon):
        np.testing.assert_allclose(plan[t], act[t:t + cfg.plan_horizon], atol=1e-6)
    np.testing.assert_allclose(plan[:, 0], act, atol=0)
    # the right arm stays idle and still
    assert (np.asarray(prim)[:, 1] == 0).all()
    np.testing.assert_allclose(act[:, 7:], np.broadcast_to(scene().home_qpos14[7:], act[:, 7:].shape), atol=1e-6)


def test_labels_retry_and_give_up_when_object_is_not_held():
    cfg, _, (es, (act, _, prim, ev, retries, aborted)) = _frozen()
    prim, retries, aborted = np.asarray(prim)[:, 0], np.asarray(retries)[:, 0], np.asarray(aborted)[:, 0]
    d = cfg.durations
    lift_end = sum(d[:4])
    # first attempt: reach, grasp, lift in order, then the hold check fails and it starts over
    np.testing.assert_array_equal(prim[:d[0]], 1)
    np.testing.assert_array_equal(prim[d[0]:sum(d[:3])], 2)
    np.testing.assert_array_equal(prim[sum(d[:3]):lift_end], 3)
    assert prim[lift_end] == 1 and retries[lift_end] == 1 and not aborted[lift_end]
    # second failure exhausts max_retries=1: it retreats (7), never places, then idles
    fail2 = 2 * lift_end
    assert aborted[fail2] and prim[fail2] == 7 and not aborted[fail2 - 1]
    assert not (prim == 4).any() and not np.asarray(ev).any()
    assert prim[-1] == 0 and not bool(es.arms.busy[0])
    # back home and open
    np.testing.assert_allclose(np.asarray(act)[-1, :7], scene().home_qpos14[:7], atol=1e-5)


# ---- real pick-and-place in MJX (small batch; the full table is sim_mjx.expert_eval) --------------

def test_pick_and_place_succeeds_in_mjx():
    from sim_mjx import expert_eval
    # three slots (sphere, capsule, box kinds), no convex-mesh slot: a smaller physics program. At
    # -O0 (no `optimized` marker) compile + run is 25.8 + 10.8 s against 47.5 + 3.0 s optimised.
    rows = expert_eval.evaluate(["red_block", "banana"], ["left", "right"], ["bin"], per_cell=1,
                                ticks=ex.ExpertConfig().schedule_ticks + expert_eval.SETTLE_TICKS + 20,
                                seed=1, chunk=4, log=lambda *_: None, sim=SimConfig(num_slots=3))
    assert len(rows) == 4
    for r in rows:
        assert r["success"] == 1.0, r
        assert r["retried"] == 0.0 and r["nan_resets"] == 0, r


@pytest.mark.slow
def test_every_class_every_arm_both_receptacles_batch_256():
    from sim_mjx import expert_eval
    rows = expert_eval.evaluate(list(objects.CLASS_NAMES), ["left", "right"], ["bin", "box"], per_cell=256,
                                ticks=420, seed=0, chunk=1088)
    bad = [r for r in rows if r["success"] < 0.95]
    assert not bad, bad
