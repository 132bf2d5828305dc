"""The scripted dual-arm expert: a branchless per-arm pick-and-place state machine with closed-form IK.

Each arm runs its own copy of one schedule of eight segments (durations in
ticks, `ExpertConfig`):

    reach -> descend -> close -> lift -> transport -> place -> release -> retreat -> (idle)

The motion of a command is a list of nine joint-space keyframes K[0..8]
(6 joints + normalised gripper): K[0] is where the arm was commanded to be
when the command started, K[i+1] the pose at the end of segment i, reached
by a minimum-jerk blend from K[i]. The keyframes come from `sim_mjx.ik`
(closed form), so the expert always knows its whole remaining trajectory:
`plan[h]` is exactly what it will emit h ticks from now if nothing unexpected
happens. It stays reactive where it matters: the object pose is re-read every
tick until the fingers start to close (so not-yet-started keyframes follow it,
and `sim_mjx.grasp` keeps the open fingers off any object beside it),
and after lift and after transport it checks the object is still in the hand;
if not, it starts over (up to `max_retries`), then gives up and retreats.

Everything is `jnp.where` on the integer segment index: no Python control flow
on traced values. Write-once single-env functions; vmap over envs.

Primitive labels (`PRIMITIVES`, fixed order): idle=0, reach=1, grasp=2
(descend and close), lift=3, transport=4, place=5, release=6, retreat=7.
A completion event (verb, arm, slot, tick) fires on the tick a release ends.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.sections import check_section, ranged
from sim_mjx import grasp, ik, objects, precision
from sim_mjx.scene import Scene

PRIMITIVES = ("idle", "reach", "grasp", "lift", "transport", "place", "release", "retreat")
SEGMENTS = ("reach", "descend", "close", "lift", "transport", "place", "release", "retreat")
SEGMENT_PRIMITIVE = (1, 2, 2, 3, 4, 5, 6, 7)
VERBS = ("place",)  # verb ids a Command may carry; the stream composer may give them meaning
_LIFT, _TRANSPORT, _RELEASE, _RETREAT = (SEGMENTS.index(s) for s in ("lift", "transport", "release", "retreat"))
_DESCEND, _CLOSE = SEGMENTS.index("descend"), SEGMENTS.index("close")
# gripper command at the end of each segment (1 open, 0 closed); K[0] keeps the current one
_GRIP_END = (1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Timing (ticks at the control rate) and clearances (m) of the scripted expert.

    plan_horizon: ticks of look-ahead in `info["plan"]` (at most one command's schedule length).
    approach_height: finger tips above the object top at the pre-grasp pose.
    palm_clearance: palm kept above the object top when grasping tall objects.
    carry_clearance / release_clearance: object bottom above the receptacle rim while carrying / at release.
    min_pitch_deg: flattest gripper pitch the IK may use (90 = straight down) when a target is far.
    hold_radius: object centre within this distance of the pinch point counts as held.
    """
    plan_horizon: int = ranged(16, lo=1)
    reach_ticks: int = ranged(40, lo=1, hi=1000)
    descend_ticks: int = ranged(25, lo=1, hi=1000)
    close_ticks: int = ranged(15, lo=1, hi=1000)
    lift_ticks: int = ranged(25, lo=1, hi=1000)
    transport_ticks: int = ranged(45, lo=1, hi=1000)
    place_ticks: int = ranged(20, lo=1, hi=1000)
    release_ticks: int = ranged(12, lo=1, hi=1000)
    retreat_ticks: int = ranged(35, lo=1, hi=1000)
    approach_height: float = ranged(0.05, lo=0.0, hi=0.3)
    palm_clearance: float = ranged(0.008, lo=0.0, hi=0.1)
    carry_clearance: float = ranged(0.04, lo=0.0, hi=0.3)
    release_clearance: float = ranged(0.02, lo=0.0, hi=0.3)
    min_pitch_deg: float = ranged(30.0, lo=0.0, hi=90.0)
    hold_radius: float = ranged(0.06, lo=0.0, lo_open=True)
    max_retries: int = ranged(2, lo=0, hi=10)

    @property
    def durations(self) -> tuple[int, ...]:
        return tuple(getattr(self, f"{s}_ticks") for s in SEGMENTS)

    @property
    def schedule_ticks(self) -> int:
        """Ticks one pick-and-place spans without retries: the most look-ahead the planner has."""
        return sum(self.durations)

    def validate(self) -> None:
        if self.plan_horizon > self.schedule_ticks:
            raise ConfigError(f"expert.plan_horizon: expected an int <= {self.schedule_ticks} (the ticks one "
                              f"pick-and-place schedule spans), got {self.plan_horizon}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Command:
    """What one arm is asked to do (batch the two arms on a leading axis [2]).

    active: bool; cmd_id: int32, a command is executed once per distinct id; slot: int32 object slot;
    target [3]: xy where the object goes, z the rim height its bottom must clear (0 on the table);
    target_axis [2]: horizontal direction the object's long side should take when released (zeros: keep
    the grasp orientation); verb: int32 carried into the completion event.
    """
    active: jax.Array
    cmd_id: jax.Array
    slot: jax.Array
    target: jax.Array
    target_axis: jax.Array
    verb: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ArmState:
    """Per-arm machine state (leading axis [2] inside ExpertState).

    busy: executing a command; tau: ticks since it started; keys [9,7]: joint+gripper keyframes;
    last_id: id of the last accepted command; slot, target [3], target_axis [2], verb: the latched command;
    obj_pos [3] (the grasp point), obj_top, obj_bottom, spread [3], opening (finger travel, m): the
    latched grasp (until the fingers close; `sim_mjx.grasp` moves it off a neighbouring object);
    retries: restarts used; aborted: gave up (no completion event).
    """
    busy: jax.Array
    tau: jax.Array
    keys: jax.Array
    last_id: jax.Array
    slot: jax.Array
    target: jax.Array
    target_axis: jax.Array
    verb: jax.Array
    obj_pos: jax.Array
    obj_top: jax.Array
    obj_bottom: jax.Array
    spread: jax.Array
    opening: jax.Array
    retries: jax.Array
    aborted: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ExpertState:
    """arms: ArmState with leading axis [2]; tick: int32 control ticks since expert_init."""
    arms: ArmState
    tick: jax.Array


def command(slot, target, cmd_id=1, active=True, verb=0, target_axis=(0.0, 0.0)) -> Command:
    """One arm's Command (arrays, traceable)."""
    return Command(active=jnp.asarray(active, bool), cmd_id=jnp.asarray(cmd_id, jnp.int32),
                   slot=jnp.asarray(slot, jnp.int32), target=jnp.asarray(target, jnp.float32),
                   target_axis=jnp.asarray(target_axis, jnp.float32), verb=jnp.asarray(verb, jnp.int32))


def receptacle_command(scene: Scene, slot, name: str, cmd_id=1, verb=0) -> Command:
    """Command putting the object in `slot` into receptacle `name`, its long side along the diagonal
    (the longest straight line that fits)."""
    target = receptacle_target(scene, name)
    r = scene.receptacles[name]
    diag = np.asarray(r.half_size[:2], np.float32) / np.linalg.norm(r.half_size[:2])
    return command(slot, target, cmd_id=cmd_id, verb=verb, target_axis=diag)


def receptacle_target(scene: Scene, name: str) -> np.ndarray:
    """Command.target [3] for dropping into receptacle `name`: its centre xy, its rim height."""
    if name not in scene.receptacles:
        raise ConfigError(f"expert target: expected a receptacle in {sorted(scene.receptacles)}, got {name!r}")
    r = scene.receptacles[name]
    return np.array([r.pos[0], r.pos[1], r.pos[2] + r.half_size[2]], np.float32)


def idle_commands() -> Command:
    """Commands [2] leaving both arms idle."""
    c = command(0, jnp.zeros(3), cmd_id=-1, active=False)
    return stack_commands(c, c)


def stack_commands(left: Command, right: Command) -> Command:
    """Commands [2] from one Command per arm."""
    return jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), left, right)


@dataclasses.dataclass(frozen=True)
class _Constants:
    """Host-side numbers derived once per scene."""
    geom: ik.ArmGeometry          # stacked [2]
    ee_site: np.ndarray           # [2]
    finger_qadr: np.ndarray       # [2]
    slot_body: np.ndarray         # [S]
    slot_geom: np.ndarray         # [S]
    slot_kind: np.ndarray         # [S] index into objects.KINDS
    palm_back: float              # palm front face behind the pinch point, along the gripper axis (m)
    tip_ahead: float              # finger tips ahead of the pinch point (m)
    cup: np.ndarray               # [V,3] hull vertices (for the vertical extent of hull objects)
    pad_offset: float             # finger pad centre beyond the finger's travel, across the fingers (m)
    pad_radius: float             # finger pad half width, seen from above (m)
    cup_radius: float             # a hull object's rim radius, seen from above (m)
    full_open: float              # finger travel from closed to fully open (m)


@functools.lru_cache(maxsize=8)
def _constants(scene: Scene) -> _Constants:
    m = scene.model
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    site_x = float(m.site_pos[scene.ee_site[0], 0])
    palm = gid("left/palm")
    palm_front = float(m.geom_pos[palm, 0] + m.geom_size[palm, 0])
    pad = gid("left/finger_a_pad")
    tip = float(m.body_pos[m.geom_bodyid[pad], 0] + m.geom_pos[pad, 0] + m.geom_size[pad, 0])
    cup = objects.cup_vertices(scene.cfg.cup_sides)
    return _Constants(
        geom=ik.stack([ik.arm_geometry(m, s) for s in ("left", "right")]),
        ee_site=np.asarray(scene.ee_site), finger_qadr=np.asarray(scene.gripper_qpos_adr[:, 0]),
        slot_body=np.asarray(scene.slot_body), slot_geom=np.asarray(scene.slot_geom),
        slot_kind=np.array([objects.KINDS.index(k) for k in scene.slot_kind], np.int32),
        palm_back=site_x - palm_front, tip_ahead=tip - site_x,
        cup=np.asarray(cup, np.float32),
        pad_offset=float(abs(m.geom_pos[pad, 1])), pad_radius=float(m.geom_size[pad, 2]),
        cup_radius=float(np.linalg.norm(cup[:, :2], axis=1).max()),
        full_open=float(scene.finger_travel))


def expert_init(scene: Scene, q14=None) -> ExpertState:
    """Both arms idle, holding `q14` [14] (default the scene's home pose)."""
    q14 = jnp.asarray(scene.home_qpos14 if q14 is None else q14, jnp.float32)
    hold = jnp.stack([q14[0:7], q14[7:14]])                       # [2,7]
    z = jnp.zeros((2,), jnp.float32)
    arms = ArmState(
        busy=jnp.zeros((2,), bool), tau=jnp.zeros((2,), jnp.int32),
        keys=jnp.broadcast_to(hold[:, None, :], (2, 9, 7)), last_id=jnp.full((2,), -1, jnp.int32),
        slot=jnp.zeros((2,), jnp.int32), target=jnp.zeros((2, 3)), target_axis=jnp.zeros((2, 2)),
        verb=jnp.zeros((2,), jnp.int32),
        obj_pos=jnp.zeros((2, 3)), obj_top=z, obj_bottom=z, spread=jnp.zeros((2, 3)),
        opening=jnp.full((2,), scene.finger_travel, jnp.float32),
        retries=jnp.zeros((2,), jnp.int32), aborted=jnp.zeros((2,), bool))
    return ExpertState(arms=arms, tick=jnp.zeros((), jnp.int32))


# ---- schedule ------------------------------------------------------------------------------------

def _min_jerk(s):
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _segment_at(cum, tau):
    """Segment index [0, 7] that tick `tau` falls in (7 once the schedule is over)."""
    return jnp.minimum(jnp.sum(tau >= cum[1:]), 7)


def _target_at(keys, cum, dur, tau):
    """[7] commanded joints+gripper at schedule tick `tau` (holds K[8] after the end)."""
    seg = _segment_at(cum, tau)
    s = jnp.clip((tau - cum[seg]) / dur[seg], 0.0, 1.0)
    return keys[seg] + _min_jerk(s) * (keys[seg + 1] - keys[seg])


# ---- object geometry -----------------------------------------------------------------------------

def _object_geometry(c: _Constants, mjx_model, data, slot, g: ik.ArmGeometry):
    """Latchable facts about the object in `slot`: (centre [3], grasp point [3], top and bottom
    heights, finger direction [3], finger opening (m)).

    The finger closing direction is horizontal: across a box's narrower side, across a capsule's
    axis, and for round objects perpendicular to the arm's reach (so wrist_rotate stays near 0);
    `grasp.choose` changes it, the grasp point or the opening only where the open fingers would
    land on another object.
    """
    bodies, geoms = jnp.asarray(c.slot_body), jnp.asarray(c.slot_geom)
    kind = jnp.asarray(c.slot_kind)[slot]
    pos, rot = data.xpos[bodies[slot]], data.xmat[bodies[slot]].reshape(3, 3)
    size = mjx_model.geom_size[geoms[slot]]
    # vertical half extent per kind, for any orientation
    half_box = jnp.abs(rot[2]) @ size
    half_cap = size[0] + size[1] * jnp.abs(rot[2, 2])
    cup_z = jnp.asarray(c.cup) @ rot[2]
    kinds = objects.KINDS
    top = jnp.select([kind == kinds.index("box"), kind == kinds.index("capsule"), kind == kinds.index("hull")],
                     [half_box, half_cap, cup_z.max()], size[0])
    bottom = jnp.select([kind == kinds.index("box"), kind == kinds.index("capsule"), kind == kinds.index("hull")],
                        [half_box, half_cap, -cup_z.min()], size[0])
    reach = pos[:2] - g.base_pos[:2]
    reach = reach / jnp.maximum(jnp.linalg.norm(reach), 1e-6)
    natural = jnp.array([-reach[1], reach[0], 0.0])

    def horizontal(v):
        v = v.at[2].set(0.0)
        n = jnp.linalg.norm(v)
        return jnp.where(n > 1e-3, v / jnp.maximum(n, 1e-6), natural)

    ax, ay = horizontal(rot[:, 0]), horizontal(rot[:, 1])
    near_square = jnp.abs(size[0] - size[1]) < 0.1 * jnp.maximum(size[0], size[1])
    box_dir = jnp.where(near_square, jnp.where(jnp.abs(ax @ natural) > jnp.abs(ay @ natural), ax, ay),
                        jnp.where(size[0] < size[1], ax, ay))
    cap_axis = horizontal(rot[:, 2])
    cap_dir = jnp.where(jnp.abs(rot[2, 2]) > 0.7, natural, jnp.array([-cap_axis[1], cap_axis[0], 0.0]))
    spread = jnp.select([kind == kinds.index("box"), kind == kinds.index("capsule")], [box_dir, cap_dir], natural)

    # the neighbours' footprints, and the target's own extent along and across the fingers
    all_pos = data.xpos[bodies]
    others = grasp.footprints(jnp.asarray(c.slot_kind), all_pos, data.xmat[bodies].reshape(-1, 3, 3),
                              mjx_model.geom_size[geoms], c.cup_radius)
    half_axis = others[1][slot]
    across = jnp.select([kind == kinds.index("box"), kind == kinds.index("hull")],
                        [jnp.abs(spread @ rot) @ size, c.cup_radius], size[0])
    # the target itself, and objects well above its top (in the other hand, or parked) are not in
    # the way of fingers going down to it
    skip = (jnp.arange(bodies.shape[0]) == slot) | (all_pos[:, 2] > pos[2] + top + grasp.ABOVE)
    grasp_p, spread, opening = grasp.choose(kind, pos, spread, half_axis, across, others, skip, c.full_open,
                                            c.pad_offset, c.pad_radius)
    return pos, grasp_p, pos[2] + top, pos[2] - bottom, spread, opening


# ---- one arm -------------------------------------------------------------------------------------

def _keyframes(cfg: ExpertConfig, c: _Constants, g: ik.ArmGeometry, st: ArmState, home7):
    """[8,7] keyframes K[1..8] from the latched object and target."""
    pitches = jnp.linspace(jnp.pi / 2, jnp.deg2rad(cfg.min_pitch_deg), 13)
    obj, top, bottom = st.obj_pos, st.obj_top, st.obj_bottom
    # grasp at the centre, but high enough that the palm clears a tall object's top
    grasp_z = jnp.maximum(obj[2], top - c.palm_back + cfg.palm_clearance)
    grasp_p = obj.at[2].set(grasp_z)
    q_grasp, pitch, _ = ik.solve_steepest(g, grasp_p, st.spread, pitches)
    # pre-grasp: back along the gripper axis so the descent is a straight approach
    reach = grasp_p[:2] - g.base_pos[:2]
    reach = reach / jnp.maximum(jnp.linalg.norm(reach), 1e-6)
    axis = jnp.concatenate([jnp.cos(pitch) * reach, -jnp.sin(pitch)[None]])
    back = (top + c.tip_ahead + cfg.approach_height - grasp_z) / jnp.maximum(jnp.sin(pitch), 0.5)
    q_pre, _ = ik.solve(g, grasp_p - back * axis, pitch, st.spread)
    hang = grasp_z - bottom                                      # pinch point above the object's bottom
    carry_z = jnp.maximum(st.target[2], top) + hang + cfg.carry_clearance
    q_lift, _, _ = ik.solve_steepest(g, grasp_p.at[2].set(carry_z), st.spread, pitches)
    # fingers close across the object's long side, so aligning that side with target_axis means
    # closing along its perpendicular
    ta = st.target_axis
    aligned = jnp.linalg.norm(ta) > 1e-6
    place_spread = jnp.where(aligned, jnp.array([-ta[1], ta[0], 0.0]) / jnp.maximum(jnp.linalg.norm(ta), 1e-6),
                             st.spread)
    over = st.target.at[2].set(carry_z)
    q_over, _, _ = ik.solve_steepest(g, over, place_spread, pitches)
    q_place, _, _ = ik.solve_steepest(g, st.target.at[2].add(hang + cfg.release_clearance), place_spread,
                                      pitches)
    joints = jnp.stack([q_pre, q_grasp, q_grasp, q_lift, q_over, q_place, q_place, home7[:6]])
    # open to the latched opening on the way down (full open unless grasp.choose narrowed it)
    grip = jnp.asarray(_GRIP_END).at[:2].multiply(st.opening / c.full_open)
    return jnp.concatenate([joints, grip[:, None]], axis=1)


def _arm_step(cfg: ExpertConfig, c: _Constants, mjx_model, data, arm, g, st: ArmState, cmd: Command,
              home7):
    """One tick of one arm. Returns (target [7], plan [H,7], new state, primitive, event_valid)."""
    dur = jnp.asarray(cfg.durations, jnp.int32)
    cum = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(dur)])
    end = cum[-1]
    current = _target_at(st.keys, cum, dur, st.tau)              # what the arm is being held at now

    # accept a new command when idle
    start = ~st.busy & cmd.active & (cmd.cmd_id != st.last_id)
    keys0 = st.keys.at[0].set(current)
    st = dataclasses.replace(
        st, busy=st.busy | start, tau=jnp.where(start, 0, st.tau),
        keys=jnp.where(start, keys0, st.keys), last_id=jnp.where(start, cmd.cmd_id, st.last_id),
        slot=jnp.where(start, cmd.slot, st.slot), target=jnp.where(start, cmd.target, st.target),
        target_axis=jnp.where(start, cmd.target_axis, st.target_axis), verb=jnp.where(start, cmd.verb, st.verb), retries=jnp.where(start, 0, st.retries),
        aborted=st.aborted & ~start)

    # watch the object until the fingers start closing
    seg = _segment_at(cum, st.tau)
    pos, grasp_p, top, bottom, spread, opening = _object_geometry(c, mjx_model, data, st.slot, g)
    watch = st.busy & (seg <= _DESCEND) & (st.tau < cum[_CLOSE])
    st = dataclasses.replace(
        st, obj_pos=jnp.where(watch, grasp_p, st.obj_pos), obj_top=jnp.where(watch, top, st.obj_top),
        obj_bottom=jnp.where(watch, bottom, st.obj_bottom), spread=jnp.where(watch, spread, st.spread),
        opening=jnp.where(watch, opening, st.opening))

    # refresh keyframes not yet started (K[k] for k > seg): continuous, since K[seg] stays put
    fresh = _keyframes(cfg, c, g, st, home7)
    later = (jnp.arange(1, 9) > seg)[:, None] & st.busy
    st = dataclasses.replace(st, keys=st.keys.at[1:].set(jnp.where(later, fresh, st.keys[1:])))

    # after lift and after transport: is the object still in the hand?
    ee = data.site_xpos[jnp.asarray(c.ee_site)[arm]]
    held = jnp.linalg.norm(pos - ee) < cfg.hold_radius
    check = st.busy & ~st.aborted & ((st.tau == cum[_LIFT + 1]) | (st.tau == cum[_TRANSPORT + 1]))
    lost = check & ~held
    retry = lost & (st.retries < cfg.max_retries)
    give_up = lost & ~retry
    here = st.keys.at[0].set(current)
    here_retreat = st.keys.at[_RETREAT].set(current.at[6].set(1.0))
    st = dataclasses.replace(
        st, tau=jnp.where(retry, 0, jnp.where(give_up, cum[_RETREAT], st.tau)),
        keys=jnp.where(retry, here, jnp.where(give_up, here_retreat, st.keys)),
        retries=st.retries + retry.astype(jnp.int32), aborted=st.aborted | give_up)

    seg = _segment_at(cum, st.tau)
    primitive = jnp.where(st.busy, jnp.asarray(SEGMENT_PRIMITIVE)[seg], 0)
    event = st.busy & ~st.aborted & (st.tau == cum[_RELEASE + 1])
    steps = jnp.where(st.busy, st.tau + 1 + jnp.arange(cfg.plan_horizon), end)
    plan = jax.vmap(lambda t: _target_at(st.keys, cum, dur, t))(steps)
    tau = jnp.where(st.busy, st.tau + 1, st.tau)
    st = dataclasses.replace(st, tau=tau, busy=st.busy & (tau < end))
    return plan[0], plan, st, primitive, event


@precision.physics
def expert_step(scene: Scene, mjx_model, data, state: ExpertState, commands: Command,
                cfg: ExpertConfig = ExpertConfig()):
    """One control tick of the expert for one env (vmap over envs).

    scene: the static Scene; mjx_model: this env's MJX model (e.g. `env.model_for(info)`, so slot
    sizes are the env's classes); data: this env's mjx.Data; commands: Command with leading axis [2]
    (left, right). Returns (action f32[14] ALOHA order, new state, info) where info holds
    "primitive" i32[2] (index into PRIMITIVES), "plan" f32[H,14] (plan[h] = action h ticks from now;
    plan[0] == action), "event" {"valid" bool[2], "verb", "arm", "slot", "tick" i32[2]} (a
    place-and-release finished this tick), "retries" i32[2], "aborted" bool[2].
    """
    check_section(cfg, "expert")
    c = _constants(scene)
    home = jnp.asarray(scene.home_qpos14, jnp.float32)
    homes = jnp.stack([home[0:7], home[7:14]])
    step = functools.partial(_arm_step, cfg, c, mjx_model, data)
    _, plan, arms, primitive, event = jax.vmap(step)(jnp.arange(2), c.geom, state.arms, commands, homes)
    plan14 = jnp.concatenate([plan[0], plan[1]], axis=-1)        # [H,14]
    low, high = jnp.asarray(scene.ctrl_low, jnp.float32), jnp.asarray(scene.ctrl_high, jnp.float32)
    plan14 = jnp.clip(plan14, low, high)
    info = {
        "primitive": primitive.astype(jnp.int32), "plan": plan14,
        "event": {"valid": event, "verb": arms.verb, "arm": jnp.arange(2, dtype=jnp.int32),
                  "slot": arms.slot, "tick": jnp.full((2,), state.tick, jnp.int32)},
        "retries": arms.retries, "aborted": arms.aborted,
    }
    return plan14[0], ExpertState(arms=arms, tick=state.tick + 1), info
