"""A scripted never-ending observation stream without physics: for benchmarks and long-stream checks.

`stream_obs(spec, t)` is a pure function of the tick, so a stream of any
length is a `lax.scan` over t with nothing stored: every `done_every` ticks
one arm (alternating) completes a stow of a fresh object (class cycling over
`num_classes`); the foreground and the guard are spoken at tick 0; the recall
"the second one you stowed" is re-spoken every `recall_every` ticks (an
instruction that is new at that tick); slot s tracks object uid
`t // done_every + s`. The image is `observation.synthetic_obs`'s pattern.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from arms_jax import memory as memory_lib
from arms_jax.observation import KIND_TAG, PolicyObs, Teacher, synthetic_obs
from models import tokenizer as tok
from sim_mjx import streams

TEXTS = (("clear the cups into the box", streams.FG), ("whenever a fruit appears, stow it in the bin", streams.GUARD),
         ("put the second one you stowed in the box", streams.RECALL_ORD))


@dataclasses.dataclass(frozen=True)
class StreamSpec:
    """Shape and pacing of the scripted stream (all static)."""
    image_hw: tuple[int, int] = (32, 32)
    num_slots: int = 4
    instr_len: int = 64
    done_every: int = 50
    recall_every: int = 1000
    num_classes: int = 4


def instruction_arrays(spec: StreamSpec) -> tuple[jnp.ndarray, jnp.ndarray]:
    ids, mask = zip(*(tok.encode(text, spec.instr_len, prefix=(KIND_TAG[kind],)) for text, kind in TEXTS))
    return jnp.asarray(ids), jnp.asarray(mask)


def stream_obs(spec: StreamSpec, t, teacher_out: Teacher | None = None) -> PolicyObs:
    """The observation at tick t (traceable t)."""
    ids, mask = instruction_arrays(spec)
    t = jnp.asarray(t, jnp.int32)
    spoken = jnp.array([True, True, False]) | (t >= spec.recall_every // 2)
    new = jnp.array([t == 0, t == 0, (t % spec.recall_every) == spec.recall_every // 2])
    query = memory_lib.query(verb=jnp.full((3,), streams.BIN), k=jnp.array([-1, -1, 1]),
                             active=jnp.array([False, False, True]) & spoken)
    n = t // spec.done_every
    done = (t % spec.done_every == spec.done_every - 1)
    arm = n % 2
    done_valid = done & (jnp.arange(2) == arm)
    return synthetic_obs(t, spec.image_hw, spec.num_slots, ids, mask, spoken, new, query,
                         done_valid=done_valid, done_uid=jnp.where(done_valid, n, -1),
                         done_class=jnp.where(done_valid, n % spec.num_classes, -1),
                         done_dest=jnp.where(done_valid, streams.BIN, -1),
                         slot_uid=n + jnp.arange(spec.num_slots), teacher_out=teacher_out)
