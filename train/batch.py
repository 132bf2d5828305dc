"""A loader batch (train/data.py) -> the model's inputs and the supervision targets.

Everything here is per sample (no batch axis; the train step vmaps it) and runs
inside `jit`: the loader has already tokenized the instructions, and the only
host work is `make_tables`, which pre-tokenizes the words the in-jit sentences
use (`arms_jax.sentences.Fragments`).

The prefix the backbone reads is one `arms_jax.context.Context`:

    image   vision tokens of the camera slots (slot 0 = the frame at t, then older
            frames; unused slots masked)                                  [Ncam*P]
    instr   the active instructions, I slots of L tokens                  [I*L]
    state   the embodied-state sentence, built from the labels at t
            (teacher forcing; a policy builds it from the state head)     [S]
    memory  "<memory>" + the newest C = min(data.history,
            policy.memory_capacity) completed self-actions, oldest first,
            one "; left arm stow banana" entry each                       [1 + C*E]

Actions and proprio are normalised with the dataset's quantile statistics
(train/normalize.py: [q01, q99] -> [-1, 1]); the model's chunk is the first
`model.action_horizon` ticks of the loader's `data.horizon`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import context as ctx
from arms_jax import sentences
from arms_jax.plumbing.errors import ConfigError
from models import tokenizer as tok
from models import heads
from models.config import ModelConfig
from train import normalize

GUARD_KIND, RECALL_KIND = 1, 2   # train.data.KIND_IDS
NORM_KEYS = ("action", "proprio")
DROPPABLE = (ctx.SEG_STATE, ctx.SEG_MEMORY)   # segments context dropout may remove


@dataclasses.dataclass(frozen=True, eq=False)
class Tables:
    """Static pieces of the in-jit sentences for one dataset vocabulary (hashed by identity).

    history: fragments "; ", arm names, " <verb>" per loader verb id, " <class>" per loader class id.
    state: `arms_jax.sentences.fragments()` (the embodied-state sentence).
    entry_len: tokens of one memory entry; memory_items: C entries in the memory segment.
    state_len: tokens of the state sentence. drop_kinds: segments always removed (policy ablations).
    memory_mode: `policy.memory_mode` (what the memory keeps; see arms_jax.memory).
    """
    history: sentences.Fragments
    state: sentences.Fragments
    entry_len: int
    memory_items: int
    state_len: int
    drop_kinds: tuple[int, ...]
    memory_mode: str


def _history_fragments(verbs: list[str], classes: list[str]) -> sentences.Fragments:
    pieces = [("", np.zeros(0, np.int32))]
    pieces += [(n, tok.encode_fragment(t)) for n, t in (("sep", "; "), ("arm:0", "left arm"),
                                                         ("arm:1", "right arm"), ("arm:-1", "an arm"))]
    pieces += [(f"verb:{i}", tok.encode_fragment(" " + v)) for i, v in enumerate(verbs)]
    pieces += [(f"class:{i}", tok.encode_fragment(" " + c.replace("_", " "))) for i, c in enumerate(classes)]
    width = max(len(p) for _, p in pieces)
    ids = np.zeros((len(pieces), width), np.int32)
    for r, (_, p) in enumerate(pieces):
        ids[r, :len(p)] = p
    return sentences.Fragments(ids=ids, lens=np.array([len(p) for _, p in pieces], np.int32),
                               rows={n: r for r, (n, _) in enumerate(pieces)}, classes=tuple(classes),
                               verbs=tuple(verbs), primitives=tuple(heads.PRIMITIVES))


def make_tables(vocab: Mapping[str, Mapping[str, int]], history: int, policy: Any) -> Tables:
    """Tables for a loader's `vocab` ({"verb": {name: id}, "obj_class": {name: id}}), its
    `data.history` K and a `policy` config section."""
    verbs = [v for v, _ in sorted(vocab["verb"].items(), key=lambda kv: kv[1])] or ["acted"]
    classes = [c for c, _ in sorted(vocab["obj_class"].items(), key=lambda kv: kv[1])] or ["object"]
    hist = _history_fragments(verbs, classes)
    longest = lambda kind: max(int(hist.lens[r]) for n, r in hist.rows.items() if n.startswith(kind))  # noqa: E731
    entry_len = int(hist.lens[hist.row("sep")]) + longest("arm:") + longest("verb:") + longest("class:")
    state = sentences.fragments()
    return Tables(history=hist, state=state, entry_len=entry_len,
                  memory_items=min(int(history), int(policy.memory_capacity)),
                  state_len=min(int(policy.state_sentence_len), sentences.state_sentence_max_len(state)),
                  drop_kinds=ctx.policy_ablation(policy.memory_mode, policy.embodied_state),
                  memory_mode=policy.memory_mode)


def check_shapes(spec: Mapping[str, Any], mcfg: ModelConfig) -> None:
    """ConfigError unless a loader's batch `spec` fits the model config."""
    horizon = spec["action"][0][1]
    if horizon < mcfg.action_horizon:
        raise ConfigError(f"data.horizon: expected >= model.action_horizon ({mcfg.action_horizon}), got {horizon}")
    frames = spec["rgb"][0][1]
    if frames > mcfg.num_cameras:
        raise ConfigError(f"data.frames: expected <= model.num_cameras ({mcfg.num_cameras}) "
                          f"(each frame fills a camera slot), got {frames}")
    if spec["proprio"][0][-1] != mcfg.action_dim or spec["action"][0][-1] != mcfg.action_dim:
        raise ConfigError(f"model.action_dim: expected {spec['action'][0][-1]} (the dataset's joints), "
                          f"got {mcfg.action_dim}")


# ----------------------------------------------------------------------------- inputs

def normalize_sample(s: dict, norm: Mapping[str, normalize.NormStats]) -> dict:
    """Actions and proprio to the quantile-normalised range (other fields untouched)."""
    out = dict(s)
    for k in NORM_KEYS:
        out[k] = normalize.normalize(s[k].astype(jnp.float32), norm[k])
    return out


def camera_images(mcfg: ModelConfig, rgb: jax.Array, frame_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Frames u8[F, h, w, 3] (oldest first) -> (images [Ncam, S, S, 3], cam_mask bool[Ncam]).

    Slot 0 is the newest frame; frames are resized (bilinear) when h, w != model.image_size.
    """
    frames = rgb[::-1]
    fmask = frame_mask[::-1] | (jnp.arange(frames.shape[0]) == 0)  # the frame at t always exists
    S = mcfg.image_size
    if frames.shape[1:3] != (S, S):
        frames = jax.image.resize(frames.astype(jnp.float32), (frames.shape[0], S, S, 3), "bilinear")
        frames = jnp.clip(frames, 0.0, 255.0) / 127.5 - 1.0
    pad = mcfg.num_cameras - frames.shape[0]
    images = jnp.concatenate([frames, jnp.zeros((pad, S, S, 3), frames.dtype)])
    return images, jnp.concatenate([fmask, jnp.zeros((pad,), bool)])


def memory_entries(tables: Tables, s: dict, key: jax.Array) -> dict[str, jax.Array]:
    """The newest C completed self-actions as text: tokens [C, E], mask [C, E], valid [C],
    time [C] (seconds before t; None when the memory mode drops ticks), obj_id [C]."""
    C, frags = tables.memory_items, tables.history
    pick = lambda f: s[f"hist_{f}"][-C:]  # noqa: E731  (newest last)
    verb, arm, cls, obj, tick, valid = (pick(f) for f in ("verb", "arm", "obj_class", "obj_id", "tick", "valid"))
    mode = tables.memory_mode
    if mode == "no_agent_tags":
        arm = jnp.full_like(arm, -1)
    if mode == "no_temporal_order":  # slot positions must not tell the order either
        perm = jax.random.permutation(key, C)
        verb, arm, cls, obj, tick, valid = (x[perm] for x in (verb, arm, cls, obj, tick, valid))
    arm_row = jnp.where(arm == 0, frags.row("arm:0"), jnp.where(arm == 1, frags.row("arm:1"), frags.row("arm:-1")))
    verb_row = jnp.where((verb >= 0) & (verb < len(frags.verbs)), frags.row("verb:0") + verb, 0)
    cls_row = jnp.where((cls >= 0) & (cls < len(frags.classes)), frags.row("class:0") + cls, 0)
    pieces = jnp.stack([jnp.full_like(verb, frags.row("sep")), arm_row, verb_row, cls_row], -1)
    ids, mask = jax.vmap(lambda p: sentences.assemble(frags, p, tables.entry_len))(pieces)
    mask = mask & valid[:, None]
    time = None
    if mode == "full":
        time = jnp.where(valid, (s["tick"] - tick).astype(jnp.float32) / 50.0, 0.0)  # 50 Hz ticks -> s
    return {"tokens": jnp.where(mask, ids, tok.PAD), "mask": mask, "valid": valid, "time": time, "obj_id": obj}


def state_tokens(tables: Tables, labels: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
    """The embodied-state sentence of the labelled primitives / collision (masked if unlabelled)."""
    if "primitive" not in labels:
        return jnp.zeros((tables.state_len,), jnp.int32), jnp.zeros((tables.state_len,), bool)
    collision = labels.get("collision", jnp.zeros((), bool))
    return sentences.state_sentence(tables.state, labels["primitive"], jnp.full((2,), -1, jnp.int32),
                                    collision, tables.state_len)


def drop_vector(tables: Tables, key: jax.Array, p: float) -> jax.Array:
    """bool[NUM_SEG]: the policy's fixed ablations, plus each DROPPABLE kind with probability p."""
    drop = jnp.zeros((ctx.NUM_SEG,), bool)
    if tables.drop_kinds:
        drop = drop.at[jnp.array(tables.drop_kinds)].set(True)
    if p > 0:
        u = jax.random.uniform(key, (len(DROPPABLE),))
        drop = drop.at[jnp.array(DROPPABLE)].set(drop[jnp.array(DROPPABLE)] | (u < p))
    return drop


def build_context(tables: Tables, vis: jax.Array, vmask: jax.Array, s: dict, mem: Optional[dict],
                  drop: jax.Array) -> ctx.Context:
    """The prefix as one Context (segments listed in the module docstring)."""
    segs = [ctx.embed_segment(vis, vmask, ctx.SEG_IMAGE),
            ctx.instruction_segment(s["instr_ids"], s["instr_mask"] & s["instr_valid"][:, None])]
    ids, mask = state_tokens(tables, s["labels"])
    segs.append(ctx.Segment(tokens=ids, embeds=None, mask=mask, seg_id=ctx.SEG_STATE))
    if mem is not None:
        head = jnp.array([tok.MEMORY], jnp.int32)
        segs.append(ctx.Segment(tokens=jnp.concatenate([head, mem["tokens"].reshape(-1)]), embeds=None,
                                mask=jnp.concatenate([jnp.ones((1,), bool), mem["mask"].reshape(-1)]),
                                seg_id=ctx.SEG_MEMORY))
    return ctx.build(segs, ablate=drop)


# ----------------------------------------------------------------------------- targets

def recall_query(s: dict) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The newest active recall instruction: (tokens [L], mask [L], present bool)."""
    is_recall = s["instr_valid"] & (s["instr_kind"] == RECALL_KIND)
    slot = jnp.argmax(jnp.where(is_recall, jnp.arange(is_recall.shape[0]), -1))
    return s["instr_ids"][slot], s["instr_mask"][slot], is_recall.any()


def retrieval_target(s: dict, mem: dict) -> tuple[jax.Array, jax.Array]:
    """(entry index, weight): the newest memory entry holding `labels.recall_target` (an object id)."""
    target = s["labels"].get("recall_target")
    if target is None:
        return jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
    hit = mem["valid"] & (mem["obj_id"] == target) & (target >= 0)
    idx = jnp.argmax(jnp.where(hit, jnp.arange(hit.shape[0]), -1)).astype(jnp.int32)
    return idx, hit.any().astype(jnp.float32)


def gate_targets(s: dict) -> tuple[jax.Array, jax.Array]:
    """Per instruction slot: (trigger label [I], weight [I]); weight 1 on active guards with a known id."""
    trigger = s["labels"].get("trigger")
    I = s["instr_valid"].shape[0]
    if trigger is None:
        return jnp.zeros((I,)), jnp.zeros((I,))
    g = s["instr_guard"]
    ok = s["instr_valid"] & (s["instr_kind"] == GUARD_KIND) & (g >= 0) & (g < trigger.shape[-1])
    label = trigger[jnp.clip(g, 0, trigger.shape[-1] - 1)].astype(jnp.float32)
    return label, ok.astype(jnp.float32)
