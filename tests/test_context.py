"""Context interface and in-jit sentences: exact text, ablation isolation, fixed shapes, vmap."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from arms_jax import context as ctx, memory as M, sentences as S
from arms_jax.plumbing.errors import ConfigError
from arms_jax.policy_config import PRESETS, PolicyConfig
from models import tokenizer as tok
from sim_mjx.objects import CLASS_NAMES, class_id

FR = S.fragments()
STOW = FR.verbs.index("stowed")
PLACE = FR.verbs.index("placed")
D = 4

memory_sentence = jax.jit(S.memory_sentence, static_argnums=(0, 3, 4))
state_sentence = jax.jit(S.state_sentence, static_argnums=(0, 4))


def said(ids) -> str:
    return tok.decode(ids)


@pytest.fixture(scope="module")
def stream_memory():
    """The paper's example: the right arm stowed a banana, then a carrot (a mug placed in between)."""
    out = {}
    for mode in M.MODES:
        m = M.init(8, len(FR.verbs), len(CLASS_NAMES), mode)
        m = M.write(m, STOW, M.RIGHT, 7, class_id("banana"), 100)
        m = M.write(m, PLACE, M.LEFT, 9, class_id("mug"), 150)
        m = M.write(m, STOW, M.RIGHT, 8, class_id("carrot"), 200)
        out[mode] = m
    return out


def test_memory_sentence_reads_like_the_paper(stream_memory):
    second = M.query(STOW, k=1)  # "the second one you stowed"
    ids, mask = memory_sentence(FR, stream_memory["full"], second, 128, 2)
    assert said(ids) == "<memory>earlier the right arm stowed the carrot second, the banana first"
    assert int(mask.sum()) == len(said(ids).encode()) - len("<memory>") + 1 and not ids[~mask].any()
    ids, _ = memory_sentence(FR, stream_memory["no_agent_tags"], second, 128, 2)
    assert said(ids) == "<memory>earlier the carrot was stowed second, the banana first"
    ids, _ = memory_sentence(FR, stream_memory["no_temporal_order"], second, 128, 2)
    assert said(ids) in ("<memory>earlier the right arm stowed the carrot, the banana",
                         "<memory>earlier the right arm stowed the banana, the carrot")
    ids, mask = memory_sentence(FR, stream_memory["none"], second, 128, 2)
    assert not mask.any() and not ids.any()
    ids, _ = memory_sentence(FR, stream_memory["full"], M.query(FR.verbs.index("boxed")), 64, 2)
    assert said(ids) == "<memory>nothing earlier matches"
    ids, mask = memory_sentence(FR, stream_memory["full"], M.query(STOW, active=False), 64, 2)
    assert not mask.any()
    ids, _ = memory_sentence(FR, stream_memory["full"], M.query(PLACE, arm=M.LEFT, k=0), 64, 2)
    assert said(ids) == "<memory>earlier the left arm placed the mug first"


def test_ordinals_past_the_words():
    got = [said(S.assemble(FR, S._ordinal_pieces(FR, jnp.int32(o)), 16)[0])
           for o in (0, 11, 12, 19, 20, 21, 22, 100, 110, 111, 112, 1233)]
    assert got == [" first", " twelfth", " 13th", " 20th", " 21st", " 22nd", " 23rd", " 101st", " 111th",
                   " 112th", " 113th", " 1234th"]
    assert said(S.assemble(FR, S._ordinal_pieces(FR, jnp.int32(-1)), 16)[0]) == ""


def test_state_sentence_text():
    ids, mask = state_sentence(FR, jnp.array([2, 0]), jnp.array([class_id("mug"), 3]), False, 96)
    assert said(ids) == "<state>left arm grasping mug; right arm idle; path clear"
    ids, _ = state_sentence(FR, jnp.array([4, 6]), jnp.array([class_id("tennis_ball"), -1]), True, 96)
    assert said(ids) == "<state>left arm transporting tennis ball; right arm releasing; collision ahead"
    ids, mask = state_sentence(FR, jnp.array([4, 6]), jnp.array([0, 0]), True, 10)
    assert mask.all() and said(ids) == "<state>" + "left arm transporting"[:9]  # <state> is one token


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, len(FR.primitives) - 1), min_size=2, max_size=2),
       st.lists(st.integers(-1, len(CLASS_NAMES) - 1), min_size=2, max_size=2), st.booleans())
def test_state_sentence_matches_host_rendering(prim, cls, collision):
    """The in-jit sentence equals the same sentence written with Python strings, and fits the config."""
    ids, mask = state_sentence(FR, jnp.array(prim), jnp.array(cls), collision, PolicyConfig().state_sentence_len)

    def arm(p, c):
        words = [S._gerund(FR.primitives[p])] + ([CLASS_NAMES[c].replace("_", " ")] if p > 0 and c >= 0 else [])
        return " ".join(words)

    text = f"left arm {arm(prim[0], cls[0])}; right arm {arm(prim[1], cls[1])}; " + \
        ("collision ahead" if collision else "path clear")
    assert said(ids) == "<state>" + text and int(mask.sum()) == 1 + len(text.encode())


def test_default_lengths_fit_the_vocabulary():
    assert S.state_sentence_max_len(FR) <= PolicyConfig().state_sentence_len
    for cfg in PRESETS.values():
        # the first item (the answer) always fits; later ones may be cut
        assert S.memory_sentence_max_len(FR, 1) <= cfg.memory_sentence_len


def _segments(key, mem, q, prim, cls, collision):
    k1, k2 = jax.random.split(key)
    img = ctx.embed_segment(jax.random.normal(k1, (5, D)), jnp.arange(5) < 4)
    instr_ids = jax.random.randint(k2, (2, 6), tok.BYTE_OFFSET, tok.VOCAB_SIZE)
    instr = ctx.instruction_segment(instr_ids, jnp.ones((2, 6), bool).at[1, 4:].set(False))
    state = ctx.state_segment(prim, cls, collision, 96, FR)
    memory = ctx.memory_segment(mem, q, 96, 2, FR)
    return [img, instr, state, memory]


@jax.jit
def _context(key, mem, q, prim, cls, collision, drop):
    return ctx.build(_segments(key, mem, q, prim, cls, collision), ablate=drop)


def _args(stream_memory):
    return (jax.random.PRNGKey(0), stream_memory["full"], M.query(STOW, k=1), jnp.array([2, 0]),
            jnp.array([class_id("mug"), -1]), jnp.array(False))


def test_build_layout(stream_memory):
    c = _context(*_args(stream_memory), jnp.zeros(ctx.NUM_SEG, bool))
    t = 5 + 12 + 96 + 96
    assert c.tokens.shape == c.mask.shape == c.segment_ids.shape == c.use_embed.shape == (t,)
    assert c.embeds.shape == (t, D) and c.tokens.dtype == jnp.int32
    seg = np.asarray(c.segment_ids)
    assert (seg[:5] == ctx.SEG_IMAGE).all() and (seg[5:17] == ctx.SEG_INSTR).all()
    assert (seg[17:113] == ctx.SEG_STATE).all() and (seg[113:] == ctx.SEG_MEMORY).all()
    assert np.asarray(c.use_embed).tolist() == [True] * 5 + [False] * (t - 5)
    assert not np.asarray(c.embeds[5:]).any() and not np.asarray(c.tokens[:5]).any()
    assert np.asarray(c.mask[:5]).tolist() == [True] * 4 + [False]
    assert said(np.asarray(c.tokens[17:113])) == "<state>left arm grasping mug; right arm idle; path clear"
    assert said(np.asarray(c.tokens[113:])).startswith("<memory>earlier the right arm stowed the carrot second")


@pytest.mark.parametrize("removed", [ctx.SEG_IMAGE, ctx.SEG_INSTR, ctx.SEG_STATE, ctx.SEG_MEMORY])
def test_ablation_removes_one_segment_and_nothing_else(stream_memory, removed):
    args = _args(stream_memory)
    full = jax.device_get(_context(*args, jnp.zeros(ctx.NUM_SEG, bool)))
    cut = jax.device_get(_context(*args, jnp.zeros(ctx.NUM_SEG, bool).at[removed].set(True)))
    gone = full.segment_ids == removed
    assert gone.any()
    for name in ("tokens", "embeds", "mask", "segment_ids", "use_embed"):
        a, b = getattr(full, name), getattr(cut, name)
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(a[~gone], b[~gone])  # bit-identical elsewhere
    np.testing.assert_array_equal(cut.segment_ids, full.segment_ids)
    assert not cut.mask[gone].any() and not cut.tokens[gone].any() and not cut.embeds[gone].any()
    assert not cut.use_embed[gone].any()
    # the static form gives the same context
    static = ctx.build(_segments(*args), ablate=(ctx.SEG_NAMES[removed],))
    for a, b in zip(jax.tree_util.tree_leaves(static), jax.tree_util.tree_leaves(cut)):
        np.testing.assert_array_equal(a, b)


def test_switching_ablations_does_not_recompile(stream_memory):
    args = _args(stream_memory)
    _context(*args, jnp.zeros(ctx.NUM_SEG, bool))
    size = _context._cache_size()
    for kind in range(ctx.NUM_SEG):
        _context(*args, jnp.zeros(ctx.NUM_SEG, bool).at[kind].set(True))
    assert _context._cache_size() == size


def test_vmap_over_a_batch_equals_per_sample(stream_memory):
    b = 3
    mems = [stream_memory["full"], M.write(stream_memory["full"], STOW, M.LEFT, 11, class_id("apple"), 300),
            stream_memory["no_agent_tags"]]
    mem_b = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *mems[:2], mems[0])
    queries = [M.query(STOW, k=1), M.query(STOW, k=0, from_last=True), M.query(PLACE)]
    q_b = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *queries)
    keys = jax.random.split(jax.random.PRNGKey(3), b)
    prim = jnp.array([[2, 0], [4, 6], [0, 0]])
    cls = jnp.array([[15, -1], [0, 5], [-1, -1]])
    coll = jnp.array([False, True, False])
    drop = jnp.zeros((b, ctx.NUM_SEG), bool).at[1, ctx.SEG_STATE].set(True)
    batched = jax.vmap(_context)(keys, mem_b, q_b, prim, cls, coll, drop)
    for i in range(b):
        mem_i = mems[i] if i < 2 else mems[0]
        single = _context(keys[i], mem_i, queries[i], prim[i], cls[i], coll[i], drop[i])
        for x, y in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_array_equal(x, y[i])
    assert said(np.asarray(batched.tokens[1, 113:])).startswith(
        "<memory>earlier the left arm stowed the apple third, the right arm stowed the carrot second")


def test_errors_and_policy_ablation():
    with pytest.raises(ConfigError, match="context segment: expected one of"):
        ctx.build([ctx.text_segment(jnp.zeros(3, jnp.int32), jnp.ones(3, bool), ctx.SEG_INSTR)], ablate=("memroy",))
    with pytest.raises(ConfigError, match="same shape"):
        ctx.text_segment(jnp.zeros(3, jnp.int32), jnp.ones(4, bool), ctx.SEG_INSTR)
    with pytest.raises(ConfigError, match="embedding widths differ"):
        ctx.build([ctx.embed_segment(jnp.zeros((2, 3)), jnp.ones(2, bool)),
                   ctx.embed_segment(jnp.zeros((2, 4)), jnp.ones(2, bool), ctx.SEG_GATE)])
    with pytest.raises(ConfigError, match=r"bool\[8\]"):
        ctx.build([ctx.text_segment(jnp.zeros(3, jnp.int32), jnp.ones(3, bool), ctx.SEG_INSTR)],
                  ablate=jnp.zeros(3, bool))
    assert ctx.policy_ablation("full", True) == ()
    assert ctx.policy_ablation("none", False) == (ctx.SEG_MEMORY, ctx.SEG_STATE)
    with pytest.raises(ConfigError, match="policy.memory_mode"):
        ctx.policy_ablation("nope", True)
