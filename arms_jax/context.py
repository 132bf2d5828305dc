"""The one context interface: every module emits a `Segment`; the backbone reads their concatenation.

    Segment   tokens int32[T_i], embeds f32[T_i, D] or None, mask bool[T_i],
              seg_id (static int, one of the SEG_* kinds)
    Context   tokens int32[T], embeds f32[T, D], mask bool[T], segment_ids int32[T],
              use_embed bool[T]   with T = sum T_i (static)

A token position carries a vocabulary id (`embeds` row is zero); an embedding
position (vision tokens) carries `embeds` (token is PAD) and `use_embed` is
True there. `build(..., ablate=...)` removes segments by kind: their
positions keep their place and segment id but become PAD, zero and fully
masked, so shapes never change and nothing recompiles; every other position is
bit-identical. `ablate` is a static tuple of kinds or a traced bool[NUM_SEG]
(True = removed), so an ablation sweep can even share one compiled function.

Segment builders here wrap the in-jit sentences of `arms_jax.sentences`; all
functions are per sample and vmap-able (batch: leading axis on every array).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp

from arms_jax import memory as memory_lib
from arms_jax import sentences
from arms_jax.plumbing.errors import ConfigError
from models import tokenizer as tok

SEG_PAD, SEG_IMAGE, SEG_INSTR, SEG_GUARD, SEG_GATE, SEG_STATE, SEG_MEMORY, SEG_RECALL = range(8)
NUM_SEG = 8
SEG_NAMES = ("pad", "image", "instr", "guard", "gate", "state", "memory", "recall")


@dataclasses.dataclass(frozen=True)
class Segment:
    """One module's contribution (see module docstring); `seg_id` is static metadata."""
    tokens: jax.Array
    embeds: Optional[jax.Array]
    mask: jax.Array
    seg_id: int = SEG_PAD


@dataclasses.dataclass(frozen=True)
class Context:
    """What the backbone reads (see module docstring for shapes)."""
    tokens: jax.Array
    embeds: jax.Array
    mask: jax.Array
    segment_ids: jax.Array
    use_embed: jax.Array


jax.tree_util.register_dataclass(Segment, data_fields=["tokens", "embeds", "mask"], meta_fields=["seg_id"])
jax.tree_util.register_dataclass(Context, data_fields=["tokens", "embeds", "mask", "segment_ids", "use_embed"],
                                 meta_fields=[])


def seg_kind(name_or_id: Any) -> int:
    """A segment kind from its name ("memory") or id; ConfigError otherwise."""
    if isinstance(name_or_id, str):
        if name_or_id not in SEG_NAMES:
            raise ConfigError(f"context segment: expected one of {', '.join(SEG_NAMES[1:])}, got {name_or_id!r}")
        return SEG_NAMES.index(name_or_id)
    if not isinstance(name_or_id, int) or not 0 <= name_or_id < NUM_SEG:
        raise ConfigError(f"context segment: expected an id in [0, {NUM_SEG}), got {name_or_id!r}")
    return name_or_id


def text_segment(ids: jax.Array, mask: jax.Array, seg_id: int) -> Segment:
    """A token segment from ids int32[..., L] and mask bool[..., L] (extra leading axes are flattened)."""
    ids, mask = jnp.asarray(ids, jnp.int32), jnp.asarray(mask, bool)
    if ids.shape != mask.shape:
        raise ConfigError(f"context segment {SEG_NAMES[seg_kind(seg_id)]}: tokens {ids.shape} and mask "
                          f"{mask.shape} must have the same shape")
    return Segment(tokens=ids.reshape(-1), embeds=None, mask=mask.reshape(-1), seg_id=seg_kind(seg_id))


def embed_segment(embeds: jax.Array, mask: jax.Array, seg_id: int = SEG_IMAGE) -> Segment:
    """An embedding segment (e.g. vision tokens) from embeds f32[T, D], mask bool[T]; tokens are PAD."""
    embeds, mask = jnp.asarray(embeds), jnp.asarray(mask, bool)
    if embeds.ndim != 2 or mask.shape != embeds.shape[:1]:
        raise ConfigError(f"context segment {SEG_NAMES[seg_kind(seg_id)]}: expected embeds [T, D] and mask [T], "
                          f"got {embeds.shape} and {mask.shape}")
    return Segment(tokens=jnp.full(mask.shape, tok.PAD, jnp.int32), embeds=embeds, mask=mask,
                   seg_id=seg_kind(seg_id))


def instruction_segment(ids: jax.Array, mask: jax.Array) -> Segment:
    """Pre-tokenized instructions int32[I, L] (or [L]) with mask, flattened into one segment."""
    return text_segment(ids, mask, SEG_INSTR)


def state_segment(primitive: jax.Array, obj_class: jax.Array, collision: jax.Array, max_len: int,
                  frags: Optional[sentences.Fragments] = None) -> Segment:
    """The embodied-state sentence as a segment of `max_len` tokens (see `sentences.state_sentence`)."""
    frags = sentences.fragments() if frags is None else frags
    ids, mask = sentences.state_sentence(frags, primitive, obj_class, collision, max_len)
    return Segment(tokens=ids, embeds=None, mask=mask, seg_id=SEG_STATE)


def memory_segment(mem: memory_lib.Memory, q: memory_lib.Query, max_len: int, items: int,
                   frags: Optional[sentences.Fragments] = None) -> Segment:
    """The memory's recall sentence as a segment of `max_len` tokens (see `sentences.memory_sentence`)."""
    frags = sentences.fragments() if frags is None else frags
    ids, mask = sentences.memory_sentence(frags, mem, q, max_len, items)
    return Segment(tokens=ids, embeds=None, mask=mask, seg_id=SEG_MEMORY)


def _drop_vector(ablate: Any) -> jax.Array:
    if hasattr(ablate, "shape"):  # an array (possibly traced): decided at run time
        drop = jnp.asarray(ablate, bool)
        if drop.shape != (NUM_SEG,):
            raise ConfigError(f"context.build ablate: expected a tuple of segment kinds or bool[{NUM_SEG}], "
                              f"got shape {drop.shape}")
        return drop
    kinds = [seg_kind(a) for a in ablate]
    return jnp.zeros((NUM_SEG,), bool).at[jnp.array(kinds, jnp.int32)].set(True) if kinds else \
        jnp.zeros((NUM_SEG,), bool)


def build(segments: Sequence[Segment], ablate: Any = (), width: Optional[int] = None) -> Context:
    """Concatenate segments (unbatched) into a `Context` of fixed length T = sum T_i.

    ablate: segment kinds (names or ids, static) or a bool[NUM_SEG] array of
    kinds to remove. width: D when no segment has embeddings (default 0).
    """
    if not segments:
        raise ConfigError("context.build segments: expected at least one segment, got none")
    dims = {s.embeds.shape[-1] for s in segments if s.embeds is not None}
    if len(dims) > 1 or (dims and width is not None and width not in dims):
        raise ConfigError(f"context.build: segments' embedding widths differ: {sorted(dims)} (width={width})")
    d = dims.pop() if dims else (width or 0)
    dtype = next((s.embeds.dtype for s in segments if s.embeds is not None), jnp.float32)
    drop = _drop_vector(ablate)
    parts = []
    for s in segments:
        if s.tokens.ndim != 1 or s.mask.shape != s.tokens.shape:
            raise ConfigError(f"context segment {SEG_NAMES[s.seg_id]}: expected tokens [T] and mask [T] "
                              f"(build is per sample; vmap for a batch), got {s.tokens.shape} and {s.mask.shape}")
        keep = ~drop[s.seg_id]
        n = s.tokens.shape[0]
        emb = jnp.zeros((n, d), dtype) if s.embeds is None else s.embeds.astype(dtype)
        parts.append(dict(tokens=jnp.where(keep, s.tokens, tok.PAD), embeds=jnp.where(keep, emb, 0),
                          mask=s.mask & keep, segment_ids=jnp.full((n,), s.seg_id, jnp.int32),
                          use_embed=jnp.full((n,), s.embeds is not None) & keep))
    return Context(**{k: jnp.concatenate([p[k] for p in parts]) for k in parts[0]})


def policy_ablation(memory_mode: Any, embodied_state: Any) -> Any:
    """Segment kinds a policy removes: the memory sentence in mode `none`, the state sentence when the
    embodied-state head is off. A mode name and a host bool give a static tuple of kinds; a mode code
    (memory.MODES index) or a jax bool array, possibly traced, give the `build` drop mask bool[NUM_SEG]."""
    if isinstance(memory_mode, str) and not isinstance(embodied_state, jax.Array):
        memory_lib.check_mode(memory_mode)
        return tuple(k for k, off in ((SEG_MEMORY, memory_mode == "none"), (SEG_STATE, not embodied_state))
                     if off)
    no_memory = memory_lib.mode_code(memory_mode) == memory_lib.NONE
    return jnp.zeros((NUM_SEG,), bool).at[SEG_MEMORY].set(no_memory).at[SEG_STATE].set(
        ~jnp.asarray(embodied_state, bool))
