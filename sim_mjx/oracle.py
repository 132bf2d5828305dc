"""The oracle: acts in a staged stream with the scripted expert, and labels every module.

Because the streams are constructed, the construction knows everything a
policy must infer; the oracle turns that into behaviour and labels:

* a **task table** fixed in size (one row per appearance, one per
  instruction): foreground items when the foreground is spoken, a guard task
  when a matching object appears after its guard was set (the trigger), and a
  recall / relocate task resolved from the *true executed history* at the
  moment it is spoken;
* **dispatch**: each free arm takes the best feasible pending task (spoken
  priority tier first, then arrival), so a fired guard goes to the free arm
  while the foreground continues, and pending guards are served by tier
  under overload; feasibility is reach (object and destination within the
  arm's radius); a task both free arms could do goes to the nearer one, and an
  arm still on its way to a lower-tier guard object turns to a more urgent
  one (`_preempt`);
* **serialization**: every tick the contact query runs on both arms'
  intended motion and on each arm's motion alone against the other arm where
  it stands (`contacts.solo_plan_distance`); on a predicted approach closer
  than `OracleConfig.hold_margin` the arm whose own motion causes it holds
  still until the path is clear (both: the one that comes closer; neither:
  the one already held, else the later-started one), and an arm moving into
  an idle one waits a bounded time (`_serialize`);
* **labels**: gate target per instruction slot, primitive per arm, the
  collision flag, the recall target, per-arm decision (mode, slot,
  destination) and completion events for the memory.

Single-env pure functions (vmap for a batch); `episode` scans a whole
episode and returns per-tick records.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sim_mjx import contacts, expert, facts, language, objects, streams
from sim_mjx.scene import ARM_X, ARM_Y

NT = streams.MAX_EVENTS + streams.MAX_INSTR      # task rows: appearances, then instructions
PENDING, ACTIVE, DONE, FAILED = range(4)
MODES = ("continue", "begin", "withhold")         # per-arm decision, as models.heads.ARM_MODES
HISTORY = 64                                      # completed actions the oracle remembers exactly (an episode has <= 9)
RECALL_PRIORITY = 1                               # recall / relocate tier (guards speak theirs)
VERB_OF_DEST = ("stowed", "boxed", "placed")     # a completed action's verb, by destination receptacle


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    """reach: max xy distance (m) from an arm's base for an object or destination it serves;
    shared_half_width: |x| (m) below which the table is both arms' space (see `_dispatch`);
    hold_margin: predicted arm-arm distance (m) under which an arm holds still (`_serialize`); wider
    than the collision label's `SimConfig.contact_margin`, since the arms track their planned
    targets only to about a centimetre and a hold at the label's margin comes too late;
    idle_wait: ticks in a row a busy arm holds before moving on past an idle arm (`_serialize`)."""
    reach: float = 0.60
    shared_half_width: float = 0.12
    hold_margin: float = 0.04
    idle_wait: int = 25
    expert: expert.ExpertConfig = expert.ExpertConfig(plan_horizon=16)


class OracleState(NamedTuple):
    """Task table [NT], per-arm assignment [2], exact history [HISTORY], the expert's state."""
    expert: expert.ExpertState
    task_valid: jax.Array
    task_kind: jax.Array       # language kind index
    task_uid: jax.Array        # object id acted on
    task_dest: jax.Array       # receptacle index
    task_prio: jax.Array
    task_release: jax.Array    # tick it became available (the trigger tick for guards)
    task_status: jax.Array
    task_arm: jax.Array
    task_start: jax.Array
    task_end: jax.Array
    task_xy: jax.Array         # [NT,2] where the object was when its task started
    arm_task: jax.Array        # [2] row or -1
    arm_cmd: jax.Array         # [2] command ids issued
    arm_start: jax.Array       # [2] tick the current task started
    hist_uid: jax.Array
    hist_arm: jax.Array
    hist_class: jax.Array
    hist_dest: jax.Array
    hist_tick: jax.Array
    hist_n: jax.Array
    paused: jax.Array          # [2]
    waited: jax.Array          # [2] ticks in a row held behind an idle arm
    last_action: jax.Array     # [14]
    prev_pinch: jax.Array      # [2,3]


def init(scene) -> OracleState:
    """Empty task table and history, both arms idle at home."""
    z = lambda n, v, d=jnp.int32: jnp.full((n,), v, d)  # noqa: E731
    return OracleState(
        expert=expert.expert_init(scene),
        task_valid=z(NT, False, bool), task_kind=z(NT, 0), task_uid=z(NT, -1), task_dest=z(NT, 0),
        task_prio=z(NT, 0), task_release=z(NT, -1), task_status=z(NT, PENDING), task_arm=z(NT, -1),
        task_start=z(NT, -1), task_end=z(NT, -1), task_xy=jnp.zeros((NT, 2), jnp.float32),
        arm_task=z(2, -1), arm_cmd=z(2, 0), arm_start=z(2, -1),
        hist_uid=z(HISTORY, -1), hist_arm=z(HISTORY, -1), hist_class=z(HISTORY, -1), hist_dest=z(HISTORY, -1),
        hist_tick=z(HISTORY, -1), hist_n=jnp.int32(0),
        paused=z(2, False, bool), waited=z(2, 0), last_action=jnp.asarray(scene.home_qpos14, jnp.float32),
        # a fresh mjx.Data has no site poses yet: the first tick's speed is unknown (0)
        prev_pinch=jnp.full((2, 3), jnp.nan, jnp.float32))


# ------------------------------------------------------------------ tasks

def _matches(program: streams.StreamProgram, n, e) -> jax.Array:
    """Whether appearance e's class satisfies instruction n's `what` (class or category)."""
    cls = program.ev_class[e]
    cat = jnp.asarray(streams.CLASS_CATEGORY)[cls]
    return jnp.where(program.in_by_class[n], cls == program.in_what[n], cat == program.in_what[n])


def _resolve(os: OracleState, program: streams.StreamProgram, n) -> jax.Array:
    """The object id instruction n (recall / relocate) refers to, from the executed history; -1 if none."""
    k = jnp.arange(HISTORY)
    done = k < os.hist_n
    kind = program.in_kind[n]
    stowed = done & (os.hist_dest == streams.BIN)
    by_class = stowed & (os.hist_class == program.in_what[n])
    by_arm = stowed & (os.hist_arm == program.in_arm[n])
    moved = done & (os.hist_class == program.in_what[n])
    sel = jnp.select([kind == streams.RECALL_ORD, kind == streams.RECALL_CLASS, kind == streams.RECALL_ARM],
                     [stowed, by_class, by_arm], moved)
    count = jnp.sum(sel)
    rank = jnp.cumsum(sel) - 1                      # 0-based order among the selected entries
    ordinal = program.in_ordinal[n]
    # first = 0, second = 1, last = count-1; arm and relocate queries take the latest entry
    want = jnp.where((kind == streams.RECALL_ORD) | (kind == streams.RECALL_CLASS),
                     jnp.where(ordinal == 2, count - 1, ordinal), count - 1)
    hit = sel & (rank == want)
    return jnp.where(hit.any() & (want >= 0) & (want < count), os.hist_uid[jnp.argmax(hit)], -1)


def _open_tasks(os: OracleState, program: streams.StreamProgram, t, slot_uid) -> OracleState:
    """Create the tasks that tick t brings: triggers of appearances, spoken instructions."""
    E = streams.MAX_EVENTS
    valid, kind, uid, dest, prio, rel = (os.task_valid, os.task_kind, os.task_uid, os.task_dest,
                                         os.task_prio, os.task_release)
    spoken = program.in_valid & (program.in_tick <= t)
    guard = spoken & (program.in_kind == streams.GUARD)
    for e in range(E):
        appears = program.ev_valid[e] & (program.ev_tick[e] == t)
        hits = jnp.array([guard[n] & _matches(program, n, e) & (program.in_tick[n] <= program.ev_tick[e])
                          for n in range(streams.MAX_INSTR)])
        best = jnp.argmax(jnp.where(hits, program.in_priority, -1))
        new = appears & hits.any() & ~valid[e]
        # the foreground claims objects present when it is spoken
        fg_now = jnp.array([program.in_valid[n] & (program.in_tick[n] == t) & (program.in_kind[n] == streams.FG)
                            & _matches(program, n, e) for n in range(streams.MAX_INSTR)])
        present = program.ev_valid[e] & (program.ev_tick[e] <= t)
        fg = present & fg_now.any() & ~valid[e] & ~new
        fg_n = jnp.argmax(fg_now)
        valid = valid.at[e].set(valid[e] | new | fg)
        kind = kind.at[e].set(jnp.where(new, streams.GUARD, jnp.where(fg, streams.FG, kind[e])))
        uid = uid.at[e].set(jnp.where(new | fg, program.ev_obj[e], uid[e]))
        dest = dest.at[e].set(jnp.where(new, program.in_dest[best], jnp.where(fg, program.in_dest[fg_n], dest[e])))
        prio = prio.at[e].set(jnp.where(new, program.in_priority[best], jnp.where(fg, 0, prio[e])))
        rel = rel.at[e].set(jnp.where(new | fg, t, rel[e]))
    for n in range(streams.MAX_INSTR):
        row = E + n
        now = program.in_valid[n] & (program.in_tick[n] == t) & (program.in_kind[n] >= streams.RECALL_ORD)
        target = _resolve(os, program, n)
        new = now & (target >= 0)
        valid = valid.at[row].set(valid[row] | new)
        kind = kind.at[row].set(jnp.where(new, program.in_kind[n], kind[row]))
        uid = uid.at[row].set(jnp.where(new, target, uid[row]))
        dest = dest.at[row].set(jnp.where(new, program.in_dest[n], dest[row]))
        prio = prio.at[row].set(jnp.where(new, RECALL_PRIORITY, prio[row]))
        rel = rel.at[row].set(jnp.where(new, t, rel[row]))
    return os._replace(task_valid=valid, task_kind=kind, task_uid=uid, task_dest=dest, task_prio=prio,
                       task_release=rel)


def _slot_of(slot_uid, uid) -> jax.Array:
    """Slot holding object id `uid` (-1 if none)."""
    hit = (slot_uid == uid) & (uid >= 0)
    return jnp.where(hit.any(), jnp.argmax(hit), -1)


def _arm_base(arm) -> jax.Array:
    return jnp.array([jnp.where(arm == 0, -ARM_X, ARM_X), ARM_Y])


def _reachable(cfg: OracleConfig, arm, xy) -> jax.Array:
    return jnp.linalg.norm(xy - _arm_base(arm)) <= cfg.reach


def _shared(cfg: OracleConfig, xy, dest) -> jax.Array:
    """Whether a task works in the space both arms reach: the middle of the table or the bin."""
    return (jnp.abs(xy[..., 0]) < cfg.shared_half_width) | (dest == streams.BIN)


def _task_geometry(scene, os: OracleState, slot_uid, obj_pos, contain):
    """Per task row [NT]: its object's slot (-1 gone), xy [NT,2], the xy that decides reach [NT,2], in its dest.

    An object resting in a receptacle is as reachable as the receptacle: the reach radius
    partitions the table between the arms, and an arm that serves a receptacle reaches all of
    it (a stow lands off-centre, or rolls, and must stay retrievable by a recall).
    """
    dest_xy = jnp.asarray(facts.receptacle_boxes(scene)[0][:, :2])
    slots = jax.vmap(lambda u: _slot_of(slot_uid, u))(os.task_uid)
    s = jnp.maximum(slots, 0)
    xy = obj_pos[s, :2]
    inside = contain[s]
    reach_xy = jnp.where((inside >= 0)[:, None], dest_xy[jnp.maximum(inside, 0)], xy)
    return slots, xy, reach_xy, inside == os.task_dest


def _feasible(cfg: OracleConfig, scene, os: OracleState, arm, t, geom) -> jax.Array:
    """bool[NT]: pending tasks arm `arm` may start now: released, object present and not yet in its
    destination, object and destination within the arm's reach, and (`_dispatch`) not in the shared
    space while the other arm works there."""
    dest_xy = jnp.asarray(facts.receptacle_boxes(scene)[0][:, :2])
    slots, xy, reach_xy, in_dest = geom
    other = os.arm_task[1 - arm]
    other_row = jnp.maximum(other, 0)
    other_shared = (other >= 0) & _shared(cfg, os.task_xy[other_row], os.task_dest[other_row])
    return (os.task_valid & (os.task_status == PENDING) & (os.task_release <= t) & (slots >= 0) & ~in_dest
            & ~(other_shared & _shared(cfg, xy, os.task_dest))
            & jax.vmap(lambda p: _reachable(cfg, arm, p))(reach_xy)
            & jax.vmap(lambda d: _reachable(cfg, arm, dest_xy[d]))(os.task_dest))


def _score(os: OracleState) -> jax.Array:
    """i32[NT] dispatch order: spoken tier first, then arrival, then row."""
    return os.task_prio * 100_000 - os.task_release * 10 - jnp.arange(NT)


def _assign(os: OracleState, arm, row, go, xy, t) -> OracleState:
    """Where `go`: arm `arm` starts task `row` (object at `xy` [NT,2]) at tick t with a new command id."""
    return os._replace(
        task_xy=os.task_xy.at[row].set(jnp.where(go, xy[row], os.task_xy[row])),
        task_status=os.task_status.at[row].set(jnp.where(go, ACTIVE, os.task_status[row])),
        task_arm=os.task_arm.at[row].set(jnp.where(go, arm, os.task_arm[row])),
        task_start=os.task_start.at[row].set(jnp.where(go, t, os.task_start[row])),
        arm_task=os.arm_task.at[arm].set(jnp.where(go, row, os.arm_task[arm])),
        arm_cmd=os.arm_cmd.at[arm].add(go.astype(jnp.int32)),
        arm_start=os.arm_start.at[arm].set(jnp.where(go, t, os.arm_start[arm])))


def _preempt(cfg: OracleConfig, scene, os: OracleState, t, geom, held) -> tuple[OracleState, jax.Array]:
    """At most one arm leaves a guard task for a more urgent one. Returns (state, began bool[2]).

    Spoken tiers order the guards (family D): an arm still on its way to a lower-tier object
    turns to the best higher-tier task that no free arm can take; its old task goes back to
    pending. "On its way" = the object is not held yet (`held` i32[S], facts.held_by now: the
    same fact that makes a grasp a served action) and transport has not begun. The urgent task
    is assigned here, not left to `_dispatch`, so that freeing the arm cannot hand it to the
    other arm while the freed one idles. The foreground is never preempted.
    """
    slots, xy = geom[0], geom[1]
    transport = sum(cfg.expert.durations[:4])                 # reach, descend, close, lift
    want, pick = [], []
    for arm in range(2):
        row = jnp.maximum(os.arm_task[arm], 0)
        other_free = os.arm_task[1 - arm] < 0
        urgent = (_feasible(cfg, scene, os, arm, t, geom) & (os.task_prio > os.task_prio[row])
                  & ~(other_free & _feasible(cfg, scene, os, 1 - arm, t, geom)))
        slot = slots[row]
        on_its_way = (os.expert.arms.busy[arm] & (os.expert.arms.tau[arm] < transport)
                      & ((slot < 0) | (held[jnp.maximum(slot, 0)] != arm)))
        want.append((os.arm_task[arm] >= 0) & (os.task_kind[row] == streams.GUARD) & on_its_way & urgent.any())
        pick.append(jnp.argmax(jnp.where(urgent, _score(os), jnp.iinfo(jnp.int32).min)))
    want, pick = jnp.stack(want), jnp.stack(pick)
    rows = jnp.maximum(os.arm_task, 0)
    # both could: the one on the less urgent task (ties: the left arm)
    arm = jnp.where(want[0] & want[1], jnp.where(os.task_prio[rows[1]] < os.task_prio[rows[0]], 1, 0),
                    jnp.where(want[0], 0, 1))
    go = want.any()
    row = rows[arm]
    arms = os.expert.arms
    os = os._replace(
        task_status=os.task_status.at[row].set(jnp.where(go, PENDING, os.task_status[row])),
        task_arm=os.task_arm.at[row].set(jnp.where(go, -1, os.task_arm[row])),
        task_start=os.task_start.at[row].set(jnp.where(go, -1, os.task_start[row])),
        # the expert accepts the new command from where the arm is commanded now (expert._arm_step)
        expert=dataclasses.replace(os.expert, arms=dataclasses.replace(
            arms, busy=arms.busy.at[arm].set(arms.busy[arm] & ~go))))
    return _assign(os, arm, pick[arm], go, xy, t), jnp.zeros((2,), bool).at[arm].set(go)


def _dispatch(cfg: OracleConfig, scene, os: OracleState, t, geom) -> tuple[OracleState, jax.Array]:
    """Give each free arm its best feasible task. Returns (state, began bool[2]).

    Besides reach, two rules keep the arms apart before the contact query has to:
    while one arm works in the shared space (`_shared`), the other does not start
    a task there; and a task both free arms could do goes to the arm whose base is
    nearer the object, since reaching across the table sweeps through the other
    arm's space, where an idle arm stands at home (the contact query only holds a
    busy arm). Holding an arm still on a predicted collision (in `tick`) is not
    enough on its own, since the held arm can stand in the other's path.
    """
    _, xy, _, _ = geom
    dist = jnp.stack([jnp.linalg.norm(xy - _arm_base(a), axis=-1) for a in range(2)], -1)   # [NT,2]
    began = jnp.zeros((2,), bool)
    for arm in range(2):
        free = os.arm_task[arm] < 0
        other_free = os.arm_task[1 - arm] < 0
        ok = (_feasible(cfg, scene, os, arm, t, geom)
              & ~(other_free & _feasible(cfg, scene, os, 1 - arm, t, geom) & (dist[:, 1 - arm] < dist[:, arm])))
        best = jnp.argmax(jnp.where(ok, _score(os), jnp.iinfo(jnp.int32).min))
        go = free & ok.any()
        os = _assign(os, arm, best, go, xy, t)
        began = began.at[arm].set(go)
    return os, began


def _footprint_radius(scene) -> np.ndarray:
    """f32[S]: the largest horizontal radius, at any yaw, of the classes each slot's kind hosts (m)."""
    def radius(c):
        if c.kind == "box":
            return float(np.hypot(c.size[0], c.size[1]))
        return float(c.size[0])                                   # sphere, capsule radius, hull rim
    return np.array([max(radius(c) for c in objects.CLASSES if c.kind == k) for k in scene.slot_kind],
                    np.float32)


DROP_WALL_GAP = 0.01    # m kept between a dropped object's footprint and the receptacle's inner wall


def drop_targets(scene, arm, slot, dest, contain) -> tuple[jax.Array, jax.Array]:
    """(target [3], long-side axis [2]) for dropping `slot`'s object into receptacle `dest`.

    Objects do not all aim at the centre (a second cup would land on the first,
    and two arms would meet over the bin): each drop goes to one half of the
    receptacle's long side, the arm's own side first, the other half when an
    odd number of objects already rests there. The offset from the centre is
    half the half-length, less where the object's footprint would then reach
    the wall (a 9 cm sponge in the 20 cm tray). Long (capsule) objects keep the
    centre and lie along the diagonal, the only line they fit on.
    """
    per_dest = [expert.receptacle_command(scene, 0, n) for n in language.RECEPTACLES]
    target = jnp.stack([c.target for c in per_dest])[dest]
    axis = jnp.stack([c.target_axis for c in per_dest])[dest]
    half_x = jnp.asarray(facts.receptacle_boxes(scene)[1][:, 0])[dest]
    count = jnp.sum(contain == dest)
    side = jnp.where(arm == 0, -1.0, 1.0) * jnp.where(count % 2 == 0, 1.0, -1.0)
    long = jnp.asarray([k == "capsule" for k in scene.slot_kind])[slot]
    offset = jnp.clip(half_x - jnp.asarray(_footprint_radius(scene))[slot] - DROP_WALL_GAP, 0.0, 0.5 * half_x)
    return target.at[0].add(jnp.where(long, 0.0, offset * side)), axis


def _commands(scene, os: OracleState, slot_uid, contain) -> expert.Command:
    """Each arm's expert command for its task (see `drop_targets`)."""
    cmds = []
    for arm in range(2):
        row = jnp.maximum(os.arm_task[arm], 0)
        slot = jnp.maximum(_slot_of(slot_uid, os.task_uid[row]), 0)
        dest = os.task_dest[row]
        target, axis = drop_targets(scene, arm, slot, dest, contain)
        cmds.append(expert.command(slot, target, cmd_id=os.arm_cmd[arm], active=os.arm_task[arm] >= 0,
                                   verb=dest, target_axis=axis))
    return expert.stack_commands(*cmds)


def _serialize(cfg: OracleConfig, os: OracleState, busy, min_dist, solo, now) -> tuple[jax.Array, jax.Array]:
    """Which arm holds still this tick. Returns (paused bool[2], waited i32[2]).

    busy bool[2]: the arm has a task; from `contacts.solo_plan_distance`: min_dist f32[H] along
    both arms' intended motion, solo f32[2,H] each arm's own motion against the other arm where it
    stands now, now f32 the distance now.

    A collision is predicted when the arms come closer than `cfg.hold_margin` now or along the
    joint motion. An arm *causes* it when it is busy and its own motion comes closer than the
    margin (and closer than now: moving out of a near touch is not the cause). On a collision, hold
      * the one arm that causes it: the other's motion is then clear of the held pose, whichever
        started first (holding the later arm lets the earlier one run into it);
      * both: the one whose own motion comes closer; no hold clears the path then, but the arm
        left moving has the larger clearance (ties as neither);
      * neither (both busy, their motions meet): the arm held last tick, else the later-started
        one; keeping the held arm stops holds from swapping tick by tick, each swap letting both
        arms move;
      * a busy arm moving into an idle one: at most `cfg.idle_wait` ticks in a row, then it goes
        on. The expert has no motion for an idle arm, which stands at home (where every task's
        retreat ends), so only its next task can clear the path: waiting longer would stall the
        task for nothing. The wait lets an arm that just came home settle; going on afterwards is
        safe unless the path touches (a still arm near the path is no violation).
    """
    margin = cfg.hold_margin
    collide = jnp.minimum(now, jnp.min(min_dist)) < margin
    closest = jnp.min(solo, -1)
    cause = busy & (closest < jnp.minimum(margin, now))
    later = jnp.where(os.arm_start[0] > os.arm_start[1], 0, 1)
    prev = jnp.where(os.paused[0], 0, jnp.where(os.paused[1], 1, later))
    deeper = jnp.where(closest[0] < closest[1], 0, jnp.where(closest[1] < closest[0], 1, prev))
    arm = jnp.where(cause[0] != cause[1], jnp.where(cause[0], 0, 1), jnp.where(cause.all(), deeper, prev))
    both = busy.all()
    want = collide & (both | cause.any())
    behind_idle = want & ~both
    count = jnp.where(behind_idle, os.waited[arm] + 1, 0)
    hold = want & ~(count > cfg.idle_wait)
    return jnp.zeros((2,), bool).at[arm].set(hold), jnp.zeros((2,), jnp.int32).at[arm].set(count)


# ------------------------------------------------------------------ one tick

class TickRecord(NamedTuple):
    """What one tick produced: labels for every module and the world facts for the rollout log.

    proprio and the camera frames are the observation the tick's action was chosen
    from (before the physics step); world facts are read after it.
    """
    action: jax.Array          # f32[14]
    proprio: jax.Array         # f32[14]
    trigger: jax.Array         # bool[N] gate target per instruction slot (on from the first frame showing the object)
    primitive: jax.Array       # i32[2]
    collision: jax.Array       # bool   predicted along the intended motion (SimConfig.contact_margin)
    min_dist: jax.Array        # f32    arm-arm distance now
    recall_target: jax.Array   # i32    object id of the open recall / relocate task, -1
    arm_mode: jax.Array        # i32[2] MODES
    arm_slot: jax.Array        # i32[2] slot the arm's task is about, -1
    arm_dest: jax.Array        # i32[2] its destination, -1
    event_valid: jax.Array     # bool[2] a place-and-release finished this tick
    event_uid: jax.Array       # i32[2]
    event_class: jax.Array     # i32[2]
    event_dest: jax.Array      # i32[2]
    slot_obj: jax.Array        # i32[S] object id in each slot, -1 empty
    containment: jax.Array     # i32[S]
    held_by: jax.Array         # i32[S]
    arm_speed: jax.Array       # f32[2]
    paused: jax.Array          # bool[2] held still (OracleConfig.hold_margin, `_serialize`)
    rgb: jax.Array | None = None    # u8[H,W,3] head camera (when the env renders)
    depth: jax.Array | None = None  # f16[H,W]
    seg: jax.Array | None = None    # i32[H,W] segmentation codes (sim_mjx.camera.seg_codes)


def tick(env, cfg: OracleConfig, state, os: OracleState, program: streams.StreamProgram):
    """One control tick of the oracle in a staged stream: stage, decide, act, label.

    state: the env's State (one env); returns (state, os, TickRecord).
    Contact queries per tick: one `contacts.solo_plan_distance` on the expert's plan (H =
    contact_horizon forward-kinematics poses, 3H + 1 arm-pair distance sets: joint, each arm
    alone, now) and one `contacts.arm_distance` after the step (the `min_dist` fact).
    """
    scene = env.scene
    seen = state.obs, state.info.get("obj_id")
    state = streams.stage(env, state, program)
    t = state.info["t"]
    data = state.pipeline_state
    model = env.model_for(state.info)
    slot_uid = jnp.where(state.info["slot_present"], state.info["slot_uid"], -1)
    obj_pos = facts.object_positions(scene, data)
    rest_h = jnp.asarray(objects.class_table()["rest_half_height"])[state.info["slot_class"]]
    contain = facts.containment(scene, data, state.info["slot_present"], rest_h)

    os = _open_tasks(os, program, t, slot_uid)
    geom = _task_geometry(scene, os, slot_uid, obj_pos, contain)
    grip = state.obs["proprio"][jnp.array([6, 13])]
    held = facts.held_by(scene, data, state.info["slot_present"], rest_h, grip)
    os, turned = _preempt(cfg, scene, os, t, geom, held)
    os, began = _dispatch(cfg, scene, os, t, geom)
    began = began | turned
    cmds = _commands(scene, os, slot_uid, contain)
    action, new_ex, info = expert.expert_step(scene, model, data, os.expert, cmds, cfg.expert)

    # serialize: one contact query (the plan's kinematics once; joint and solo distances)
    min_dist, collide, solo, now = contacts.solo_plan_distance(scene, model, data, info["plan"], scene.cfg)
    busy = os.arm_task >= 0
    paused, waited = _serialize(cfg, os, busy, min_dist, solo, now)
    keep = lambda old, new: jnp.where(paused.reshape((2,) + (1,) * (old.ndim - 1)), old, new)  # noqa: E731
    arms = jax.tree.map(keep, os.expert.arms, new_ex.arms)
    new_ex = dataclasses.replace(new_ex, arms=arms)
    held_action = jnp.concatenate([jnp.where(paused[0], os.last_action[:7], action[:7]),
                                   jnp.where(paused[1], os.last_action[7:], action[7:])])
    ev = info["event"]
    ev_valid = ev["valid"] & ~paused

    # completions -> history; a finished (or aborted) expert arm frees its task
    rows = jnp.maximum(os.arm_task, 0)
    status, end = os.task_status, os.task_end
    h_uid, h_arm, h_cls, h_dest, h_tick, h_n = (os.hist_uid, os.hist_arm, os.hist_class, os.hist_dest,
                                               os.hist_tick, os.hist_n)
    ev_uid = jnp.stack([os.task_uid[rows[a]] for a in range(2)])
    ev_slot = jax.vmap(lambda u: _slot_of(slot_uid, u))(ev_uid)
    ev_class = jnp.where(ev_slot >= 0, state.info["slot_class"][jnp.maximum(ev_slot, 0)], -1)
    ev_dest = jnp.stack([os.task_dest[rows[a]] for a in range(2)])
    for a in range(2):
        done = ev_valid[a] & busy[a]
        status = status.at[rows[a]].set(jnp.where(done, DONE, status[rows[a]]))
        end = end.at[rows[a]].set(jnp.where(done, t, end[rows[a]]))
        k = jnp.minimum(h_n, HISTORY - 1)
        h_uid = h_uid.at[k].set(jnp.where(done, ev_uid[a], h_uid[k]))
        h_arm = h_arm.at[k].set(jnp.where(done, a, h_arm[k]))
        h_cls = h_cls.at[k].set(jnp.where(done, ev_class[a], h_cls[k]))
        h_dest = h_dest.at[k].set(jnp.where(done, ev_dest[a], h_dest[k]))
        h_tick = h_tick.at[k].set(jnp.where(done, t, h_tick[k]))
        h_n = h_n + done.astype(jnp.int32)
    finished = busy & ~new_ex.arms.busy & ~paused
    failed = finished & new_ex.arms.aborted
    for a in range(2):
        status = status.at[rows[a]].set(jnp.where(failed[a] & (status[rows[a]] == ACTIVE), FAILED, status[rows[a]]))
    arm_task = jnp.where(finished, -1, os.arm_task)

    os = os._replace(expert=new_ex, task_status=status, task_end=end, arm_task=arm_task,
                     hist_uid=h_uid, hist_arm=h_arm, hist_class=h_cls, hist_dest=h_dest, hist_tick=h_tick,
                     hist_n=jnp.minimum(h_n, HISTORY), paused=paused, waited=waited,
                     last_action=held_action)
    state = env.step(state, held_action)

    # labels and facts of this tick
    guard_rows = jnp.arange(streams.MAX_EVENTS)
    # the trigger is what this tick's frame can show: it was rendered after the last tick's physics,
    # so an object staged at tick t first appears in the frame of t + 1
    open_guard = (os.task_valid[:streams.MAX_EVENTS] & (os.task_kind[:streams.MAX_EVENTS] == streams.GUARD)
                  & (os.task_status[:streams.MAX_EVENTS] <= ACTIVE) & (program.ev_tick[guard_rows] < t))
    # the gate target is visual: every spoken guard whose condition an open guard object meets is lit,
    # not only the best-priority one that opened its task in _open_tasks (ordering is the decision's job)
    spoken = program.in_valid & (program.in_tick <= t) & (program.in_kind == streams.GUARD)
    trig = jnp.array([jnp.any(open_guard & jnp.array([_matches(program, n, e) for e in range(streams.MAX_EVENTS)])
                              & (program.in_tick[n] <= program.ev_tick[guard_rows]))
                      & spoken[n] for n in range(streams.MAX_INSTR)])
    rec_rows = jnp.arange(streams.MAX_EVENTS, NT)
    rec_open = os.task_valid[rec_rows] & (os.task_status[rec_rows] <= ACTIVE)
    recall_target = jnp.where(rec_open.any(), os.task_uid[rec_rows][jnp.argmax(rec_open)], -1)
    arm_rows = jnp.maximum(os.arm_task, 0)
    has = os.arm_task >= 0
    mode = jnp.where(began, 1, jnp.where(has & ~paused, 0, 2))
    arm_slot = jnp.where(has, jax.vmap(lambda u: _slot_of(slot_uid, u))(os.task_uid[arm_rows]), -1)
    d1 = state.pipeline_state
    present = state.info["slot_present"]
    rest_h = jnp.asarray(objects.class_table()["rest_half_height"])[state.info["slot_class"]]
    proprio = state.obs["proprio"]
    rec = TickRecord(
        action=held_action, proprio=seen[0]["proprio"], trigger=trig, primitive=jnp.where(paused, 0, info["primitive"]),
        collision=collide, min_dist=contacts.arm_distance(scene, model, d1), recall_target=recall_target,
        arm_mode=mode, arm_slot=arm_slot, arm_dest=jnp.where(has, os.task_dest[arm_rows], -1),
        event_valid=ev_valid & busy, event_uid=ev_uid, event_class=ev_class, event_dest=ev_dest,
        slot_obj=jnp.where(present, state.info["slot_uid"], -1),
        containment=facts.containment(scene, d1, present, rest_h),
        held_by=facts.held_by(scene, d1, present, rest_h, jnp.stack([proprio[6], proprio[13]])),
        arm_speed=facts.arm_speed(scene, d1, os.prev_pinch), paused=paused,
        rgb=seen[0].get("rgb"), depth=seen[0].get("depth"), seg=seen[1])
    os = os._replace(prev_pinch=facts.pinch_points(scene, d1))
    return state, os, rec


def start(env, key: jax.Array):
    """(env state, oracle state) at the start of an episode (one env)."""
    state = env.reset(key)
    return state, init(env.scene)


def run(env, cfg: OracleConfig, state, os: OracleState, program: streams.StreamProgram, ticks: int):
    """Advance one env by `ticks` ticks (a `lax.scan`). Returns (state, os, TickRecord [ticks])."""
    def body(carry, _):
        s, o = carry
        s, o, r = tick(env, cfg, s, o, program)
        return (s, o), r
    (state, os), recs = jax.lax.scan(body, (state, os), None, length=ticks)
    return state, os, recs


def episode(env, cfg: OracleConfig, program: streams.StreamProgram, key: jax.Array, ticks: int):
    """Run one staged episode for `ticks` ticks from reset. Returns (final state, final os, TickRecord [T])."""
    state, os = start(env, key)
    return run(env, cfg, state, os, program, ticks)
