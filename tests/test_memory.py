"""Self-action memory: exact ordinal recall, provenance-keeping consolidation, ablation modes, bounded size.

Every property is checked against a plain-Python reference that keeps the
whole write log (which is what the bounded memory must agree with).
"""
from __future__ import annotations

import functools
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from arms_jax import memory as M
from arms_jax.plumbing.errors import ConfigError

K, V, C = 6, 3, 4  # small vocabularies so that same-verb / same-class collisions are common
N = 24  # padded write-sequence length (one compiled function per mode)

writes_st = st.lists(st.tuples(st.integers(0, V - 1), st.integers(0, 1), st.integers(0, C - 1)), max_size=N)


def padded(seq, n=N):
    """Write arrays [n] for `seq` of (verb, arm, class); obj_id = 100 + i, t = 7 * i + 3."""
    out = np.zeros((6, n), np.int32)
    for i, (v, a, c) in enumerate(seq):
        out[:, i] = (v, a, 100 + i, c, 7 * i + 3, 1)
    return tuple(jnp.asarray(x) for x in out[:5]) + (jnp.asarray(out[5].astype(bool)),)


@functools.lru_cache(maxsize=None)
def run_writes(mode: str, capacity: int = K):
    return jax.jit(lambda xs: M.write_many(M.init(capacity, V, C, mode), *xs))


# Every query over the small vocabularies: verb x class(-1..) x arm(-1..) x k(-1..K) x from_last.
ALL_Q = list(itertools.product(range(-1, V), range(-1, C), range(-1, 2), range(-1, K + 1), (False, True)))
Q_ARRAYS = M.query(*(jnp.array([q[i] for q in ALL_Q]) for i in range(5)))
retrieve_all = jax.jit(jax.vmap(M.retrieve, in_axes=(None, 0)))


def reference_answer(seq, q, drop_arm=False):
    """obj_id answering q from the full log (None if none), and the number of matches."""
    verb, cls, arm, k, from_last = q
    hits = [100 + i for i, (v, a, c) in enumerate(seq)
            if (verb < 0 or v == verb) and (cls < 0 or c == cls) and (arm < 0 or (not drop_arm and a == arm))]
    if k < 0:
        return (hits[-1] if hits else None), len(hits)
    idx = len(hits) - 1 - k if from_last else k
    return (hits[idx] if 0 <= idx < len(hits) else None), len(hits)


def reference_ordinals(seq):
    """obj_id -> ranks [8]: kind's bits say whether verb (4) / arm (2) / class (1) must be shared."""
    out = {}
    for i, (v, a, c) in enumerate(seq):
        out[100 + i] = [sum((not kind & 4 or pv == v) and (not kind & 2 or pa == a) and (not kind & 1 or pc == c)
                            for pv, pa, pc in seq[:i]) for kind in range(8)]
    return out


@pytest.mark.parametrize("mode", ["full", "no_agent_tags"])
@settings(max_examples=25, deadline=None)
@given(seq=writes_st.filter(lambda s: len(s) <= K))
def test_ordinal_recall_exact_within_capacity(mode, seq):
    mem = run_writes(mode)(padded(seq))
    rec = jax.device_get(retrieve_all(mem, Q_ARRAYS))
    for i, q in enumerate(ALL_Q):
        want, total = reference_answer(seq, q, drop_arm=(mode == "no_agent_tags"))
        assert bool(rec.found[i]) == (want is not None), q
        if want is not None:
            assert int(rec.obj_id[i]) == want, q
        if q[2] < 0 or mode == "full":
            assert int(rec.total[i]) == total, q


@settings(max_examples=25, deadline=None)
@given(seq=writes_st)
def test_consolidation_keeps_provenance(seq):
    """Past capacity: counters, ordinals and summary cells agree with the full log."""
    mem = jax.device_get(run_writes("full")(padded(seq)))
    n = len(seq)
    assert int(mem.n_writes) == n and int(mem.valid.sum()) == min(n, K)
    assert int(mem.valid.sum()) + int(mem.summary.count.sum()) == n
    counts = np.zeros((V, C, 3), int)
    for v, a, c in seq:
        counts[v, c, a] += 1
    np.testing.assert_array_equal(mem.writes, counts)
    raw = {int(o): s for s, o in enumerate(mem.obj_id) if mem.valid[s]}
    ords = reference_ordinals(seq)
    for obj, s in raw.items():
        i = obj - 100
        assert (int(mem.verb[s]), int(mem.arm[s]), int(mem.obj_class[s])) == seq[i]
        assert int(mem.t[s]) == 7 * i + 3 and int(mem.order[s]) == i
        assert mem.ordinal[s].tolist() == ords[obj]
    folded = [i for i in range(n) if 100 + i not in raw]
    for v, c, a in itertools.product(range(V), range(C), range(2)):
        cell = [i for i in folded if seq[i] == (v, a, c)]
        assert int(mem.summary.count[v, c, a]) == len(cell)
        if cell:
            assert (int(mem.summary.order_first[v, c, a]), int(mem.summary.order_last[v, c, a])) == (cell[0], cell[-1])
            assert (int(mem.summary.t_first[v, c, a]), int(mem.summary.t_last[v, c, a])) == \
                (7 * cell[0] + 3, 7 * cell[-1] + 3)
            assert int(mem.summary.last_obj[v, c, a]) == 100 + cell[-1]


@jax.jit
def pinned_run(prefix, queries, suffix):
    mem = M.write_many(M.init(K, V, C), *prefix)
    for j in range(queries.verb.shape[0]):
        mem = M.pin(mem, jax.tree_util.tree_map(lambda x: x[j], queries))
    return M.write_many(mem, *suffix)


@settings(max_examples=30, deadline=None)
@given(prefix=writes_st.filter(lambda s: 1 <= len(s) <= K), suffix=writes_st, data=st.data())
def test_consolidation_never_loses_pending_recall(prefix, suffix, data):
    picks = data.draw(st.lists(st.sampled_from(range(len(prefix))), min_size=1, max_size=3))
    # a "k-th stowed of this class by this arm" query answered by each picked write
    qs = []
    for i in picks:
        v, a, c = prefix[i]
        cls, arm = data.draw(st.sampled_from([(-1, -1), (c, -1), (-1, a), (c, a)]))
        k = sum(pv == v and (cls < 0 or pc == cls) and (arm < 0 or pa == arm) for pv, pa, pc in prefix[:i])
        qs.append((v, cls, arm, k, False))
    pad = [(0, -1, -1, 0, False)] * (3 - len(qs))  # inactive: one compiled shape
    queries = M.query(*(jnp.array([q[i] for q in qs + pad]) for i in range(5)),
                      active=jnp.arange(3) < len(qs))
    # obj ids / ticks of the suffix continue after the prefix; length N for one compile
    suffix_xs = tuple(x[len(prefix):] for x in padded(prefix + suffix, n=len(prefix) + N))
    mem = pinned_run(padded(prefix), queries, suffix_xs)
    for i, q in zip(picks, qs):
        rec = M.retrieve(mem, M.query(*q))
        assert bool(rec.found) and int(rec.obj_id) == 100 + i, (q, prefix, suffix)
        s = int(rec.best)
        assert (int(mem.verb[s]), int(mem.arm[s]), int(mem.obj_class[s]), int(mem.t[s])) == prefix[i] + (7 * i + 3,)
        assert bool(mem.pinned[s])
    assert int(mem.valid.sum()) + int(mem.summary.count.sum()) == len(prefix) + len(suffix)


def test_all_pinned_sends_new_writes_to_summary():
    mem = M.init(2, V, C)
    mem = M.write(mem, 0, 0, 10, 1, 0)
    mem = M.write(mem, 0, 1, 11, 2, 1)
    mem = M.pin(M.pin(mem, M.query(0, k=0)), M.query(0, k=1))
    mem = M.write(mem, 1, 1, 12, 3, 2)
    assert sorted(np.asarray(mem.obj_id).tolist()) == [10, 11]
    assert int(mem.summary.count[1, 3, 1]) == 1 and int(mem.summary.last_obj[1, 3, 1]) == 12
    assert int(M.retrieve(mem, M.query(1)).matched) == 0 and int(M.retrieve(mem, M.query(1)).total) == 1
    released = M.clear_pins(mem)
    released = M.write(released, 1, 1, 13, 3, 3)
    assert int(released.valid.sum()) == 2 and int(released.summary.count.sum()) == 2


def test_merges_the_most_similar_adjacent_pair():
    mem = M.init(4, 3, 5)
    for i, (v, a, c) in enumerate([(0, 1, 2), (0, 0, 3), (1, 1, 2), (0, 1, 2), (0, 1, 4), (2, 0, 0)]):
        mem = M.write(mem, v, a, 100 + i, c, 10 * i)
    # write 4 pairs best with write 3 (same verb and arm): 3 is folded; write 5 then pairs
    # with nothing, and the best adjacent pair is (0, 1) (same verb): 0 is folded.
    assert np.asarray(mem.obj_id).tolist() == [105, 101, 102, 104]
    assert int(mem.summary.count[0, 2, 1]) == 2 and int(mem.summary.order_first[0, 2, 1]) == 0
    assert int(mem.summary.order_last[0, 2, 1]) == 3 and int(mem.summary.last_obj[0, 2, 1]) == 103


_DROPPED = {"no_agent_tags": ("arm", "t", "ord_arm"), "no_temporal_order": ("t", "order", "ord_all")}


def entries(mem, drop=()):
    rows = []
    for s in np.flatnonzero(np.asarray(mem.valid)):
        ordinal = np.asarray(mem.ordinal[s]).tolist()
        if "ord_arm" in drop:
            ordinal = [-1 if kind & M.ORD_ARM else o for kind, o in enumerate(ordinal)]
        if "ord_all" in drop:
            ordinal = [-1] * M.NUM_ORD
        row = dict(verb=int(mem.verb[s]), arm=int(mem.arm[s]), obj_id=int(mem.obj_id[s]),
                   obj_class=int(mem.obj_class[s]), t=int(mem.t[s]), order=int(mem.order[s]), ordinal=ordinal)
        for f in drop:
            if f in row:
                row[f] = -1
        rows.append(row)
    return sorted(rows, key=lambda r: r["obj_id"])


@settings(max_examples=25, deadline=None)
@given(seq=writes_st.filter(lambda s: len(s) <= K))
def test_modes_drop_exactly_what_they_name(seq):
    xs = padded(seq)
    full = jax.device_get(run_writes("full")(xs))
    none = jax.device_get(run_writes("none")(xs))
    empty = jax.device_get(M.init(K, V, C, "none"))
    for a, b in zip(jax.tree_util.tree_leaves(none), jax.tree_util.tree_leaves(empty)):
        np.testing.assert_array_equal(a, b)
    for mode, drop in _DROPPED.items():
        mem = jax.device_get(run_writes(mode)(xs))
        assert entries(mem) == entries(full, drop), mode
        assert int(mem.n_writes) == len(seq) and int(mem.valid.sum()) == len(seq)
    tags = jax.device_get(run_writes("no_agent_tags")(xs))
    np.testing.assert_array_equal(tags.writes.sum(axis=2), full.writes.sum(axis=2))  # only the arm key differs
    assert int(tags.writes[:, :, :2].sum()) == 0


def test_no_temporal_order_slots_do_not_follow_time():
    seq = [(0, i % 2, i % C) for i in range(K)]
    mem = run_writes("no_temporal_order")(padded(seq))
    assert np.asarray(mem.valid).all()
    assert np.asarray(mem.obj_id).tolist() != sorted(np.asarray(mem.obj_id).tolist())
    assert (np.asarray(mem.order) == -1).all() and (np.asarray(mem.t) == -1).all()


def test_rejects_out_of_range_writes_and_bad_modes():
    mem = M.init(3, V, C)
    for bad in [(V, 0, 1), (-1, 0, 1), (0, 2, 1), (0, -1, 1), (0, 0, C)]:
        out = M.write(mem, bad[0], bad[1], 5, bad[2], 1)
        assert int(out.n_rejected) == 1 and int(out.n_writes) == 0 and not bool(out.valid.any())
    assert int(M.write(mem, 0, 0, 5, 1, 1, enable=False).n_rejected) == 0
    with pytest.raises(ConfigError, match="policy.memory_mode.*did you mean 'none'"):
        M.init(3, V, C, "nones")
    with pytest.raises(ConfigError, match="policy.memory_capacity"):
        M.init(0, V, C)


def test_vmap_over_memories_equals_per_sample():
    rng = np.random.default_rng(1)
    seqs = [[tuple(int(x) for x in rng.integers(0, (V, 2, C))) for _ in range(int(rng.integers(0, N)))]
            for _ in range(4)]
    xs = [padded(s) for s in seqs]
    batched = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)
    f = jax.jit(jax.vmap(lambda x: M.write_many(M.init(K, V, C), *x)))
    out = f(batched)
    q = M.query(jnp.array([0, 1, 2, 0]), jnp.array([-1, 1, -1, 2]), jnp.array([-1, -1, 1, 0]),
                jnp.array([1, 0, -1, 0]), jnp.array([False, True, False, False]))
    recs = jax.vmap(M.retrieve)(out, q)
    for b in range(4):
        single = run_writes("full")(xs[b])
        for x, y in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(out)):
            np.testing.assert_array_equal(x, y[b])
        rec = M.retrieve(single, jax.tree_util.tree_map(lambda a: a[b], q))
        for x, y in zip(jax.tree_util.tree_leaves(rec), jax.tree_util.tree_leaves(recs)):
            np.testing.assert_array_equal(x, y[b])


@pytest.mark.optimized
def test_million_writes_constant_size_and_pinned_recall():
    """10^6 writes under lax.scan: shapes fixed, counters exact, a pinned first write still recalled."""
    n, num_verbs, num_classes, cap = 10**6, 6, 17, 16
    mem = M.init(cap, num_verbs, num_classes)
    mem = M.write(mem, 2, 1, 7, 5, 0)  # "the first one you stowed" (verb 2)
    first = M.query(2, k=0)
    mem = M.pin(mem, first)
    before = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), mem)
    rng = np.random.default_rng(0)
    xs = (rng.integers(0, num_verbs, n), rng.integers(0, 2, n), 1000 + np.arange(n),
          rng.integers(0, num_classes, n), 1 + np.arange(n))
    xs = tuple(jnp.asarray(x, jnp.int32) for x in xs)
    f = jax.jit(M.write_many)
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(mem, *xs))
    seconds = time.perf_counter() - t0
    after = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), out)
    assert before == after
    assert int(out.n_writes) == n + 1 and int(out.valid.sum()) == cap
    assert int(out.valid.sum()) + int(out.summary.count.sum()) == n + 1
    counts = np.zeros((num_verbs, num_classes), int)
    np.add.at(counts, (np.asarray(xs[0]), np.asarray(xs[3])), 1)
    counts[2, 5] += 1
    np.testing.assert_array_equal(np.asarray(out.writes).sum(axis=2), counts)
    rec = M.retrieve(out, first)
    assert bool(rec.found) and int(rec.obj_id) == 7
    print(f"\n10^6 memory writes: {seconds:.2f} s including compile ({seconds / n:.2e} s/write upper bound)")


def test_write_events_is_left_then_right_and_any_verb_queries():
    mem = M.init(4, V, C)
    mem = M.write_events(mem, jnp.array([True, True]), jnp.array([0, 2]), jnp.array([5, 6]), jnp.array([1, 3]), 9)
    mem = M.write_events(mem, jnp.array([False, True]), jnp.array([1, 1]), jnp.array([7, 8]), jnp.array([2, 2]), 10)
    ref = M.init(4, V, C)
    for v, a, o, c, t in [(0, 0, 5, 1, 9), (2, 1, 6, 3, 9), (1, 1, 8, 2, 10)]:
        ref = M.write(ref, v, a, o, c, t)
    for x, y in zip(jax.tree_util.tree_leaves(mem), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_array_equal(x, y)
    # "the last thing the right arm moved" (any verb) and "the second action overall"
    assert int(M.retrieve(mem, M.query(-1, arm=M.RIGHT)).obj_id) == 8
    assert int(M.retrieve(mem, M.query(-1, k=1)).obj_id) == 6
