"""The rows of Table 2: baselines, ARMS, its ablations and the Oracle, as `eval.online.Agent`s.

Every learned row is the ARMS policy (arms_jax.policy) with the same backbone
and, by default, the same checkpoint, changed only through `PolicyConfig` (so all
rows share data and training budget), except Recognition→Controller, which wraps
it. A row can also have a model of its own, trained as the row (`arms train --row`
trains with `row_config(row, ...)`; `arms eval --row-ckpt ROW=RUN` reads it):

| row | PolicyConfig / wrapper |
|---|---|
| Fixed-rate VLA (sliding window) | backbone every `FIXED_RATE_STRIDE` ticks, no memory, no embodied-state segment |
| MemoryVLA | memory without agent tags (perceptual bank, K = 16, consolidation), hard interrupt (one task at a time), no embodied-state segment |
| SwitchVLA | no memory, hard interrupt (the newest task takes over and stops the other arm) |
| Recognition→Controller | the policy's front-end (gate, state head) with a naive controller forcing every decision; no memory, no embodied-state |
| ARMS | the checkpoint's PolicyConfig |
| w/o memory module, w/o agent-causal tags, memory w/o temporal order, w/o embodied-state head, hard interrupt | one field each |
| Oracle / Human | sim_mjx.oracle (scripted, not learned) |

`policy_agent(name, policy, params)` adapts any `arms_jax.policy.Policy` to
the Online runner: it stages the stream, tracks completions, builds the
`PolicyObs`, runs `batch_step` (one batch-level cond skips the backbone when
no env wakes), steps the env and records the world facts and the readouts the
Probe protocol needs. Its memory claims (Hist) are read from the final memory.

The ablation fields of a row (arms_jax.policy.SWITCHED) are data: `make_agent` builds
the row's Policy from the canonical config (those fields at their defaults) and hands
the row's `Switches` to the agent as part of its params, and `policy_agent` reuses
its init/tick functions per (policy, split, instructions, controller), so rows that
differ only in switches share one compiled rollout (eval.online caches per tick).
Recognition→Controller is one more such row: its naive controller is in every
policy program, forcing the decisions only of envs whose `force` flags say so
(a select, so the other rows' logs are unchanged); the diagnostic rows (FORCED)
share one program with the shadow oracle as its controller. The switches and those
flags are the agent's per-env params (`Agent.per_env`), so such rows also run
together in one batch, each env with its row's settings (`online.evaluate_rows`).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import observation as obs_lib
from arms_jax.plumbing.errors import ConfigError, did_you_mean
from arms_jax.policy_config import PolicyConfig
from eval.online import UNKNOWN_PINCH, Agent, oracle_agent, world_facts
from eval.rollout_log import MemoryClaim
from models import tokenizer as tok
from sim_mjx import objects, oracle, streams

FIXED_RATE_STRIDE = 10          # ticks between backbone calls of the Fixed-rate baseline (5 Hz at 50 Hz)
MEMORYVLA_CAPACITY = 16         # the perceptual memory bank of the MemoryVLA-style baseline

BASELINES: dict[str, Callable[[PolicyConfig], PolicyConfig]] = {
    "Fixed-rate VLA (sliding window)": lambda pc: dataclasses.replace(
        pc, backbone_stride=FIXED_RATE_STRIDE, memory_mode="none", embodied_state=False),
    "MemoryVLA": lambda pc: dataclasses.replace(
        pc, memory_mode="no_agent_tags", memory_capacity=MEMORYVLA_CAPACITY,
        memory_sentence_items=min(pc.memory_sentence_items, MEMORYVLA_CAPACITY), hard_interrupt=True,
        embodied_state=False),
    "SwitchVLA": lambda pc: dataclasses.replace(pc, memory_mode="none", hard_interrupt=True),
}
RECOGNITION_CONTROLLER = "Recognition→Controller"
ABLATIONS: dict[str, Callable[[PolicyConfig], PolicyConfig]] = {
    "w/o memory module": lambda pc: dataclasses.replace(pc, memory_mode="none"),
    "w/o agent-causal tags": lambda pc: dataclasses.replace(pc, memory_mode="no_agent_tags"),
    "memory w/o temporal order": lambda pc: dataclasses.replace(pc, memory_mode="no_temporal_order"),
    "w/o embodied-state head": lambda pc: dataclasses.replace(pc, embodied_state=False),
    "hard interrupt (no async concurrency)": lambda pc: dataclasses.replace(pc, hard_interrupt=True),
}
ARMS, ORACLE = "ARMS", "Oracle / Human"
TABLE2_ROWS = tuple(BASELINES) + (RECOGNITION_CONTROLLER, ARMS) + tuple(ABLATIONS) + (ORACLE,)
# Diagnostic rows (not in the default table): the ARMS policy with module outputs forced to what a
# shadow oracle, run on the same world, decides. With every output forced ("ARMS with oracle
# decisions") the row is the ceiling of the policy's wake logic, latching and skill executor, i.e.
# what perfect heads would score, and needs no trained weights; with one module's outputs forced
# and the rest the checkpoint's, the gain over ARMS is what that module's errors cost.
ORACLE_DECISIONS = "ARMS with oracle decisions"
# which Teacher outputs a row forces: (gate, embodied state, per-arm mode, per-arm slot + destination)
FORCED: dict[str, tuple[bool, bool, bool, bool]] = {
    ORACLE_DECISIONS: (True, True, True, True),
    "ARMS with oracle gate": (True, False, False, False),
    "ARMS with oracle embodied state": (False, True, False, False),
    "ARMS with oracle modes": (False, False, True, False),
    "ARMS with oracle targets": (False, False, False, True),
}
DIAGNOSTIC_ROWS = tuple(FORCED)
ALL_ROWS = TABLE2_ROWS + DIAGNOSTIC_ROWS
NO_FORCING = (False, False, False, False)
NAIVE_FORCING = (False, False, True, True)     # Recognition→Controller: its controller's decisions

# readouts kept per tick for the Probe protocol and the videos
POLICY_RECORD = ("gate_on", "primitive", "collision", "recall_uid", "arm_open", "backbone_called",
                 "memory_valid")


# rows that can have a model of their own (`arms train --row`): every learned row of the table
TRAINABLE_ROWS = tuple(r for r in TABLE2_ROWS if r != ORACLE)


def check_trainable(row: str, what: str) -> None:
    """A clear error unless `row` is a learned row of Table 2 (`what` names the flag)."""
    if row not in TRAINABLE_ROWS:
        raise ConfigError(f"{what}: expected a learned row of Table 2 ({', '.join(TRAINABLE_ROWS)}), got {row!r}"
                          + did_you_mean(row, TRAINABLE_ROWS))


# PolicyConfig fields of the control scheme: they act only when the policy runs (training is
# teacher-forced and never reads them), so rows that differ only in them train the same model
INFERENCE_ONLY = ("hard_interrupt", "backbone_stride")


def training_config(pc: PolicyConfig) -> PolicyConfig:
    """`pc` as training sees it: the INFERENCE_ONLY fields at their defaults."""
    default = PolicyConfig()
    return dataclasses.replace(pc, **{k: getattr(default, k) for k in INFERENCE_ONLY})


def trained_as(row: str, policy_cfg: PolicyConfig) -> bool:
    """Whether a run with `policy_cfg` was trained as `row` (everything the row changes that training
    reads is already in it), rather than being ARMS weights the row switches at evaluation time."""
    return training_config(row_config(row, policy_cfg)) == training_config(policy_cfg)


def row_config(row: str, base: PolicyConfig) -> PolicyConfig:
    """The PolicyConfig of a learned row of Table 2 (ARMS: `base` itself)."""
    if row == ARMS:
        return base
    if row == RECOGNITION_CONTROLLER:
        return dataclasses.replace(base, memory_mode="none", embodied_state=False)
    if row in FORCED:
        return dataclasses.replace(base, backbone_stride=0)
    fn = BASELINES.get(row) or ABLATIONS.get(row)
    if fn is None:
        raise ConfigError(f"eval row: expected one of {', '.join(ALL_ROWS)}, got {row!r}"
                          + did_you_mean(row, ALL_ROWS))
    cfg = fn(base)
    cfg.validate()
    return cfg


# ---------------------------------------------------------------- instructions of the split

def instruction_tables(programs, instr_len: int, split: str, path: Optional[str] = None) -> dict:
    """Host side: {"ids" i32[B,N,L], "mask" bool[B,N,L]}: each program's instructions rendered
    from the `split` templates (or a user template file `path`) and tokenized with their kind tag."""
    B = int(np.shape(programs.in_valid)[0])
    ids = np.zeros((B, streams.MAX_INSTR, instr_len), np.int32)
    mask = np.zeros((B, streams.MAX_INSTR, instr_len), bool)
    for b in range(B):
        prog = jax.tree.map(lambda x: np.asarray(x)[b], programs)
        valid = np.flatnonzero(prog.in_valid)
        for n, (_, text, kind) in zip(valid, streams.instructions(prog, split, objects.CLASS_NAMES, path)):
            ids[b, n], mask[b, n] = tok.encode(text, instr_len, prefix=(obs_lib.KIND_TAG[kind],))
    return {"ids": jnp.asarray(ids), "mask": jnp.asarray(mask)}


# ---------------------------------------------------------------- the ARMS policy as an Agent

class PolicyCarry(NamedTuple):
    ps: object                 # arms_jax.policy.PolicyState
    tracker: obs_lib.CompletionTracker
    pinch: jax.Array           # [2,3] last pinch points (arm speed)
    controller: object         # a controller's state (Recognition→Controller, oracle decisions) or zeros


def memory_claims(mem) -> tuple[MemoryClaim, ...]:
    """What a (host, unbatched) arms_jax.memory.Memory says the robot did, in its claimed order.

    Raw entries give (arm, obj_id, order); consolidated summary cells give their count of entries,
    the newest carrying the cell's last-known object id, the older ones none (obj_id -1), ordered
    over the cell's order range. Every completion the robot writes ended in a receptacle: "stow".
    """
    out = []
    for k in np.flatnonzero(np.asarray(mem.valid)):
        out.append((int(mem.order[k]), int(mem.arm[k]), int(mem.obj_id[k])))
    s = mem.summary
    for v, c, a in zip(*np.nonzero(np.asarray(s.count) > 0)):
        n = int(s.count[v, c, a])
        lo, hi = int(s.order_first[v, c, a]), int(s.order_last[v, c, a])
        arm = a if a < 2 else -1
        orders = np.linspace(lo, hi, n).round().astype(int) if lo >= 0 else np.full(n, -1)
        for j, o in enumerate(orders):
            out.append((int(o), int(arm), int(s.last_obj[v, c, a]) if j == n - 1 else -1))
    out.sort(key=lambda e: e[0])
    return tuple(MemoryClaim(arm, "stow", obj, rank) for rank, (_, arm, obj) in enumerate(out))


def policy_agent(name: str, policy, params, split: str = "heldout", instructions_path: Optional[str] = None,
                 controller: Optional["OracleDecisions"] = None, switches=None,
                 force: tuple[bool, bool, bool, bool] = NO_FORCING) -> Agent:
    """An `Agent` running `policy` (arms_jax.policy.Policy) with `params`; the env needs camera=True.

    switches: the row's arms_jax.policy.Switches (default: those of `policy.policy_cfg`). force: which of
    the controller's outputs replace the policy's (gate, embodied state, mode, slot + destination; see
    FORCED); the program's controller is `controller` (`OracleDecisions`), else `NaiveController`
    (Recognition→Controller: NAIVE_FORCING). Both travel in the agent's params ({"policy": params,
    "switches": ..., "force": bool[4]}), so agents of one policy and controller share their functions and
    compiled programs whatever their settings; both are per-env (`Agent.per_env`), so such agents also
    run in one batch (eval.online.evaluate_rows), env b with its row's."""
    from arms_jax.policy import Switches
    init, tick, host_extra, claims = _policy_program(policy, split, instructions_path, controller)
    sw = Switches.of(policy.policy_cfg) if switches is None else switches
    if len(force) != 4:
        raise ConfigError(f"policy_agent force: expected 4 flags (gate, state, mode, target), got {force!r}")
    return Agent(name, init, tick, params={"policy": params, "switches": sw,
                                           "force": jnp.asarray(force, bool)},
                 record=POLICY_RECORD, claims=claims, host_extra=host_extra, per_env=PER_ENV)


PER_ENV = ("switches", "force")     # a policy agent's per-env params


@functools.lru_cache(maxsize=8)
def _policy_program(policy, split: str, instructions_path: Optional[str], controller):
    """(init, tick, host_extra, claims) of `policy_agent`: one set per policy and controller (cached, so
    eval.online's compiled rollout, cached per tick function, is shared by every row that uses it)."""
    skill = policy.policy_cfg.executor == "skill"

    def the_controller(env):
        # without a controller of its own, the program carries the naive one for the envs that ask for it
        return controller if controller is not None else NaiveController(env.scene.num_slots)

    def init(env, params, key, state, extra):
        if "rgb" not in state.obs:
            raise ConfigError("sim.camera: expected True for a learned policy (it watches the head camera)")
        return PolicyCarry(ps=policy.init_state(key, env.scene.home_qpos14, params["switches"]),
                           tracker=obs_lib.tracker_init(env.scene.num_slots),
                           pinch=jnp.asarray(UNKNOWN_PINCH), controller=the_controller(env).init(env))

    def tick(env, params, states, carry: PolicyCarry, programs, extra):
        unstaged = states
        states = jax.vmap(lambda s, p: streams.stage(env, s, p))(states, programs)
        tracker, done = jax.vmap(lambda s, t: obs_lib.track_completions(env, s, t))(states, carry.tracker)
        obs = jax.vmap(lambda s, p, i, m, d: obs_lib.observe(env, s, p, i, m, d, with_world=skill))(
            states, programs, extra["ids"], extra["mask"], done)
        ctl = the_controller(env)
        ctrl, forced = jax.vmap(lambda c, o, p, s: ctl.decide(env, c, o, p, s))(
            carry.controller, obs, programs, unstaged)
        # each env forces what its row's flags say; an env forcing nothing is the same as no teacher,
        # select for select
        f4 = params["force"]
        forced = forced._replace(use_gate=forced.use_gate & f4[..., 0], use_state=forced.use_state & f4[..., 1],
                                 use_decision=forced.use_decision & f4[..., 2],
                                 use_target=forced.use_target & f4[..., 3])
        obs = obs._replace(teacher=forced)
        action, ps, info = policy.batch_step(params["policy"], carry.ps, obs)
        ctrl = jax.vmap(ctl.observe)(ctrl, info)
        states = jax.vmap(env.step)(states, action)
        f, pinch = jax.vmap(lambda s, p, prim: world_facts(env, s, p, prim))(states, carry.pinch,
                                                                              info["executed_primitive"])
        return states, PolicyCarry(ps, tracker, pinch, ctrl), f, info

    def host_extra(programs, split_):
        return instruction_tables(programs, policy.policy_cfg.instr_len, split_, instructions_path)

    def claims(carry: PolicyCarry):
        return memory_claims(carry.ps.memory)

    return init, tick, host_extra, claims


# ---------------------------------------------------------------- Recognition→Controller

class ControllerState(NamedTuple):
    handled: jax.Array     # bool[S] slots the controller already sent an arm to
    fired: jax.Array       # bool[] the gate fired on the previous tick


@dataclasses.dataclass(frozen=True)
class NaiveController:
    """A naive executor driven by the recognition front-end (no memory, no embodied state).

    Whenever the policy's gate fired on the previous tick or an instruction is new, every free
    arm is told to begin on the newest tracked object it has not handled yet, to the destination
    of the newest spoken instruction (its text parsed perfectly: the front-end "answers"). It
    never withholds, never orders by priority and never consults the past.
    """
    num_slots: int

    def init(self, env=None) -> ControllerState:
        return ControllerState(handled=jnp.zeros((self.num_slots,), bool), fired=jnp.zeros((), bool))

    def decide(self, env, st: ControllerState, obs, program, state=None) -> tuple[ControllerState, obs_lib.Teacher]:
        """One env: the decisions to force this tick (env and the world `state` are unused)."""
        visible = (obs.slot_uid >= 0) & ~st.handled
        newest = jnp.argmax(jnp.where(visible, obs.slot_uid, -1))
        spoken = obs.instr_spoken
        last = jnp.argmax(jnp.where(spoken, program.in_tick * 8 + jnp.arange(streams.MAX_INSTR), -1))
        go = visible.any() & (st.fired | obs.instr_new.any())
        mode = jnp.where(go, 1, 0) * jnp.ones((2,), jnp.int32)          # begin (a busy arm reads it as continue)
        slot = jnp.where(go, newest, -1) * jnp.ones((2,), jnp.int32)
        dest = program.in_dest[last] * jnp.ones((2,), jnp.int32)
        handled = st.handled.at[newest].set(st.handled[newest] | go)
        t = obs_lib.teacher(mode=mode, slot=slot, dest=dest)
        return st._replace(handled=handled), t

    def observe(self, st: ControllerState, info: dict) -> ControllerState:
        return st._replace(fired=info["gate_fire"].any())


# ---------------------------------------------------------------- ARMS with oracle decisions

@dataclasses.dataclass(frozen=True)
class OracleDecisions:
    """Forces every module of the policy with a shadow oracle's outputs on the same world.

    Each tick the oracle (sim_mjx.oracle.tick) runs on a copy of the env state before
    staging, as if it acted itself, and its labels become the `Teacher`: gate = its trigger
    targets, embodied state = its primitive and collision flag, decisions = its per-arm mode,
    slot and destination. The policy applies the decisions only when its own wake logic
    runs the backbone, and executes them with its own skill executor, so the row scores
    what perfect heads would: where it falls short of the Oracle row, the loss is in
    the policy's wake / latch / executor design, not in learning. The oracle's stepped
    copy is discarded; its task table drifts from the world where the policy does not
    follow (a begin the policy never woke for, a preemption it cannot make).
    """
    cfg: oracle.OracleConfig = oracle.OracleConfig()

    def init(self, env) -> oracle.OracleState:
        return oracle.init(env.scene)

    def decide(self, env, os: oracle.OracleState, obs, program, state) -> tuple[oracle.OracleState,
                                                                                obs_lib.Teacher]:
        """One env: (shadow oracle state, the Teacher of this tick)."""
        _, os, rec = oracle.tick(env, self.cfg, state, os, program)
        return os, obs_lib.teacher(trigger=rec.trigger, primitive=rec.primitive, collision=rec.collision,
                                   mode=rec.arm_mode, slot=rec.arm_slot, dest=rec.arm_dest)

    def observe(self, os: oracle.OracleState, info: dict) -> oracle.OracleState:
        return os


def make_agent(row: str, policy_cls, base_cfg: PolicyConfig, model_cfg, params, scene, split: str = "heldout",
               instructions_path: Optional[str] = None) -> Agent:
    """The Agent of any Table 2 row; `policy_cls` is arms_jax.policy.Policy (passed to keep imports light).

    The row's Policy has the canonical config and the row's switches are data, so consecutive rows
    that differ only in switches run the same compiled rollout (no retrace, no recompile), or one
    rollout together (eval.online.evaluate_rows)."""
    if row == ORACLE:
        return dataclasses.replace(oracle_agent(), name=ORACLE)
    from arms_jax.policy import Switches, canonical_config
    cfg = row_config(row, base_cfg)
    policy = policy_cls(canonical_config(cfg), model_cfg, scene.num_slots, scene)
    return policy_agent(row, policy, params, split, instructions_path,
                        controller=OracleDecisions() if row in FORCED else None, switches=Switches.of(cfg),
                        force=FORCED.get(row, NAIVE_FORCING if row == RECOGNITION_CONTROLLER else NO_FORCING))
