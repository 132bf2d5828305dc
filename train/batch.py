"""A loader batch (train/data.py) -> the ARMS policy's own inputs, teacher-forced, and the targets.

Training reads exactly what the policy reads at evaluation: each sample becomes an
`arms_jax.observation.PolicyObs` and an `arms_jax.policy.PolicyState`, and the
policy's own `perceive` and `context` build the prefix (image tokens, object
tokens pooled by the seg mask + recall pointer, instructions, fired-gate
segment, embodied-state sentence, memory sentence). Nothing here renders a
sentence itself, so a trained checkpoint matches the policy by construction.

Teacher forcing (what the labels replace, per sample at tick t):
    gate       on = labels.trigger & spoken guards (Teacher.use_gate)
    state      primitive / collision = labels.primitive / labels.collision (Teacher.use_state)
    memory     the loader's K newest completed self-actions up to and including t, written
               oldest first with `memory.write_many` (the policy writes the same events as
               they happen; the two agree whenever a stream has at most K events before t)
    recall     the newest spoken recall instruction is the pending query (served once
               labels.recall_target is -1); the pointer comes from the policy's exact retrieval

Instruction tokens: the loader encodes "<bos>text<eos>"; the policy encodes
"<bos><tag>text<eos>" (arms_jax.observation.instruction_table, tag by kind).
`instruction_tokens` inserts the tag in jit (text cut one byte earlier when it
fills the slot), which equals the policy's encoding for ASCII text.

Everything is per sample (no batch axis; the loss vmaps it). Actions are
normalised with the dataset's quantiles ([q01, q99] -> [-1, 1], train/normalize.py),
the same map the policy inverts with params["action_q01"/"action_q99"]; proprio
stays raw, as the policy reads it.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import context as ctx
from arms_jax import memory as memory_lib
from arms_jax import observation
from arms_jax.plumbing.errors import ConfigError, DataError
from arms_jax.policy import NUM_INSTR, Policy, PolicyState, Switches
from models import tokenizer as tok
from models.config import ModelConfig
from sim_mjx import objects, oracle
from train import normalize
from train.data import KIND_IDS, QUERY_FIELDS

NORM_KEYS = ("action", "proprio")
NORMALISED = ("action",)                         # what the model sees normalised (proprio: raw, as the policy)
DROPPABLE = (ctx.SEG_STATE, ctx.SEG_MEMORY)      # segments context dropout may remove
FROZEN = ("action_q01", "action_q99")            # set from the dataset, never trained
# loader kind id (train.data.KIND_IDS) -> the tag the policy's instruction encoding puts after BOS
_TAG_OF_KIND = {KIND_IDS["foreground"]: tok.INSTR, KIND_IDS["guard"]: tok.GUARD, KIND_IDS["recall"]: tok.RECALL}
assert set(_TAG_OF_KIND.values()) == {tok.special(t) for t in observation.KIND_TAG.values()}


@dataclasses.dataclass(frozen=True, eq=False)
class Tables:
    """Static pieces of one training setup (hashed by identity).

    policy: the Policy whose context is trained (executor "flow": training needs no scene).
    verb_map / class_map: loader vocabulary id -> the memory's verb (oracle.VERB_OF_DEST index)
    and class (objects.CLASS_NAMES index), -1 when the name is unknown to the policy.
    """
    policy: Policy
    verb_map: np.ndarray
    class_map: np.ndarray


def _vocab_map(names: Mapping[str, int], known: tuple[str, ...]) -> np.ndarray:
    out = np.full((max(names.values(), default=-1) + 1,), -1, np.int32)
    for name, i in names.items():
        out[i] = known.index(name) if name in known else -1
    return out


def num_slots_of(spec: Mapping[str, Any]) -> int:
    """S from a loader spec (labels.slot_obj [B, S]); DataError when the dataset lacks what the policy reads."""
    if "seg" not in spec or "slot_obj" not in spec["labels"]:
        raise DataError("dataset: expected segmentation masks and labels.slot_obj (a dataset made by "
                        "`arms data build`); the policy's object tokens need both")
    return int(spec["labels"]["slot_obj"][0][-1])


def make_tables(vocab: Mapping[str, Mapping[str, int]], policy_cfg: Any, model_cfg: ModelConfig,
                num_slots: int) -> Tables:
    """Tables for a loader's `vocab`, the run's policy and model sections and S object slots."""
    pol = Policy(dataclasses.replace(policy_cfg, executor="flow"), model_cfg, int(num_slots))
    return Tables(policy=pol, verb_map=_vocab_map(vocab["verb"], oracle.VERB_OF_DEST),
                  class_map=_vocab_map(vocab["obj_class"], objects.CLASS_NAMES))


def init_params(tables: Tables, key: jax.Array, action_stats: Any) -> dict:
    """`Policy.init_params` with the action quantiles set from the dataset (NormStats of "action")."""
    p = tables.policy.init_params(key)
    return {**p, "action_q01": jnp.asarray(action_stats.q01, jnp.float32),
            "action_q99": jnp.asarray(action_stats.q99, jnp.float32)}


def check_shapes(spec: Mapping[str, Any], mcfg: ModelConfig) -> None:
    """ConfigError / DataError unless a loader's batch `spec` fits the model config and the policy."""
    horizon = spec["action"][0][1]
    if horizon < mcfg.action_horizon:
        raise ConfigError(f"data.horizon: expected >= model.action_horizon ({mcfg.action_horizon}), got {horizon}")
    if spec["proprio"][0][-1] != mcfg.action_dim or spec["action"][0][-1] != mcfg.action_dim:
        raise ConfigError(f"model.action_dim: expected {spec['action'][0][-1]} (the dataset's joints), "
                          f"got {mcfg.action_dim}")
    trig = spec["labels"].get("trigger")
    if trig is not None and trig[0][-1] != NUM_INSTR:
        raise DataError(f"labels.trigger: expected one entry per instruction slot ({NUM_INSTR}), got {trig[0][-1]}")
    missing = [n for n in ("trigger", "primitive", "collision", "arm_mode", "arm_slot", "arm_dest")
               if n not in spec["labels"]]
    if missing:
        raise DataError(f"dataset labels: expected {', '.join(missing)} (a dataset made by `arms data build`)")
    num_slots_of(spec)


# ----------------------------------------------------------------------------- inputs

def normalize_sample(s: dict, norm: Mapping[str, normalize.NormStats]) -> dict:
    """Actions to the quantile-normalised range (other fields untouched)."""
    out = dict(s)
    for k in NORMALISED:
        out[k] = normalize.normalize(s[k].astype(jnp.float32), norm[k])
    return out


def _pad_slots(x: jax.Array, fill: Any) -> jax.Array:
    """[I, ...] -> [NUM_INSTR, ...]: the loader's slots are program slots (< NUM_INSTR), so slots past
    the policy's are always empty and fewer are padded empty."""
    x = x[:NUM_INSTR]
    pad = NUM_INSTR - x.shape[0]
    return x if pad == 0 else jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)])


def instruction_tokens(s: dict) -> tuple[jax.Array, jax.Array]:
    """The loader's "<bos>text<eos>" rows -> the policy's "<bos><tag>text<eos>" (ids [N, L], mask [N, L]),
    PAD and masked where no instruction is spoken."""
    ids, valid, kind = s["instr_ids"], s["instr_valid"], s["instr_kind"]
    L = ids.shape[-1]
    tag = jnp.zeros_like(kind)
    for k, t in _TAG_OF_KIND.items():
        tag = jnp.where(kind == k, t, tag)
    shifted = jnp.concatenate([ids[:, :1], tag[:, None], ids[:, 1:L - 1]], axis=1)
    full = ids[:, L - 1] != tok.PAD                      # the text filled the slot: the tag costs its last byte
    shifted = shifted.at[:, L - 1].set(jnp.where(full, tok.EOS, shifted[:, L - 1]))
    mask = (shifted != tok.PAD) & valid[:, None]
    ids = jnp.where(mask, shifted, tok.PAD).astype(jnp.int32)
    return _pad_slots(ids, tok.PAD), _pad_slots(mask, False)


def instruction_queries(s: dict) -> memory_lib.Query:
    """Each slot's recall query (fields [N]), active only where spoken."""
    f = {qf: _pad_slots(s[name], default) for name, (qf, default) in QUERY_FIELDS.items()}
    f["active"] = f["active"] & _pad_slots(s["instr_valid"], False)
    return memory_lib.Query(**f)


def _map(table: np.ndarray, ids: jax.Array) -> jax.Array:
    t = jnp.asarray(table if len(table) else np.full((1,), -1, np.int32))
    return jnp.where((ids >= 0) & (ids < len(t)), t[jnp.clip(ids, 0, len(t) - 1)], -1)


def policy_inputs(tables: Tables, s: dict, key: jax.Array, switches: Optional[Switches] = None
                  ) -> tuple[PolicyState, observation.PolicyObs]:
    """One loader sample -> (PolicyState before the tick, PolicyObs at tick t), teacher-forced as the
    module docstring says. Fields: rgb / seg are the newest frame. switches: the ablations of the
    model being trained (default: the tables' policy config's, `Switches.of`)."""
    pol = tables.policy
    lab = s["labels"]
    ids, mask = instruction_tokens(s)
    spoken = _pad_slots(s["instr_valid"], False)
    new = spoken & (_pad_slots(s["instr_age"], -1) == 0)
    q = instruction_queries(s)
    none2 = jnp.full((2,), -1, jnp.int32)
    teach = observation.Teacher(
        use_gate=jnp.asarray(True), trigger=lab["trigger"].astype(bool), use_state=jnp.asarray(True),
        primitive=lab["primitive"].astype(jnp.int32), collision=lab["collision"].astype(bool),
        use_decision=jnp.asarray(False), mode=jnp.zeros((2,), jnp.int32), slot=none2, dest=none2,
        use_target=jnp.asarray(False))
    obs = observation.PolicyObs(
        rgb=s["rgb"][-1], seg=s["seg"][-1].astype(jnp.int32), proprio=s["proprio"].astype(jnp.float32),
        t=s["tick"].astype(jnp.int32), slot_uid=lab["slot_obj"].astype(jnp.int32), instr_ids=ids,
        instr_mask=mask, instr_spoken=spoken, instr_new=new, instr_query=q,
        done_valid=jnp.zeros((2,), bool), done_uid=none2, done_class=none2, done_dest=none2, teacher=teach)

    ps = pol.init_state(key, jnp.zeros((14,), jnp.float32), switches)
    verb = _map(tables.verb_map, s["hist_verb"])
    mem = memory_lib.write_many(ps.memory, verb, s["hist_arm"], s["hist_obj_id"],
                                _map(tables.class_map, s["hist_obj_class"]), s["hist_tick"],
                                enable=s["hist_valid"] & (verb >= 0))
    # the pending recall: the newest spoken one (ties: the highest slot, as perceive picks)
    age = _pad_slots(s["instr_age"], -1)
    order = jnp.where(q.active, age * (NUM_INSTR + 1) - jnp.arange(NUM_INSTR), jnp.iinfo(jnp.int32).max)
    recall_slot = jnp.where(q.active.any(), jnp.argmin(order), -1).astype(jnp.int32)
    ps = dataclasses.replace(ps, memory=mem, recall_slot=recall_slot,
                             recall_served=lab["recall_target"] < 0 if "recall_target" in lab else jnp.ones((), bool))
    return ps, obs


def drop_vector(tables: Tables, key: jax.Array, p: float, switches: Optional[Switches] = None) -> jax.Array:
    """bool[NUM_SEG]: the fixed ablations of `switches` (default: the tables' policy config's), plus
    each DROPPABLE kind with probability p."""
    sw = Switches.of(tables.policy.policy_cfg) if switches is None else switches
    drop = ctx.policy_ablation(sw.memory_mode, sw.embodied_state)
    if p > 0:
        u = jax.random.uniform(key, (len(DROPPABLE),))
        drop = drop.at[jnp.array(DROPPABLE)].set(drop[jnp.array(DROPPABLE)] | (u < p))
    return drop


def ablate(c: ctx.Context, drop: jax.Array) -> ctx.Context:
    """Remove the segment kinds `drop` (bool[NUM_SEG]) from a built context, by the rule of
    `arms_jax.context.build`: positions stay, become PAD / zero / masked (equals building with them removed)."""
    gone = drop[c.segment_ids]
    return ctx.Context(tokens=jnp.where(gone, tok.PAD, c.tokens), embeds=jnp.where(gone[:, None], 0, c.embeds),
                       mask=c.mask & ~gone, segment_ids=c.segment_ids, use_embed=c.use_embed & ~gone)


def policy_forward(tables: Tables, params: dict, s: dict, key: jax.Array, drop: jax.Array,
                   switches: Optional[Switches] = None) -> tuple[ctx.Context, int, dict, observation.PolicyObs]:
    """Teacher-forced `perceive` + `context` (with `drop` applied) under `switches` (see
    policy_inputs): (context, object-token offset, percept dict, obs)."""
    ps, obs = policy_inputs(tables, s, key, switches)
    ps, p = tables.policy.perceive(params, ps, obs)
    c, obj_start = tables.policy.context(params, ps, obs, p)
    return ablate(c, drop), obj_start, p, obs


# ----------------------------------------------------------------------------- targets

def slot_target(lab: Mapping[str, jax.Array], slot_uid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per arm: (the policy's slot choice index [2]: labels.arm_slot, or S = "none" (decision.slot_of_choice),
    weight [2]: 0 where the label is unknown or names an empty slot)."""
    s = slot_uid.shape[0]
    a = lab["arm_slot"].astype(jnp.int32)
    known = lab["arm_mode"] >= 0 if "arm_mode" in lab else jnp.ones((2,), bool)
    ok = (a < 0) | ((a < s) & (slot_uid[jnp.clip(a, 0, s - 1)] >= 0))
    return jnp.where(a >= 0, jnp.clip(a, 0, s - 1), s), (known & ok).astype(jnp.float32)
