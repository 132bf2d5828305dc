"""Compressed agent-causal memory of the robot's own completed actions (ARMS §3.5).

A `Memory` is a fixed-shape pytree (K = capacity raw entries, V verbs, C object
classes, A = 3 arm keys: left, right, unknown):

    raw entries [K]      verb, arm (-1 unknown), obj_id, obj_class, t (tick, -1 unknown),
                         order (global write index, -1 unknown), valid, pinned
    ordinal [K, 8]       0-based rank of the write among earlier writes that share
                         its verb / class / arm as the kind's bits say (kind =
                         ORD_VERB*v + ORD_ARM*a + ORD_CLASS*c; -1 unknown); exact
                         forever, since it is computed from counters at write time
    writes [V, C, A]     every accepted write, counted per (verb, class, arm key):
                         the counters behind ordinals and "counted from the last"
    summary [V, C, A]    consolidated entries: count, first/last tick, first/last
                         order, last object id (last-known identity)
    n_writes, n_rejected scalars

Nothing grows with the stream: `write` is O(K + V*C*A) and jit/vmap/scan-able
(no Python branching on traced values). The mode is data (an int32 code), so
memories of every mode share one treedef and one compiled program.

Consolidation (MemoryVLA-style): when every raw slot is taken, the most
similar *adjacent* pair (neighbours in write order; similarity = same verb >
same class > same arm > same object) is merged: the older entry is folded into
the summary cell of its (verb, class, arm), which keeps its provenance as
counts, tick range and order range, while the newer entry keeps the
last-known identity. Pinned entries (the answer of a pending recall, see
`pin`) are never merged; if every raw entry is pinned the new write goes to
the summary directly. So `raw count + summary count == accepted writes`, and
per (verb, class, arm) the counts are exact.

Ablation modes (the paper's §4.3), set at `init` (`mode`: a name or a traced code
`MODES.index(name)`):
  full               everything above
  none               nothing is stored; retrieval never finds anything
  no_agent_tags      arm and tick dropped (arm = -1, t = -1, arm-restricted
                     ordinals = -1): a world-state memory of the same capacity
  no_temporal_order  tick, order and all ordinals dropped (-1) and raw slots
                     are filled in a pseudo-random order, so neither fields nor
                     slot positions tell the order of events
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from arms_jax.plumbing.errors import ConfigError, did_you_mean

MODES = ("full", "none", "no_agent_tags", "no_temporal_order")
LEFT, RIGHT, UNKNOWN_ARM = 0, 1, -1
NUM_ARM_KEYS = 3  # left, right, unknown (the key of arm-less entries)
ORD_CLASS, ORD_ARM, ORD_VERB = 1, 2, 4  # bits of an ordinal kind: which fields the rank shares
NUM_ORD = 8

_I32 = jnp.int32


def _dataclass_pytree(cls, meta=()):
    data = [f.name for f in dataclasses.fields(cls) if f.name not in meta]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=list(meta))


@dataclasses.dataclass(frozen=True)
class Summary:
    """Consolidated entries per (verb, class, arm key): all int32[V, C, A]; -1 = none/unknown."""
    count: jax.Array
    t_first: jax.Array
    t_last: jax.Array
    order_first: jax.Array
    order_last: jax.Array
    last_obj: jax.Array


@dataclasses.dataclass(frozen=True)
class Memory:
    """Fixed-capacity self-action memory; see the module docstring for shapes."""
    verb: jax.Array
    arm: jax.Array
    obj_id: jax.Array
    obj_class: jax.Array
    t: jax.Array
    order: jax.Array
    ordinal: jax.Array
    valid: jax.Array
    pinned: jax.Array
    writes: jax.Array
    summary: Summary
    n_writes: jax.Array
    n_rejected: jax.Array
    mode: jax.Array          # int32[]: index into MODES (data, so every mode shares one program)

    @property
    def capacity(self) -> int:
        return self.verb.shape[-1]


@dataclasses.dataclass(frozen=True)
class Query:
    """A recall query, all int32/bool scalars (batched: [B]).

    verb / obj_class / arm: -1 = any; k: 0-based ordinal
    among the matching writes, counted from the first (or the last if
    `from_last`); k = -1 asks for the most recent match. `active` False = no
    recall pending (retrieval finds nothing, the sentence is empty).
    """
    verb: jax.Array
    obj_class: jax.Array
    arm: jax.Array
    k: jax.Array
    from_last: jax.Array
    active: jax.Array


@dataclasses.dataclass(frozen=True)
class Recall:
    """Result of `retrieve` (unbatched shapes).

    scores f32[K]: 0 no match, 1 matches verb/class/arm, 2 is the answer.
    best i32: slot of the answer (or of the best match). found: an entry is the
    answer as far as the stored fields tell. matched: some entry matches the
    filter. obj_id / obj_class / arm: of `best` (-1 when nothing matched).
    target: the 0-based ordinal asked for, from the first (-1 if k = -1).
    total: accepted writes matching the filter (exact, from the counters).
    """
    scores: jax.Array
    best: jax.Array
    found: jax.Array
    matched: jax.Array
    obj_id: jax.Array
    obj_class: jax.Array
    arm: jax.Array
    target: jax.Array
    total: jax.Array


Summary = _dataclass_pytree(Summary)
Memory = _dataclass_pytree(Memory)
Query = _dataclass_pytree(Query)
Recall = _dataclass_pytree(Recall)


FULL, NONE, NO_AGENT_TAGS, NO_TEMPORAL_ORDER = range(len(MODES))  # mode codes


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ConfigError(f"policy.memory_mode: expected one of {', '.join(MODES)}, got {mode!r}"
                          + did_you_mean(str(mode), MODES))
    return mode


def mode_code(mode: Any) -> jax.Array:
    """int32[...] code of a mode: a name (checked) or an array of codes (possibly traced) as is."""
    if isinstance(mode, str):
        return jnp.asarray(MODES.index(check_mode(mode)), _I32)
    return jnp.asarray(mode, _I32)


def init(capacity: int, num_verbs: int, num_classes: int, mode: Any = "full") -> Memory:
    """An empty memory of `capacity` raw entries over `num_verbs` x `num_classes`; `mode` a name
    of MODES or its int32[] code (traced: one program for every mode)."""
    code = mode_code(mode)
    for name, v in (("policy.memory_capacity", capacity), ("memory num_verbs", num_verbs),
                    ("memory num_classes", num_classes)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{name}: expected an int >= 1, got {v!r}")
    k, cube = (capacity,), (num_verbs, num_classes, NUM_ARM_KEYS)
    neg = lambda shape: jnp.full(shape, -1, _I32)  # noqa: E731
    return Memory(
        verb=neg(k), arm=neg(k), obj_id=neg(k), obj_class=neg(k), t=neg(k), order=neg(k),
        ordinal=neg((capacity, NUM_ORD)), valid=jnp.zeros(k, bool), pinned=jnp.zeros(k, bool),
        writes=jnp.zeros(cube, _I32),
        summary=Summary(count=jnp.zeros(cube, _I32), t_first=neg(cube), t_last=neg(cube),
                        order_first=neg(cube), order_last=neg(cube), last_obj=neg(cube)),
        n_writes=jnp.zeros((), _I32), n_rejected=jnp.zeros((), _I32), mode=code)


def query(verb: Any, obj_class: Any = -1, arm: Any = -1, k: Any = -1, from_last: Any = False,
          active: Any = True) -> Query:
    """Build a `Query` from ints/bools or arrays (see `Query`)."""
    ints = jnp.broadcast_arrays(*(jnp.asarray(x, _I32) for x in (verb, obj_class, arm, k, from_last, active)))
    verb, obj_class, arm, k, from_last, active = ints  # one common (batch) shape for every field
    return Query(verb=verb, obj_class=obj_class, arm=arm, k=k,
                 from_last=from_last.astype(bool), active=active.astype(bool))


def _arm_key(arm: jax.Array) -> jax.Array:
    return jnp.where(arm < 0, NUM_ARM_KEYS - 1, arm)


def _scramble(n: jax.Array) -> jax.Array:
    """A cheap integer hash (Knuth multiplicative) of a write count, as int32 >= 0."""
    h = n.astype(jnp.uint32) * jnp.uint32(2654435761)
    return (h >> jnp.uint32(8)).astype(_I32) & 0x7FFFFF


def _merge_choice(mem: Memory, new: dict) -> tuple[jax.Array, jax.Array]:
    """Slot whose entry is folded away (older of the most similar adjacent pair), and whether one may be.

    Neighbours are taken in write order (slot order when order is unknown); the
    new entry is the last element, so it can pair with the newest raw entry but
    is never itself the one merged.
    """
    k = mem.capacity
    slot = jnp.arange(k, dtype=_I32)
    key = jnp.where(mem.order >= 0, mem.order, slot)  # strictly increasing in time, or slot order
    later = key[None, :] > key[:, None]  # [i, j]: j comes after i
    big = jnp.iinfo(_I32).max
    succ_key = jnp.where(later, key[None, :], big)
    succ = jnp.argmin(succ_key, axis=1)
    has_succ = later.any(axis=1)

    def nxt(field: jax.Array, new_value: jax.Array) -> jax.Array:
        return jnp.where(has_succ, field[succ], new_value)

    sim = (8 * (mem.verb == nxt(mem.verb, new["verb"])) + 4 * (mem.obj_class == nxt(mem.obj_class, new["obj_class"]))
           + 2 * (mem.arm == nxt(mem.arm, new["arm"])) + (mem.obj_id == nxt(mem.obj_id, new["obj_id"])))
    age = (key[None, :] < key[:, None]).sum(axis=1)  # 0 = oldest; ties go to the older pair
    score = jnp.where(mem.pinned, -1, sim * (k + 1) + (k - age))
    return jnp.argmax(score).astype(_I32), (~mem.pinned).any()


def _fold(summary: Summary, rec: dict, do: jax.Array) -> Summary:
    """Add one record (dict of int32 scalars) to its summary cell when `do`."""
    idx = (rec["verb"], rec["obj_class"], _arm_key(rec["arm"]))
    c = summary.count[idx]

    def lo(cur, x):  # min over known values; -1 = unknown
        return jnp.where(x < 0, cur, jnp.where(cur < 0, x, jnp.minimum(cur, x)))

    def hi(cur, x):
        return jnp.maximum(cur, x)

    newer = rec["order"] >= summary.order_last[idx]
    cell = dict(count=c + 1, t_first=lo(summary.t_first[idx], rec["t"]), t_last=hi(summary.t_last[idx], rec["t"]),
                order_first=lo(summary.order_first[idx], rec["order"]),
                order_last=hi(summary.order_last[idx], rec["order"]),
                last_obj=jnp.where(newer, rec["obj_id"], summary.last_obj[idx]))
    return Summary(**{name: getattr(summary, name).at[idx].set(
        jnp.where(do, v, getattr(summary, name)[idx])) for name, v in cell.items()})


_ENTRY = ("verb", "arm", "obj_id", "obj_class", "t", "order")


def write(mem: Memory, verb: Any, arm: Any, obj_id: Any, obj_class: Any, t: Any, enable: Any = True) -> Memory:
    """Record one completed action (scalars; vmap for a batch). No-op unless `enable`.

    A write with verb/class out of range or arm not in {0, 1} is rejected (counted
    in `n_rejected`), since a jitted function cannot raise.
    """
    num_verbs, num_classes, _ = mem.writes.shape
    verb, arm, obj_id, obj_class, t = (jnp.asarray(x, _I32) for x in (verb, arm, obj_id, obj_class, t))
    # the mode is data: every mode computes the same ops and selects (mode none: nothing is written)
    no_tags, no_order = mem.mode == NO_AGENT_TAGS, mem.mode == NO_TEMPORAL_ORDER
    enable = jnp.asarray(enable, bool) & (mem.mode != NONE)
    in_range = (verb >= 0) & (verb < num_verbs) & (obj_class >= 0) & (obj_class < num_classes) & \
               ((arm == LEFT) | (arm == RIGHT))
    ok = enable & in_range
    verb, obj_class = jnp.clip(verb, 0, num_verbs - 1), jnp.clip(obj_class, 0, num_classes - 1)

    arm = jnp.where(no_tags, UNKNOWN_ARM, arm)
    akey = _arm_key(arm)
    ordinal = jnp.stack([_count(mem.writes, jnp.where(kind & ORD_VERB, verb, -1),
                                jnp.where(kind & ORD_CLASS, obj_class, -1), jnp.where(kind & ORD_ARM, akey, -1))
                         for kind in range(NUM_ORD)]).astype(_I32)  # earlier writes sharing the kind's fields
    # no agent tags: an arm-restricted rank would tell the arm; no temporal order: no rank at all
    ordinal = jnp.where(no_order | (no_tags & ((jnp.arange(NUM_ORD) & ORD_ARM) > 0)), -1, ordinal)
    new = dict(verb=verb, arm=arm, obj_id=obj_id, obj_class=obj_class,
               t=jnp.where(no_tags | no_order, -1, t), order=jnp.where(no_order, -1, mem.n_writes))

    free = ~mem.valid
    has_free = free.any()
    # no temporal order: a pseudo-random free slot, so slot positions carry no order
    r = _scramble(mem.n_writes) % jnp.maximum(free.sum(), 1)
    free_slot = jnp.where(no_order, jnp.argmax(free & (jnp.cumsum(free) == r + 1)), jnp.argmax(free))
    evict, can_evict = _merge_choice(mem, new)
    slot = jnp.where(has_free, free_slot, evict)
    # Every update below is gated by `ok` itself (cheaper than selecting the whole tree at the end).
    store = ok & (has_free | can_evict)  # can_evict is False only when every raw entry is pinned

    old = {name: getattr(mem, name)[evict] for name in _ENTRY}
    folded = {name: jnp.where(can_evict, old[name], new[name]) for name in _ENTRY}
    summary = _fold(mem.summary, folded, ok & ~has_free)

    def put(field, value):
        return field.at[slot].set(jnp.where(store, value, field[slot]))

    return dataclasses.replace(
        mem, **{name: put(getattr(mem, name), new[name]) for name in _ENTRY},
        ordinal=put(mem.ordinal, ordinal), valid=put(mem.valid, True), pinned=put(mem.pinned, False),
        writes=mem.writes.at[verb, obj_class, akey].add(ok.astype(_I32)), summary=summary,
        n_writes=mem.n_writes + ok, n_rejected=mem.n_rejected + (enable & ~in_range))


def _count(writes: jax.Array, verb: jax.Array, obj_class: jax.Array, akey: jax.Array) -> jax.Array:
    """Accepted writes with this verb / class / arm key (-1 = any), from the [V, C, A] counters."""
    v, c, a = (jnp.arange(n) for n in writes.shape)
    sel = (((verb < 0) | (v == verb))[:, None, None] & ((obj_class < 0) | (c == obj_class))[None, :, None]
           & ((akey < 0) | (a == akey))[None, None, :])
    return jnp.sum(jnp.where(sel, writes, 0))


def _filter(mem: Memory, q: Query) -> tuple[jax.Array, jax.Array]:
    """(matches bool[K], ordinal kind index) of a query."""
    kind = (ORD_VERB * (q.verb >= 0) + ORD_CLASS * (q.obj_class >= 0) + ORD_ARM * (q.arm >= 0)).astype(_I32)
    match = (mem.valid & q.active & ((q.verb < 0) | (mem.verb == q.verb))
             & ((q.obj_class < 0) | (mem.obj_class == q.obj_class)) & ((q.arm < 0) | (mem.arm == q.arm)))
    return match, kind


def retrieve(mem: Memory, q: Query) -> Recall:
    """Answer a recall query from the raw entries (unbatched; vmap for a batch)."""
    match, kind = _filter(mem, q)
    ords = mem.ordinal[:, kind]
    total = jnp.where(q.active, _count(mem.writes, q.verb, q.obj_class, q.arm), 0)
    target = jnp.where(q.k < 0, -1, jnp.where(q.from_last, total - 1 - q.k, q.k)).astype(_I32)
    newest = jnp.max(jnp.where(match, mem.order, jnp.iinfo(_I32).min))
    answer = match & jnp.where(q.k < 0, mem.order == newest, (ords == target) & (target >= 0))
    scores = match.astype(jnp.float32) + answer.astype(jnp.float32)
    best = jnp.argmax(scores).astype(_I32)
    matched = match.any()
    pick = lambda f: jnp.where(matched, f[best], -1)  # noqa: E731
    return Recall(scores=scores, best=best, found=answer.any(), matched=matched,
                  obj_id=pick(mem.obj_id), obj_class=pick(mem.obj_class), arm=pick(mem.arm),
                  target=target, total=total.astype(_I32))


def mentions(mem: Memory, q: Query, n: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The `n` entries a recall sentence names: (slots i32[n], ok bool[n], ordinal i32[n]).

    The answer first, then earlier matches in descending ordinal (the ones the
    backbone needs to check the count), then later ones; `ordinal` is the
    0-based rank under the query's filter (-1 unknown).
    """
    if n > mem.capacity:
        raise ConfigError(f"policy.memory_sentence_items: expected <= memory_capacity ({mem.capacity}), got {n}")
    match, kind = _filter(mem, q)
    rec = retrieve(mem, q)
    ords = mem.ordinal[:, kind]
    known = jnp.where(ords >= 0, ords, mem.order).astype(jnp.float32)
    after = (rec.target >= 0) & (ords > rec.target)
    key = known - 2.0 ** 24 * after
    key = jnp.where(match, key, -2.0 ** 30)
    _, slots = jax.lax.top_k(key, n)
    return slots.astype(_I32), match[slots], ords[slots]


def pin(mem: Memory, q: Query, on: Any = True) -> Memory:
    """Protect (or release, on=False) the answer of a pending recall from consolidation."""
    rec = retrieve(mem, q)
    flag = jnp.asarray(on, bool)
    return dataclasses.replace(mem, pinned=mem.pinned.at[rec.best].set(
        jnp.where(rec.found, flag, mem.pinned[rec.best])))


def clear_pins(mem: Memory) -> Memory:
    """Release every pinned entry (no recall pending any more)."""
    return dataclasses.replace(mem, pinned=jnp.zeros_like(mem.pinned))


def write_events(mem: Memory, valid: Any, verb: Any, obj_id: Any, obj_class: Any, t: Any) -> Memory:
    """Record one tick's completion events of both arms (arrays [2], index = arm; left first).

    Matches `sim_mjx.oracle` events: verb = destination index (`VERB_OF_DEST`), obj_id = uid.
    """
    for arm in (LEFT, RIGHT):
        mem = write(mem, jnp.asarray(verb)[arm], arm, jnp.asarray(obj_id)[arm], jnp.asarray(obj_class)[arm], t,
                    enable=jnp.asarray(valid)[arm])
    return mem


def write_many(mem: Memory, verb, arm, obj_id, obj_class, t, enable=None) -> Memory:
    """Apply writes in sequence with `lax.scan` (arrays [N]); the result equals N calls of `write`."""
    enable = jnp.ones(jnp.shape(verb), bool) if enable is None else enable
    xs = tuple(jnp.asarray(x) for x in (verb, arm, obj_id, obj_class, t, enable))

    def step(m, x):
        return write(m, *x), None

    return jax.lax.scan(step, mem, xs)[0]
