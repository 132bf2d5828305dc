"""The oracle's decisions on hand-built task tables (no physics): dispatch, preemption, drop targets."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from sim_mjx import facts, oracle, streams
from sim_mjx.config import SimConfig
from sim_mjx.scene import build_scene

CFG = oracle.OracleConfig()
S = 8


@pytest.fixture(scope="module")
def scene():
    return build_scene(SimConfig(num_slots=S))


def _world(scene, xy_by_slot: dict[int, tuple[float, float]], contain: dict[int, int] | None = None):
    """(slot_uid [S], obj_pos [S,3], containment [S]): object id = slot index, parked unless given."""
    uid = np.full(S, -1, np.int32)
    pos = np.asarray(scene.park_pos, np.float32).copy()
    for s, (x, y) in xy_by_slot.items():
        uid[s] = s
        pos[s] = (x, y, 0.03)
    c = np.full(S, -1, np.int32)
    for s, r in (contain or {}).items():
        c[s] = r
    return jnp.asarray(uid), jnp.asarray(pos), jnp.asarray(c)


def _with_task(os, row, uid, dest, prio, kind=streams.GUARD, release=0):
    return os._replace(task_valid=os.task_valid.at[row].set(True), task_kind=os.task_kind.at[row].set(kind),
                       task_uid=os.task_uid.at[row].set(uid), task_dest=os.task_dest.at[row].set(dest),
                       task_prio=os.task_prio.at[row].set(prio), task_release=os.task_release.at[row].set(release))


def _dispatch(scene, os, t, world):
    geom = oracle._task_geometry(scene, os, *world)
    return oracle._dispatch(CFG, scene, os, t, geom)


def test_a_task_both_free_arms_reach_goes_to_the_nearer_arm(scene):
    """Reaching across the table sweeps the other arm's space (an idle arm stands at home there)."""
    world = _world(scene, {1: (0.14, 0.30)})                  # right of the middle band, reachable by both
    os = _with_task(oracle.init(scene), 0, uid=1, dest=streams.BIN, prio=0)
    assert bool(oracle._reachable(CFG, 0, jnp.array([0.14, 0.30])))
    os, began = _dispatch(scene, os, 5, world)
    assert np.asarray(began).tolist() == [False, True] and int(os.arm_task[1]) == 0
    # with the right arm busy elsewhere, the left arm takes it
    os = _with_task(oracle.init(scene), 0, uid=1, dest=streams.BIN, prio=0)
    os = _with_task(os, 1, uid=3, dest=streams.TRAY, prio=0)._replace(arm_task=jnp.array([-1, 1]))
    os = os._replace(task_status=os.task_status.at[1].set(oracle.ACTIVE), task_xy=os.task_xy.at[1].set(0.3))
    os, began = _dispatch(scene, os, 5, _world(scene, {1: (0.14, 0.30), 3: (0.3, 0.2)}))
    assert bool(began[0]) and int(os.arm_task[0]) == 0


def test_an_object_in_a_receptacle_is_as_reachable_as_the_receptacle(scene):
    """A right-arm stow lands right of the bin's centre, just past the left arm's radius; the box (left
    arm only) must still get it from there."""
    bin_xy = np.asarray(scene.receptacles["bin"].pos[:2])
    xy = (bin_xy[0] + 0.06, bin_xy[1])
    assert not bool(oracle._reachable(CFG, 0, jnp.asarray(xy)))
    world = _world(scene, {0: xy}, {0: streams.BIN})
    os = _with_task(oracle.init(scene), streams.MAX_EVENTS, uid=0, dest=streams.BOX, prio=oracle.RECALL_PRIORITY,
                    kind=streams.RECALL_ORD)
    os, began = _dispatch(scene, os, 900, world)
    assert bool(began[0]) and int(os.arm_task[0]) == streams.MAX_EVENTS


def _busy_on(os, arm, row, tau):
    arms = os.expert.arms
    return os._replace(
        arm_task=os.arm_task.at[arm].set(row), task_status=os.task_status.at[row].set(oracle.ACTIVE),
        task_arm=os.task_arm.at[row].set(arm),
        expert=dataclasses.replace(os.expert, arms=dataclasses.replace(
            arms, busy=arms.busy.at[arm].set(True), tau=arms.tau.at[arm].set(tau))))


def _overload(scene):
    """Left arm on a foreground cup; right arm on a tier-1 guard object; a tier-2 object appears in the middle."""
    world = _world(scene, {3: (-0.24, 0.2), 0: (0.24, 0.2), 2: (0.0, 0.3)})
    os = oracle.init(scene)
    os = _with_task(os, 0, uid=3, dest=streams.BOX, prio=0, kind=streams.FG)
    os = _with_task(os, 1, uid=0, dest=streams.BIN, prio=1)
    os = _with_task(os, 2, uid=2, dest=streams.BIN, prio=2, release=100)
    os = os._replace(task_xy=os.task_xy.at[0].set(jnp.array([-0.24, 0.2])).at[1].set(jnp.array([0.24, 0.2])))
    return world, _busy_on(_busy_on(os, 0, 0, 30), 1, 1, 30)


def test_a_more_urgent_guard_preempts_an_arm_on_its_way(scene):
    world, os = _overload(scene)
    geom = oracle._task_geometry(scene, os, *world)
    no_one = jnp.full((S,), -1, jnp.int32)
    out, began = oracle._preempt(CFG, scene, os, 100, geom, no_one)
    # the guard arm turns to the urgent task at once; the foreground arm never turns
    assert np.asarray(out.arm_task).tolist() == [0, 2] and np.asarray(began).tolist() == [False, True]
    assert int(out.task_status[1]) == oracle.PENDING and int(out.task_status[2]) == oracle.ACTIVE
    assert not bool(out.expert.arms.busy[1]) and bool(out.expert.arms.busy[0])     # takes the new command
    assert int(out.arm_cmd[1]) == int(os.arm_cmd[1]) + 1
    # not yet released (before the urgent object appears): nothing happens
    assert int(oracle._preempt(CFG, scene, os, 99, geom, no_one)[0].arm_task[1]) == 1


def test_no_preemption_once_the_object_is_held_or_in_transport(scene):
    world, os = _overload(scene)
    geom = oracle._task_geometry(scene, os, *world)
    held = jnp.full((S,), -1, jnp.int32).at[0].set(1)           # the right arm holds its tier-1 object
    assert int(oracle._preempt(CFG, scene, os, 100, geom, held)[0].arm_task[1]) == 1
    late = _busy_on(os, 1, 1, sum(CFG.expert.durations[:4]))   # transport has begun
    assert int(oracle._preempt(CFG, scene, late, 100, geom, jnp.full((S,), -1, jnp.int32))[0].arm_task[1]) == 1


def test_drops_keep_the_footprint_off_the_wall(scene):
    """Every drop target leaves the widest class of its slot's kind inside the inner walls."""
    centre, half = facts.receptacle_boxes(scene)
    radius = oracle._footprint_radius(scene)
    for dest in range(len(centre)):
        for slot in range(S):
            for arm in (0, 1):
                for n_inside in (0, 1):
                    contain = jnp.full((S,), -1, jnp.int32).at[:n_inside].set(dest)
                    target, _ = oracle.drop_targets(scene, arm, slot, dest, contain)
                    dx = abs(float(target[0]) - float(centre[dest, 0]))
                    assert dx + radius[slot] <= half[dest, 0] - oracle.DROP_WALL_GAP + 1e-6
                    assert dx <= 0.5 * half[dest, 0] + 1e-6


def test_a_tall_object_standing_in_the_shallow_tray_is_in_it(scene):
    """The milk carton (12 cm) on the tray floor has its centre 3.6 cm above the 2.4 cm rim; carried
    with the expert's release clearance over the tray (or the bin) it is in neither."""
    from types import SimpleNamespace
    from sim_mjx import objects
    table = objects.class_table()
    carton, lime = objects.CLASS_NAMES.index("milk_carton"), objects.CLASS_NAMES.index("lime")
    rest = jnp.asarray(table["rest_half_height"])[jnp.array([carton, lime] * (S // 2))]
    tray, bin_ = scene.receptacles["tray"], scene.receptacles["bin"]
    rim = lambda r: float(r.pos[2] + r.half_size[2])  # noqa: E731
    clear = CFG.expert.release_clearance
    pos = np.asarray(scene.park_pos, np.float64).copy()
    pos[0] = (*tray.pos[:2], float(rest[0]))                          # carton standing in the tray
    pos[1] = (*tray.pos[:2], float(rest[1]))                          # lime in the tray
    pos[2] = (*tray.pos[:2], rim(tray) + clear + float(rest[2]))      # carton released over the tray
    pos[3] = (*bin_.pos[:2], rim(bin_) + clear + float(rest[3]))      # lime released over the bin
    pos[4] = (*bin_.pos[:2], float(rest[4]))                          # carton on the bin floor
    xpos = np.zeros((scene.model.nbody, 3))
    xpos[np.asarray(scene.slot_body)] = pos
    data = SimpleNamespace(xpos=jnp.asarray(xpos))
    present = jnp.arange(S) < 5
    got = np.asarray(facts.containment(scene, data, present, rest)).tolist()
    assert got == [streams.TRAY, streams.TRAY, -1, -1, streams.BIN, -1, -1, -1]
    # without the class heights only the centre rule applies: the standing carton is missed
    assert int(facts.containment(scene, data, present)[0]) == -1


# ------------------------------------------------------------------ serialization (real arm geometry)

@pytest.fixture(scope="module")
def solo_query(scene):
    """(jitted solo_plan_distance(data, plan), data of an ALOHA pose q14) on the scene's kinematics."""
    import jax
    import mujoco
    from mujoco import mjx
    from sim_mjx import contacts
    mm = scene.mjx_model("jax")

    def data_at(q14):
        d = mujoco.MjData(scene.model)
        d.qpos[:] = np.asarray(contacts.plan_qpos(scene, jnp.asarray(scene.home_qpos()), jnp.asarray(q14)))
        mujoco.mj_forward(scene.model, d)
        return mjx.put_data(scene.model, d)
    return jax.jit(lambda d, p: contacts.solo_plan_distance(scene, mm, d, p, scene.cfg)), data_at


def _swing(scene, waist=-1.2):
    """The right arm stands turned into the middle; the left arm's plan swings its waist (to
    `waist`) into it."""
    home = np.asarray(scene.home_qpos14, np.float32)
    right = home.copy()
    right[7:9] = (1.2, 0.4)
    h = scene.cfg.contact_horizon
    plan = np.tile(right, (h, 1))
    s = (np.arange(1, h + 1) / h)[:, None]
    plan[:, 0:2] = (1 - s) * home[0:2] + s * np.array([waist, 0.4])
    return right, plan


def _serialize(os, busy, query):
    min_dist, _, solo, now = query
    return oracle._serialize(CFG, os, jnp.asarray(busy), min_dist, solo, now)


def test_the_arm_whose_own_motion_collides_is_held(scene, solo_query):
    """The right arm started later and stands still; the left arm swings into it. The old rule
    (hold the later-started arm) froze the right arm in the left's path; the left must hold."""
    f, data_at = solo_query
    right, plan = _swing(scene)
    q = f(data_at(right), jnp.asarray(plan))
    min_dist, collide, solo, now = q
    assert bool(collide) and float(solo[0].min()) < 0.02                    # the swing alone touches
    assert float(min_dist.min()) < CFG.hold_margin <= float(now)
    assert float(solo[1].min()) >= float(now) - 1e-6                        # the still arm does not
    os = oracle.init(scene)._replace(arm_task=jnp.array([0, 1]), arm_start=jnp.array([10, 50]))
    paused, waited = _serialize(os, [True, True], q)
    assert np.asarray(paused).tolist() == [True, False]                     # the old rule: [False, True]
    assert np.asarray(waited).tolist() == [0, 0]                            # both busy: no idle wait
    # once the right arm is out of the way (home), nobody holds
    home = np.asarray(scene.home_qpos14, np.float32)
    plan_home = plan.copy()
    plan_home[:, 7:] = home[7:]
    min_dist, _, _, now = clear = f(data_at(home), jnp.asarray(plan_home))
    assert min(float(min_dist.min()), float(now)) > CFG.hold_margin and not np.asarray(_serialize(os, [True, True], clear)[0]).any()


def test_an_approach_inside_the_hold_margin_holds_before_the_label_says_collision(scene, solo_query):
    """The arms track their targets only to about a centimetre: a hold at the label's margin comes
    too late. A swing that ends 2-4 cm from the still arm holds it; the label stays as it was."""
    f, data_at = solo_query
    right, plan = _swing(scene, waist=-1.0)
    q = f(data_at(right), jnp.asarray(plan))
    min_dist, collide, _, _ = q
    assert scene.cfg.contact_margin < float(min_dist.min()) < CFG.hold_margin and not bool(collide)
    os = oracle.init(scene)._replace(arm_task=jnp.array([0, 1]), arm_start=jnp.array([10, 50]))
    assert np.asarray(_serialize(os, [True, True], q)[0]).tolist() == [True, False]


def test_when_both_motions_collide_the_closer_one_holds(scene, solo_query):
    """Both arms' own motions collide: the one that comes closer holds (the other moves with more
    clearance). Equally close: the later-started arm holds, and keeps holding on the next ticks
    even if it started first (no tick-by-tick swaps, each of which lets both arms move)."""
    f, data_at = solo_query
    right, plan = _swing(scene)
    min_dist, collide, solo, now = f(data_at(right), jnp.asarray(plan))
    _, _, solo_near, _ = f(data_at(right), jnp.asarray(_swing(scene, waist=-1.0)[1]))
    os = oracle.init(scene)._replace(arm_task=jnp.array([0, 1]), arm_start=jnp.array([10, 50]))
    # the right arm's own motion collides too, less deeply than the left's (-1 cm) or more
    for right_solo, held in ((solo_near[0], [True, False]), (solo[0] - 0.01, [False, True])):
        q = (min_dist, collide, jnp.stack([solo[0], right_solo]), now)
        assert np.asarray(_serialize(os, [True, True], q)[0]).tolist() == held
    tie = (min_dist, collide, jnp.stack([solo[0], solo[0]]), now)
    paused, _ = _serialize(os, [True, True], tie)
    assert np.asarray(paused).tolist() == [False, True]
    os = os._replace(paused=paused, arm_start=jnp.array([50, 10]))          # now the left is the later one
    assert np.asarray(_serialize(os, [True, True], tie)[0]).tolist() == [False, True]


def test_a_busy_arm_waits_a_bounded_time_behind_an_idle_one(scene, solo_query):
    """The right arm is idle where the left arm's motion goes (the old rule: no hold at all). The
    left arm holds for idle_wait ticks in a row, then goes on; a clear tick resets the count."""
    f, data_at = solo_query
    right, plan = _swing(scene)
    q = f(data_at(right), jnp.asarray(plan))
    os = oracle.init(scene)._replace(arm_task=jnp.array([0, -1]), arm_start=jnp.array([10, -1]))
    held = []
    for _ in range(CFG.idle_wait + 3):
        paused, waited = _serialize(os, [True, False], q)
        held.append(bool(paused[0]))
        assert not bool(paused[1])
        os = os._replace(paused=paused, waited=waited)
    assert held == [True] * CFG.idle_wait + [False] * 3
    home = np.asarray(scene.home_qpos14, np.float32)
    clear = f(data_at(home), jnp.asarray(np.tile(home, (scene.cfg.contact_horizon, 1))))
    paused, waited = _serialize(os, [True, False], clear)
    assert not np.asarray(paused).any() and np.asarray(waited).tolist() == [0, 0]
    assert bool(_serialize(os._replace(waited=waited), [True, False], q)[0][0])     # waits again
