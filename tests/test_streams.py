"""Stream composer and instruction language: determinism, shapes, and the staged situations."""
from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from arms_jax.plumbing.errors import ConfigError
from sim_mjx import language, objects, streams

N_PER_FAMILY = 64
COMP = streams.Composer(slot_kind=tuple(objects.KINDS[s % 4] for s in range(8)))


@pytest.fixture(scope="module")
def programs():
    fams = np.repeat(np.arange(4), N_PER_FAMILY)
    fn = jax.jit(lambda k: streams.compose_batch(k, fams, COMP))
    return jax.tree.map(np.asarray, fn(jax.random.key(0))), fn


def _rows(p, i):
    return jax.tree.map(lambda x: x[i], p)


def test_deterministic_by_seed(programs):
    p, fn = programs
    again = jax.tree.map(np.asarray, fn(jax.random.key(0)))
    other = jax.tree.map(np.asarray, fn(jax.random.key(1)))
    assert all(np.array_equal(a, b) for a, b in zip(p, again))
    assert not np.array_equal(p.ev_pos, other.ev_pos)


def test_shapes_fixed(programs):
    p, _ = programs
    B = 4 * N_PER_FAMILY
    assert p.ev_pos.shape == (B, streams.MAX_EVENTS, 2)
    assert p.in_kind.shape == (B, streams.MAX_INSTR)
    assert p.family.tolist() == np.repeat(np.arange(4), N_PER_FAMILY).tolist()


def test_classes_fit_their_slots_and_cells_are_distinct(programs):
    p, _ = programs
    for i in range(p.family.shape[0]):
        v = p.ev_valid[i]
        for e in np.flatnonzero(v):
            assert objects.CLASSES[p.ev_class[i, e]].kind == COMP.slot_kind[p.ev_slot[i, e]]
        pos = p.ev_pos[i][v]
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos))
        assert d.min() > 0.1 - 2 * np.sqrt(2) * streams.CELL_JITTER  # never two objects on one cell
        assert len(set(p.ev_slot[i][v].tolist())) == v.sum()  # a slot is used once per episode
        assert (p.ev_tick[i][v] < COMP.length).all()


def _matches(p, i, n, e):
    cls = p.ev_class[i, e]
    return cls == p.in_what[i, n] if p.in_by_class[i, n] else streams.CLASS_CATEGORY[cls] == p.in_what[i, n]


def test_family_a_guard_fires_once_on_the_free_side(programs):
    p, _ = programs
    for i in np.flatnonzero(p.family == 0):
        guard = int(np.flatnonzero(p.in_kind[i] == streams.GUARD)[0])
        hits = [e for e in np.flatnonzero(p.ev_valid[i]) if _matches(p, i, guard, e)]
        assert len(hits) == 1 and p.ev_pos[i, hits[0], 0] > 0.1 and p.ev_tick[i, hits[0]] > 0
        fg = [e for e in np.flatnonzero(p.ev_valid[i]) if objects.CLASSES[p.ev_class[i, e]].category == "cup"]
        assert len(fg) == 2 and all(p.ev_pos[i, e, 0] < -0.1 for e in fg)


def test_family_b_recall_is_answerable_and_pairs_occur(programs):
    p, _ = programs
    same = 0
    for i in np.flatnonzero(p.family == 1):
        fruit = [e for e in np.flatnonzero(p.ev_valid[i]) if objects.CLASSES[p.ev_class[i, e]].category == "fruit"]
        assert len(fruit) == 2
        a, b = fruit
        assert np.sign(p.ev_pos[i, a, 0]) != np.sign(p.ev_pos[i, b, 0])  # one per side, so one per arm
        same += p.ev_class[i, a] == p.ev_class[i, b]
        n = int(np.flatnonzero(p.in_kind[i] >= streams.RECALL_ORD)[0])
        assert p.in_tick[i, n] > max(p.ev_tick[i, a], p.ev_tick[i, b])
        if p.in_kind[i, n] == streams.RECALL_CLASS:
            n_cls = sum(p.ev_class[i, e] == p.in_what[i, n] for e in fruit)
            assert n_cls >= 1 and (p.in_ordinal[i, n] == 0 or n_cls == 2)
    assert 0.25 < same / N_PER_FAMILY < 0.75  # a same-class pair about half the time


def test_family_c_duplicate_appears_after_the_move(programs):
    p, _ = programs
    for i in np.flatnonzero(p.family == 2):
        v = np.flatnonzero(p.ev_valid[i])
        assert len(v) == 2 and p.ev_class[i, v[0]] == p.ev_class[i, v[1]]
        assert p.ev_tick[i, v[1]] >= COMP.skill_ticks
        kinds = p.in_kind[i][p.in_valid[i]].tolist()
        assert kinds == [streams.FG, streams.RELOCATE]


def test_family_d_two_guards_with_distinct_tiers_pending_together(programs):
    p, _ = programs
    for i in np.flatnonzero(p.family == 3):
        guards = np.flatnonzero((p.in_kind[i] == streams.GUARD) & p.in_valid[i])
        assert len(guards) == 2 and set(p.in_priority[i, guards].tolist()) == {1, 2}
        late = sorted(p.ev_tick[i][p.ev_valid[i]])[-2:]
        assert late[1] - late[0] < COMP.skill_ticks  # the last two arrive while both arms are busy
        # ... and after the guard arm has grasped the first fruit (a third of a skill), before it is done
        t1 = int(p.ev_tick[i][2])
        assert t1 + COMP.skill_ticks // 2 <= late[0] and late[1] <= t1 + 4 * COMP.skill_ticks // 5


def test_instructions_render_both_splits(programs):
    p, _ = programs
    train = [t for i in range(0, p.family.shape[0], 7) for _, t, _ in streams.instructions(_rows(p, i), "train")]
    held = [t for i in range(0, p.family.shape[0], 7) for _, t, _ in streams.instructions(_rows(p, i), "heldout")]
    assert train and held and not set(train) & set(held)
    assert all("{" not in t and "  " not in t for t in train + held)


def test_heldout_templates_never_in_train():
    tpl = language.templates()
    for kind in language.KINDS:
        assert not set(tpl[kind]["train"]) & set(tpl[kind]["heldout"])


def test_user_template_file(tmp_path):
    tpl = json.loads(json.dumps(language.templates()))
    tpl["guard"]["heldout"] = ["watch for {a_what} and put it in the {dest}{urgency}"]
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(tpl))
    txt = language.render(language.Instr(kind=streams.GUARD, what=0, dest=0), "heldout",
                          objects.CLASS_NAMES, streams.CATEGORIES, str(path))
    assert txt == "watch for an apple and put it in the bin"
    tpl["guard"]["heldout"] = ["watch for {colour}"]
    path.write_text(json.dumps(tpl))
    language.templates.cache_clear()
    with pytest.raises(ConfigError, match="unknown placeholder"):
        language.templates(str(path))
    with pytest.raises(ConfigError, match="not found"):
        language.templates(str(tmp_path / "nope.json"))


def test_composer_rejects_too_few_slots():
    with pytest.raises(ConfigError, match="sim.num_slots"):
        streams.Composer(slot_kind=tuple(objects.KINDS)).check()
    with pytest.raises(ConfigError, match="stream.ticks"):
        streams.Composer(slot_kind=COMP.slot_kind, length=100).check()


def test_every_package_instruction_fits_the_default_slots_whole():
    """Every rendering of every template (each kind, split, paraphrase, class or category, destination,
    ordinal, arm and urgency) fits policy.instr_len / data.instr_len with its BOS, kind tag and EOS, so
    no instruction loses its destination or urgency (they come last) to the token slot."""
    import itertools

    from arms_jax.policy_config import PolicyConfig
    from sim_mjx import language
    from train.config import DataConfig
    tpl = language.templates()
    longest = 0
    for split, kind in itertools.product(language.SPLITS, range(len(language.KINDS))):
        for par, by_class, dest, ordinal, arm, prio in itertools.product(
                range(language.num_paraphrases(kind, split)), (True, False), range(len(language.RECEPTACLES)),
                range(len(tpl["ordinal"][split])), range(len(tpl["arm"][split])), range(language.PRIORITY_TIERS)):
            names = objects.CLASS_NAMES if by_class else streams.CATEGORIES
            for what in range(-1, len(names)):
                text = language.render(language.Instr(kind=kind, what=what, by_class=by_class, dest=dest,
                                                      ordinal=ordinal, arm=arm, priority=prio, paraphrase=par),
                                       split, objects.CLASS_NAMES, streams.CATEGORIES)
                longest = max(longest, len(text.encode("utf-8")))
    assert longest == 94   # "keep an eye out: once a tennis ball is placed, drop it into the tray whenever ..."
    assert longest + 3 <= PolicyConfig().instr_len and longest + 3 <= DataConfig().instr_len
