"""The policy's observation interface: what it may use each tick, built from the env State + StreamProgram.

`PolicyObs` is the one struct the policy reads; in simulation `observe` fills
it from the env, on a robot its drivers would fill the same fields:

    rgb u8[H,W,3]        head camera (SimConfig.camera must be on)
    seg i32[H,W]         per-pixel tracking mask: slot s >= 0, negative codes as sim_mjx.camera
    proprio f32[14]      ALOHA-order joints, grippers 0 closed .. 1 open
    t i32[]              control tick
    slot_uid i32[S]      tracked object id per slot, -1 absent (last-known identity, paper §3.5);
                         an object's class is NOT given: it has to be seen
    instr_ids i32[N,L]   instructions tokenized with a kind tag (<instr> foreground, <guard>,
    instr_mask bool[N,L] <recall> for recall and relocate); PAD / masked until spoken
    instr_spoken bool[N], instr_new bool[N] (spoken this tick)
    instr_query          memory.Query with fields [N]: each instruction's recall query as the
                         language front end parses it (active only for spoken recall kinds)
    done_valid bool[2], done_uid / done_class / done_dest i32[2]: the robot's own completions
                         this tick (arm a released what it held into receptacle done_dest)
    world                (mjx.Model, mjx.Data, rest heights f32[S]) for the skill executor's object-pose reads, or None
    teacher              `Teacher` (forced module outputs) or None

N = streams.MAX_INSTR. Completion events come from world facts (what each
gripper held and where it let go), tracked across ticks by `CompletionTracker`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import memory as memory_lib
from arms_jax.plumbing.errors import ConfigError
from models import tokenizer as tok
from sim_mjx import facts, objects, streams

KIND_TAG = {streams.FG: "<instr>", streams.GUARD: "<guard>", streams.RECALL_ORD: "<recall>",
            streams.RECALL_CLASS: "<recall>", streams.RECALL_ARM: "<recall>", streams.RELOCATE: "<recall>"}
TAG_POS = 1  # the kind tag follows BOS


class Teacher(NamedTuple):
    """Forced module outputs (teacher forcing, tests, oracle-through-policy runs).

    use_gate: replace the gate's on/off by `trigger` bool[N]; use_state: replace the
    embodied-state head's primitive i32[2] and collision bool; use_decision: replace
    the backbone's per-arm mode i32[2] (models.heads.ARM_MODES) whenever the backbone
    runs; use_target: replace its per-arm slot i32[2] (-1 none) and dest i32[2] the
    same way. All flags are bool[] (traceable).
    """
    use_gate: jax.Array
    trigger: jax.Array
    use_state: jax.Array
    primitive: jax.Array
    collision: jax.Array
    use_decision: jax.Array
    mode: jax.Array
    slot: jax.Array
    dest: jax.Array
    use_target: jax.Array


class PolicyObs(NamedTuple):
    """See the module docstring for fields and shapes."""
    rgb: jax.Array
    seg: jax.Array
    proprio: jax.Array
    t: jax.Array
    slot_uid: jax.Array
    instr_ids: jax.Array
    instr_mask: jax.Array
    instr_spoken: jax.Array
    instr_new: jax.Array
    instr_query: memory_lib.Query
    done_valid: jax.Array
    done_uid: jax.Array
    done_class: jax.Array
    done_dest: jax.Array
    world: Any = None
    teacher: Optional[Teacher] = None


def teacher(num_instr: int = streams.MAX_INSTR, trigger=None, primitive=None, collision=None,
            mode=None, slot=None, dest=None) -> Teacher:
    """A `Teacher` forcing exactly the outputs given (None = that module runs freely); an embodied state is
    forced whole (primitive with collision), and so is a target (slot with its destination)."""
    if (slot is None) != (dest is None):
        raise ConfigError("teacher: slot and dest force one target together: give both or neither")
    if (primitive is None) != (collision is None):
        raise ConfigError("teacher: primitive and collision force one embodied state together: give both or "
                          "neither")
    z = lambda v, shape, dt: jnp.zeros(shape, dt) if v is None else jnp.asarray(v, dt)  # noqa: E731
    return Teacher(use_gate=jnp.asarray(trigger is not None), trigger=z(trigger, (num_instr,), bool),
                   use_state=jnp.asarray(primitive is not None),
                   primitive=z(primitive, (2,), jnp.int32), collision=z(collision, (), bool),
                   use_decision=jnp.asarray(mode is not None), mode=z(mode, (2,), jnp.int32),
                   slot=jnp.full((2,), -1, jnp.int32) if slot is None else jnp.asarray(slot, jnp.int32),
                   dest=z(dest, (2,), jnp.int32), use_target=jnp.asarray(slot is not None))


# ----------------------------------------------------------------------------- instructions

def instruction_table(program: streams.StreamProgram, instr_len: int, split: str = "train",
                      class_names: tuple[str, ...] = objects.CLASS_NAMES) -> tuple[np.ndarray, np.ndarray]:
    """Host side, once per episode: (ids int32[N, L], mask bool[N, L]) of one unbatched program's
    instructions, each "<bos><tag>text<eos>" (tag by kind, see KIND_TAG); unused rows are PAD."""
    if np.ndim(program.in_valid) != 1:
        raise ConfigError(f"instruction_table program: expected one unbatched program, got in_valid of shape "
                          f"{np.shape(program.in_valid)}")
    ids = np.zeros((streams.MAX_INSTR, instr_len), np.int32)
    mask = np.zeros((streams.MAX_INSTR, instr_len), bool)
    valid = np.flatnonzero(np.asarray(program.in_valid))
    for n, (_, text, kind) in zip(valid, streams.instructions(program, split, class_names)):
        ids[n], mask[n] = encode_instruction(text, KIND_TAG[kind], instr_len)
    return ids, mask


def encode_instruction(text: str, tag: str, instr_len: int) -> tuple[np.ndarray, np.ndarray]:
    """The policy's encoding of one instruction: "<bos><tag>text<eos>" in instr_len tokens
    (ids int32[L], mask bool[L]); a text too long is cut, with an InstructionCutWarning."""
    tok.warn_if_cut(text, instr_len, 3, "policy.instr_len")
    return tok.encode(text, instr_len, prefix=(tag,))


def instruction_tables(programs: streams.StreamProgram, instr_len: int, split: str = "train"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """`instruction_table` of each program of a batch: ([B, N, L], [B, N, L])."""
    b = int(np.shape(programs.in_valid)[0])
    rows = [instruction_table(jax.tree.map(lambda x, i=i: np.asarray(x)[i], programs), instr_len, split)
            for i in range(b)]
    return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


def parse_queries(program: streams.StreamProgram) -> memory_lib.Query:
    """The recall query of every instruction (fields [N]), as oracle._resolve reads them.

    recall_ordinal / recall_class: verb "stowed" (the bin), the k-th from the first, "last" =
    the first from the last; recall_arm and relocate: the most recent match. Only the recall
    kinds are active.
    """
    kind = program.in_kind
    ordinal = program.in_ordinal
    by_ordinal = (kind == streams.RECALL_ORD) | (kind == streams.RECALL_CLASS)
    last = ordinal == len(streams.language.ORDINALS) - 1
    recall = program.in_valid & (kind >= streams.RECALL_ORD)
    return memory_lib.query(
        verb=jnp.where(kind == streams.RELOCATE, -1, streams.BIN),
        obj_class=jnp.where((kind == streams.RECALL_CLASS) | (kind == streams.RELOCATE), program.in_what, -1),
        arm=jnp.where(kind == streams.RECALL_ARM, program.in_arm, -1),
        k=jnp.where(by_ordinal, jnp.where(last, 0, jnp.maximum(ordinal, 0)), -1),
        from_last=by_ordinal & last, active=recall)


# ----------------------------------------------------------------------------- completions

class CompletionTracker(NamedTuple):
    """last_holder i32[S]: the arm that last held each slot's object (-1 none since it was let go)."""
    last_holder: jax.Array


def tracker_init(num_slots: int) -> CompletionTracker:
    return CompletionTracker(last_holder=jnp.full((num_slots,), -1, jnp.int32))


def track_completions(env, state, tracker: CompletionTracker) -> tuple[CompletionTracker, dict]:
    """World facts -> this tick's completion per arm: an object that arm held now rests in a receptacle.

    Returns (tracker, {"valid" bool[2], "uid", "class", "dest" i32[2]}); at most one event per arm
    (the lowest slot), one env.
    """
    scene, data, info = env.scene, state.pipeline_state, state.info
    present = info["slot_present"]
    rest_h = objects.rest_heights(info["slot_class"])
    proprio = env.proprio(data)
    held = facts.held_by(scene, data, present, rest_h, jnp.stack([proprio[6], proprio[13]]))
    contain = facts.containment(scene, data, present, rest_h)
    holder = jnp.where(held >= 0, held, tracker.last_holder)
    landed = present & (held < 0) & (contain >= 0) & (holder >= 0)      # [S]
    per_arm = landed[None, :] & (holder[None, :] == jnp.arange(2)[:, None])   # [2, S]
    valid = per_arm.any(-1)
    slot = jnp.argmax(per_arm, -1)
    ev = {"valid": valid, "uid": jnp.where(valid, info["slot_uid"][slot], -1),
          "class": jnp.where(valid, info["slot_class"][slot], -1), "dest": jnp.where(valid, contain[slot], -1)}
    served = (valid[:, None] & (slot[:, None] == jnp.arange(held.shape[0])[None, :])).any(0)
    return CompletionTracker(last_holder=jnp.where(served | ~present, -1, holder)), ev


# ----------------------------------------------------------------------------- observe

def observe(env, state, program: streams.StreamProgram, instr_ids: jax.Array, instr_mask: jax.Array,
            done: dict, with_world: bool = False, teacher_out: Optional[Teacher] = None) -> PolicyObs:
    """The `PolicyObs` of one env at the state's tick (call after `streams.stage`).

    instr_ids/instr_mask [N, L] from `instruction_table`; done: this tick's completions
    (`track_completions`); with_world: attach (mjx model, data, rest heights f32[S]) for the skill executor.
    """
    if "rgb" not in state.obs:
        raise ConfigError("sim.camera: expected True (the policy watches the head camera), got False")
    t = state.info["t"]
    spoken = program.in_valid & (program.in_tick <= t)
    new = program.in_valid & (program.in_tick == t)
    instr_mask = jnp.asarray(instr_mask, bool) & spoken[:, None]
    q = parse_queries(program)
    q = dataclasses.replace(q, active=q.active & spoken)
    world = ((env.model_for(state.info), state.pipeline_state, objects.rest_heights(state.info["slot_class"]))
             if with_world else None)
    return PolicyObs(
        rgb=state.obs["rgb"], seg=state.info["obj_id"], proprio=state.obs["proprio"], t=t,
        slot_uid=jnp.where(state.info["slot_present"], state.info["slot_uid"], -1),
        instr_ids=jnp.where(instr_mask, jnp.asarray(instr_ids, jnp.int32), tok.PAD), instr_mask=instr_mask,
        instr_spoken=spoken, instr_new=new, instr_query=q,
        done_valid=done["valid"], done_uid=done["uid"], done_class=done["class"], done_dest=done["dest"],
        world=world, teacher=teacher_out)


def synthetic_obs(t: jax.Array, image_hw: tuple[int, int], num_slots: int, instr_ids: jax.Array,
                  instr_mask: jax.Array, spoken: jax.Array, new: jax.Array, query: memory_lib.Query,
                  done_valid=None, done_uid=None, done_class=None, done_dest=None, slot_uid=None,
                  teacher_out: Optional[Teacher] = None) -> PolicyObs:
    """A `PolicyObs` without physics (tests, benchmarks, long-stream checks): a fixed pattern image
    whose seg shows slot s as a vertical band, proprio zero; everything else as given."""
    h, w = image_hw
    cols = jnp.arange(w)
    seg_row = (cols * num_slots // w).astype(jnp.int32)
    seg = jnp.broadcast_to(seg_row[None], (h, w))
    shade = ((seg + 2) * 37 + t % 7).astype(jnp.uint8)
    rgb = jnp.broadcast_to(shade[..., None], (h, w, 3))
    none2 = jnp.full((2,), -1, jnp.int32)
    spoken = jnp.asarray(spoken, bool)
    return PolicyObs(
        rgb=rgb, seg=seg, proprio=jnp.zeros((14,), jnp.float32), t=jnp.asarray(t, jnp.int32),
        slot_uid=jnp.arange(num_slots, dtype=jnp.int32) if slot_uid is None else jnp.asarray(slot_uid, jnp.int32),
        instr_ids=jnp.where(jnp.asarray(instr_mask) & spoken[:, None], instr_ids, tok.PAD),
        instr_mask=jnp.asarray(instr_mask, bool) & spoken[:, None],
        instr_spoken=spoken, instr_new=jnp.asarray(new, bool) & spoken, instr_query=query,
        done_valid=jnp.zeros((2,), bool) if done_valid is None else jnp.asarray(done_valid, bool),
        done_uid=none2 if done_uid is None else jnp.asarray(done_uid, jnp.int32),
        done_class=none2 if done_class is None else jnp.asarray(done_class, jnp.int32),
        done_dest=none2 if done_dest is None else jnp.asarray(done_dest, jnp.int32),
        world=None, teacher=teacher_out)
