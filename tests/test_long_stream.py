"""Never-reset streams: memory and process size stay flat however long the stream runs.

fast: 10^4 ticks of the memory + context path (completions written, a pending recall pinned and
      answered, memory and state sentences built into a context every tick), no physics.
slow: 30,000 ticks (10 minutes at 50 Hz) of the whole policy tick (gate, state head, memory,
      event-driven backbone, flow queues) on the scripted stream of arms_jax.synthetic_stream;
      writes docs/long_stream.png. Run it with
          python -m pytest tests/test_long_stream.py -m slow -q
"""
from __future__ import annotations

import dataclasses
import functools
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax import context as ctx_lib, memory as M, synthetic_stream as SS
from arms_jax.policy import Policy
from arms_jax.policy_config import PRESETS as POLICY_PRESETS
from models.config import PRESETS as MODEL_PRESETS
from sim_mjx import streams
from sim_mjx.objects import CLASS_NAMES

DONE_EVERY, CLASSES, VERBS = 7, 5, 3
DOCS = Path(__file__).resolve().parents[1] / "docs"


def rss_mb() -> float:
    """Resident set size of this process (MiB), from /proc."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("VmRSS not found in /proc/self/status")


def nbytes(tree) -> int:
    return sum(x.nbytes for x in jax.tree.leaves(tree))


def event_at(t):
    """The scripted completion of tick t: (valid, verb, arm, uid, class) — arms alternate, classes cycle."""
    n = t // DONE_EVERY
    return t % DONE_EVERY == DONE_EVERY - 1, n % VERBS, n % 2, n, (n // 2) % CLASSES


RECALL_Q = M.query(verb=streams.BIN, k=1)   # "the second one you stowed"


@functools.partial(jax.jit, static_argnums=(2,))
def memory_context_chunk(mem, t0, ticks):
    pc = POLICY_PRESETS["tiny"]

    def tick(m, t):
        valid, verb, arm, uid, cls = event_at(t)
        m = M.write(m, verb, arm, uid, cls, t, enable=valid)
        m = M.pin(M.clear_pins(m), RECALL_Q)
        segs = [ctx_lib.state_segment(jnp.array([t % 8, 0]), jnp.array([cls, -1]), t % 3 == 0,
                                      pc.state_sentence_len),
                ctx_lib.memory_segment(m, RECALL_Q, pc.memory_sentence_len, pc.memory_sentence_items)]
        c = ctx_lib.build(segs)
        return m, (c.mask.sum(), m.valid.sum())
    return jax.lax.scan(tick, mem, t0 + jnp.arange(ticks))


def test_memory_context_path_10k_ticks_flat():
    pc = POLICY_PRESETS["tiny"]
    mem0 = M.init(pc.memory_capacity, len(streams.language.RECEPTACLES), len(CLASS_NAMES))
    shapes0 = jax.tree.map(lambda x: (x.shape, x.dtype), mem0)
    chunk, n_chunks = 2500, 4
    mem, rss = mem0, []
    for c in range(n_chunks):
        mem, (ctx_len, n_valid) = memory_context_chunk(mem, jnp.int32(c * chunk), chunk)
        jax.block_until_ready(mem)
        rss.append(rss_mb())
    ticks = chunk * n_chunks
    assert jax.tree.map(lambda x: (x.shape, x.dtype), mem) == shapes0 and nbytes(mem) == nbytes(mem0)
    # exact bookkeeping against a NumPy replay of the script
    ev = [event_at(t) for t in range(ticks)]
    writes = [e for e in ev if e[0]]
    assert int(mem.n_writes) == len(writes) and len(writes) > 1000
    counts = np.zeros((VERBS, len(CLASS_NAMES), 3), np.int64)
    for _, verb, arm, _, cls in writes:
        counts[verb, cls, arm] += 1
    np.testing.assert_array_equal(np.asarray(mem.writes), counts)
    assert int(mem.valid.sum()) + int(mem.summary.count.sum()) == len(writes)  # nothing lost, only folded
    # the pinned answer of the pending recall survived ~1400 consolidations
    stows = [w for w in writes if w[1] == streams.BIN]
    rec = M.retrieve(mem, RECALL_Q)
    assert bool(rec.found) and int(rec.obj_id) == stows[1][3]
    assert int(np.asarray(n_valid)[-1]) == pc.memory_capacity
    # process memory flat once compiled (first chunk pays for the compile)
    assert rss[-1] - rss[1] < 30.0, rss


@pytest.mark.slow
def test_policy_30k_tick_stream_flat(tmp_path):
    ticks, chunk = 30_000, 1000
    mc = MODEL_PRESETS["tiny"]
    pc = dataclasses.replace(POLICY_PRESETS["tiny"], executor="flow")
    spec = SS.StreamSpec(num_slots=4, instr_len=pc.instr_len)
    policy = Policy(pc, mc, spec.num_slots)
    params = policy.init_params(jax.random.PRNGKey(0))

    @jax.jit
    def run(ps, t0):
        def body(s, t):
            _, s, info = policy.step(params, s, SS.stream_obs(spec, t))
            return s, info["backbone_called"]
        return jax.lax.scan(body, ps, t0 + jnp.arange(chunk))

    ps = policy.init_state(jax.random.PRNGKey(1), np.zeros(14))
    mem_bytes0, ps_bytes0 = nbytes(ps.memory), nbytes(ps)
    rows, t_start = [], time.perf_counter()
    for c in range(ticks // chunk):
        ps, called = run(ps, jnp.int32(c * chunk))
        jax.block_until_ready(ps)
        rows.append(dict(tick=(c + 1) * chunk, rss_mb=rss_mb(), memory_entries=int(ps.memory.valid.sum()),
                         memory_summary=int(ps.memory.summary.count.sum()), writes=int(ps.memory.n_writes),
                         memory_bytes=nbytes(ps.memory), state_bytes=nbytes(ps),
                         backbone_calls=int(ps.backbone_calls), seconds=time.perf_counter() - t_start))
    assert int(ps.ticks) == ticks
    assert all(r["memory_bytes"] == mem_bytes0 and r["state_bytes"] == ps_bytes0 for r in rows)
    assert rows[-1]["writes"] == ticks // spec.done_every
    assert rows[-1]["memory_entries"] + rows[-1]["memory_summary"] == rows[-1]["writes"]
    assert rows[-1]["backbone_calls"] < ticks
    rss = np.array([r["rss_mb"] for r in rows])
    assert rss[-1] - rss[2] < 50.0, rss.tolist()
    _plot(rows, DOCS / "long_stream.png" if os.access(DOCS, os.W_OK) else tmp_path / "long_stream.png")


def _plot(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = np.array([r["tick"] for r in rows]) * 0.02 / 60.0  # minutes at 50 Hz
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(t, [r["memory_entries"] for r in rows], label="raw entries (capacity)")
    ax[0].plot(t, [r["memory_bytes"] for r in rows], label="memory pytree bytes")
    ax[0].plot(t, [r["writes"] for r in rows], "--", label="completed actions written")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("stream time (min, 50 Hz)")
    ax[0].set_title("memory size")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, [r["rss_mb"] for r in rows])
    ax[1].set_ylim(0, max(r["rss_mb"] for r in rows) * 1.2)
    ax[1].set_xlabel("stream time (min, 50 Hz)")
    ax[1].set_ylabel("MiB")
    ax[1].set_title("process RSS")
    fig.suptitle(f"{rows[-1]['tick']} ticks never reset, {rows[-1]['backbone_calls']} backbone calls, "
                 f"{rows[-1]['seconds']:.0f} s on {jax.devices()[0].platform}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
