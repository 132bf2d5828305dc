"""Skill demonstrations: staging, sentences, the oracle's reading of them, shards, and (slow) real rollouts.

Fast: programs composed under jit (determinism, roles, distractor pairs, zones), the sentences,
the oracle's task table and dispatch on the staged world without physics, and a shard of each
skill (fake rollout) through the index, validation, inspect, the Loader and the LeRobot export.
Slow: the six skills acted by the oracle in MJX with the head camera, as `arms data build
--skills` does (the batched oracle compiles for minutes on 2 cores).
"""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax import config
from arms_jax.plumbing.errors import ConfigError
from sim_mjx import language, objects, oracle, skill_demos as sd, streams
from sim_mjx.config import SimConfig
from sim_mjx.scene import build_scene
from train import build, dataset as ds, mcap_io
from train.config import DataConfig
from train.data import Loader
from tests.train_fixtures import random_tick_record

S = 8
N_PER_SKILL = 12
SKILLS = np.repeat(np.arange(len(sd.SKILLS)), N_PER_SKILL)


@pytest.fixture(scope="session")
def scene():
    return build_scene(SimConfig(num_slots=S))


@pytest.fixture(scope="session")
def comp(scene):
    c = sd.SkillComposer.for_scene(scene)
    c.check()
    return c


@pytest.fixture(scope="session")
def demos(comp):
    fn = jax.jit(lambda k: sd.compose_batch(k, SKILLS, comp))
    return jax.tree.map(np.asarray, fn(jax.random.key(0))), fn


def _row(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _objects(d):
    """(uid, slot, class, tick, xy) of every staged object of one demo."""
    p = d.program
    return [(int(p.ev_obj[e]), int(p.ev_slot[e]), int(p.ev_class[e]), int(p.ev_tick[e]), p.ev_pos[e])
            for e in np.flatnonzero(p.ev_valid)]


# ------------------------------------------------------------------ composing

def test_deterministic_by_seed_and_fixed_shapes(demos, comp):
    d, fn = demos
    again = jax.tree.map(np.asarray, fn(jax.random.key(0)))
    other = jax.tree.map(np.asarray, fn(jax.random.key(1)))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(d), jax.tree.leaves(again)))
    assert not np.array_equal(d.program.ev_pos, other.program.ev_pos)
    B = len(SKILLS)
    assert d.program.ev_pos.shape == (B, streams.MAX_EVENTS, 2) and d.program.in_kind.shape == (B, streams.MAX_INSTR)
    assert d.skill.tolist() == SKILLS.tolist()
    assert (d.program.family == sd.FAMILY_BASE + SKILLS).all() and (d.program.length == 260).all()
    # one demo does not depend on the batch it is composed in
    one = jax.tree.map(np.asarray, build.demos_for([3], 5, comp))
    many = jax.tree.map(np.asarray, build.demos_for([0, 1, 2, 3], 5, comp))
    assert all(np.array_equal(a[0], b[3]) for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(many)))


def test_roles_fit_slots_cells_and_distractor_pairs(demos, comp):
    d, _ = demos
    bin_c, bin_h = np.asarray(comp.bin_center), np.asarray(comp.bin_half)
    for i in range(len(SKILLS)):
        di = _row(d, i)
        objs = _objects(di)
        skill = sd.SKILLS[int(di.skill)]
        for uid, slot, cls, _, _ in objs:
            assert objects.CLASSES[cls].kind == comp.slot_kind[slot]
        assert len({o[1] for o in objs}) == len(objs)                      # a slot is used once
        targets = [int(u) for u in di.target_obj if u >= 0]
        t_cls = {objs[u][2] for u in targets}
        distractors = [o for o in objs if di.distractor[o[0]]]
        assert len(targets) + len(distractors) == len(objs)
        # >= 2 same-class pairs of non-target classes, untouched by the sentence
        by_cls: dict[int, int] = {}
        for o in distractors:
            by_cls[o[2]] = by_cls.get(o[2], 0) + 1
        pairs = [c for c, n in by_cls.items() if n >= 2 and c not in t_cls]
        assert len(pairs) >= comp.distractor_pairs == 2, (skill, by_cls)
        on_table = [o for o in objs if not (skill == "bin_to_box" and o[0] == targets[0])]
        xy = np.stack([o[4] for o in on_table])
        gap = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
        assert gap.min() > 0.1 - 2 * np.sqrt(2) * streams.CELL_JITTER      # never two objects on one cell
        # distractors keep off the cells next to the moved targets (with one target there is room)
        if skill != "both_arms":
            cell = lambda xy: streams.CELLS[np.argmin(np.linalg.norm(streams.CELLS - xy, axis=-1))]  # noqa: E731
            for u in targets if skill != "bin_to_box" else []:
                for o in distractors:
                    if o[0] not in targets and not (skill == "pick_side" and o[2] == objs[u][2]):
                        assert np.linalg.norm(cell(o[4]) - cell(objs[u][4])) >= comp.clearance, (skill, o)
        tx = objs[targets[0]][4][0]
        if skill == "stow_bin":
            assert abs(tx) > 0.1 and int(di.target_arm[0]) == int(tx > 0)
        elif skill == "place_box":
            assert tx <= streams.CELL_JITTER and int(di.target_arm[0]) == 0
        elif skill == "place_tray":
            assert tx >= -streams.CELL_JITTER and int(di.target_arm[0]) == 1
        elif skill == "both_arms":
            assert objs[0][4][0] < -0.1 and objs[1][4][0] > 0.1 and len(t_cls) == 2
            assert di.target_dest.tolist() == [streams.BOX, streams.TRAY] and di.target_arm.tolist() == [0, 1]
        elif skill == "bin_to_box":
            assert (np.abs(objs[0][4] - bin_c) <= np.asarray(sd.BIN_JITTER) + 1e-6).all()
            assert (np.asarray(sd.BIN_JITTER) < bin_h).all()
        elif skill == "pick_side":
            side = int(di.side)
            twin = 1 - targets[0]
            assert objs[twin][2] == objs[targets[0]][2] and di.distractor[twin]   # a same-class twin
            assert objs[targets[0]][3] == 0 and objs[twin][3] == 1                # only the named one is claimed
            assert (tx < -0.1) if side == 0 else (tx > 0.1)
            assert int(di.target_arm[0]) == side
            assert int(di.target_dest[0]) in (streams.BIN, (streams.BOX, streams.TRAY)[side])
        if skill != "pick_side":
            assert all(o[3] == 0 for o in objs)


def test_every_skill_and_side_occurs_and_classes_vary(demos):
    d, _ = demos
    sides = {int(s) for s, k in zip(d.side, d.skill) if k == sd.PICK_SIDE}
    assert sides == {0, 1}
    dests = {int(x) for x, k in zip(d.target_dest[:, 0], d.skill) if k == sd.PICK_SIDE}
    assert streams.BIN in dests and len(dests) >= 2
    assert len(set(d.program.ev_class[d.program.ev_valid].tolist())) >= 12   # ~15 classes over the set


# ------------------------------------------------------------------ sentences

def test_sentences_name_the_target_and_held_out_paraphrases_differ(demos):
    d, _ = demos
    tpl = sd.templates()
    for skill in sd.SKILLS:
        assert not set(tpl[skill]["train"]) & set(tpl[skill]["heldout"])
    for i in range(len(SKILLS)):
        di = _row(d, i)
        name = objects.CLASS_NAMES[int(di.program.in_what[0])].replace("_", " ")
        dest = language.RECEPTACLES[int(di.target_dest[0])]
        for split in language.SPLITS:
            text = sd.render(di, split)
            assert name in text and dest in text, text
            if int(di.skill) == sd.PICK_SIDE:
                assert sd.SIDES[int(di.side)] in text
            if int(di.skill) == sd.BOTH_ARMS:
                assert objects.CLASS_NAMES[int(di.program.in_what[1])].replace("_", " ") in text and "tray" in text
        (ins,) = sd.instructions(di, "train")
        assert ins["slot"] == 0 and ins["tick"] == 0 and ins["kind"] == "foreground"


def test_template_and_composer_errors_name_the_field(tmp_path, comp, scene):
    good = json.loads(json.dumps(sd.templates()))
    bad = {k: v for k, v in good.items() if k != "pick_side"}
    (tmp_path / "a.json").write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match="pick_side"):
        sd.templates(str(tmp_path / "a.json"))
    bad = {**good, "stow_bin": {"train": ["put the {colour} thing away"], "heldout": ["x"]}}
    (tmp_path / "b.json").write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match=r"stow_bin\.train.*colour"):
        sd.templates(str(tmp_path / "b.json"))
    with pytest.raises(ConfigError, match="not found"):
        sd.templates(str(tmp_path / "missing.json"))
    with pytest.raises(ConfigError, match="split"):
        sd.render(jax.tree.map(lambda x: x[0], sd.compose_batch(jax.random.key(0), [0], comp)), "test")
    four = sd.SkillComposer.for_scene(build_scene(SimConfig(num_slots=4)))
    with pytest.raises(ConfigError, match="sim.num_slots"):
        four.check()
    import dataclasses
    with pytest.raises(ConfigError, match="stream.skill_ticks"):
        dataclasses.replace(comp, length=100).check()
    with pytest.raises(ConfigError, match="distractor_pairs"):
        dataclasses.replace(comp, distractor_pairs=3).check()
    no_cups = tuple(i for i, c in enumerate(objects.CLASSES) if c.kind != "hull")
    with pytest.raises(ConfigError, match="sim.object_classes"):
        dataclasses.replace(comp, allowed_classes=no_cups).check()


# ------------------------------------------------------------------ the oracle's reading (no physics)

@pytest.fixture(scope="session")
def first_decisions(scene, demos):
    """Per demo: the oracle's task table after ticks 0 and 1 and the arms' tasks, on the staged world."""
    d, _ = demos
    cfg = oracle.OracleConfig()
    rest_h = jnp.asarray(objects.class_table()["rest_half_height"])
    bin_idx = streams.BIN

    def world(p, t, in_bin):
        shown = p.ev_valid & (p.ev_tick <= t)
        uid = jnp.full((S,), -1, jnp.int32).at[p.ev_slot].max(jnp.where(shown, p.ev_obj, -1))
        pos = jnp.asarray(scene.park_pos, jnp.float32)
        xyz = jnp.concatenate([p.ev_pos, rest_h[p.ev_class][:, None]], -1)
        pos = pos.at[jnp.where(shown, p.ev_slot, S)].set(xyz, mode="drop")
        contain = jnp.full((S,), -1, jnp.int32).at[jnp.where(shown & in_bin, p.ev_slot, S)].set(bin_idx, mode="drop")
        return uid, pos, contain

    def one(demo):
        p = demo.program
        in_bin = (demo.skill == sd.BIN_TO_BOX) & (p.ev_obj == demo.target_obj[0])
        os = oracle.init(scene)
        for t in range(2):
            uid, pos, contain = world(p, t, in_bin)
            os = oracle._open_tasks(os, p, t, uid)
            geom = oracle._task_geometry(scene, os, uid, pos, contain)
            os, _ = oracle._dispatch(cfg, scene, os, t, geom)
        return os.task_valid, os.task_uid, os.task_dest, os.task_kind, os.arm_task

    return jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(jax.tree.map(jnp.asarray, d)))


def test_the_oracle_claims_only_the_named_objects_and_picks_the_expected_arm(demos, first_decisions):
    d, _ = demos
    valid, uid, dest, kind, arm_task = first_decisions
    for i in range(len(SKILLS)):
        di = _row(d, i)
        want = {int(u): int(r) for u, r in zip(di.target_obj, di.target_dest) if u >= 0}
        rows = np.flatnonzero(valid[i])
        assert {int(uid[i, r]): int(dest[i, r]) for r in rows} == want, sd.SKILLS[int(di.skill)]
        assert (kind[i, rows] == streams.FG).all()
        for u, a in zip(di.target_obj, di.target_arm):
            if u >= 0:   # every target's arm starts on it at tick 0 (both at once in both_arms)
                assert arm_task[i, a] >= 0 and uid[i, arm_task[i, a]] == u, (sd.SKILLS[int(di.skill)], arm_task[i])
        if int(di.skill) != sd.BOTH_ARMS:
            assert (arm_task[i] >= 0).sum() == 1


# ------------------------------------------------------------------ shards (fake rollouts)

def _fake_rollout(seed: int, T: int = 30, H: int = 8, W: int = 8):
    """A TickRecord [T] with arbitrary values (no physics) and an initial oracle state."""
    ev = np.zeros((T, 2), bool)
    ev[20, 0] = True
    return random_tick_record(seed, T, S, H, W, ev, trigger_p=0.0, collision_p=0.0, event_uid=0, event_class=10)


@pytest.fixture(scope="session")
def shard_dir(tmp_path_factory, comp):
    """One demo of each skill plus two staged streams, all with fake rollouts, indexed."""
    d = tmp_path_factory.mktemp("skills")
    cfg = config.to_dict(config.preset("tiny"))
    demos = jax.tree.map(np.asarray, build.demos_for(list(range(6)), 0, comp))
    for i in range(6):
        rec, os = _fake_rollout(i)
        r = build.to_skill_record(i, 0, _row(demos, i), rec, os, cfg)
        mcap_io.write_stream(ds.shard_path(d, build.skill_id(i)), r)
    sc = streams.Composer(slot_kind=comp.slot_kind, length=30, skill_ticks=6)
    for i in range(2):
        prog = jax.tree.map(np.asarray, streams.compose(build.stream_key(0, i), build.stream_family(i), sc))
        rec, os = _fake_rollout(10 + i)
        mcap_io.write_stream(ds.shard_path(d, build.stream_id(i)), build.to_record(i, 0, prog, rec, os, cfg))
    ds.build_index(d)
    return d, demos


def test_skill_shards_index_validate_and_say_what_they_are(shard_dir):
    d, demos = shard_dir
    assert ds.validate(d).ok
    index = ds.load_index(d)
    fams = {e["id"]: e["family"] for e in index["streams"]}
    kinds = {e["id"]: e["kind"] for e in index["streams"]}
    for i, name in enumerate(sd.SKILLS):
        assert fams[build.skill_id(i)] == build.SKILL_PREFIX + name and kinds[build.skill_id(i)] == "skill"
        back = mcap_io.read_stream(ds.shard_path(d, build.skill_id(i)))
        assert back.meta["kind"] == "skill" and back.meta["skill"] == name
        assert set(back.labels) == set(build.LABELS)
        assert back.meta["program"]["family"] == sd.FAMILY_BASE + i
        assert back.meta["targets"]["obj"] == demos.target_obj[i].tolist()
        assert set(back.meta["outcome"]) >= {"success", "placed", "by_arm", "untouched"}
        (ins,) = back.instructions
        assert ins["text"] == sd.render(_row(demos, i), "train") and ins["skill"] == name
    assert fams[build.stream_id(0)] == "A" and kinds[build.stream_id(0)] == "stream"
    summary = build.skill_summary(d)
    assert list(summary) == list(sd.SKILLS) and all(r["demos"] == 1 and r["ticks"] == 30 for r in summary.values())


def test_inspect_shows_skill_counts(shard_dir, capsys):
    from arms_jax import cli
    d, _ = shard_dir
    assert cli.main(["data", "inspect", str(d)]) == 0
    out = capsys.readouterr().out
    assert "| skill:pick_side | 1 |" in out                      # the family table
    for name in sd.SKILLS:                                     # the skill table
        assert any(line.startswith(f"| {name} | 1 |") for line in out.splitlines()), name
    assert "| all | 6 |" in out
    assert cli.main(["data", "inspect", str(d), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info["skills"]) == set(sd.SKILLS) and info["totals"]["streams"] == 8


def test_loader_and_lerobot_read_skill_demos_unchanged(shard_dir, tmp_path):
    d, _ = shard_dir
    loader = Loader(d, DataConfig(horizon=4, max_instructions=streams.MAX_INSTR, history=4), batch_size=16,
                    split=None, seed=0)
    texts = {e["id"]: mcap_io.read_stream(d / e["file"]).instructions for e in loader.entries}
    seen_skill = False
    for _, b in zip(range(4), loader):
        for j in range(16):
            sid = loader.stream_ids[b["stream"][j]]
            if not sid.startswith("k"):
                continue
            seen_skill = True
            assert b["instr_valid"][j].tolist() == [True] + [False] * (streams.MAX_INSTR - 1)
            assert b["instr_kind"][j, 0] == 0 and not b["instr_q_active"][j].any()
            ids, _ = loader.encode(texts[sid][0]["text"], loader.cfg.instr_len)
            np.testing.assert_array_equal(b["instr_ids"][j, 0], ids)
    assert seen_skill
    from train.lerobot import export_lerobot
    info = export_lerobot(d, tmp_path / "lr")
    assert info["total_episodes"] == 8
    tasks = (tmp_path / "lr" / "meta" / "tasks.parquet")
    assert tasks.exists()


def test_build_argument_errors(tmp_path):
    cfg = config.preset("tiny")
    with pytest.raises(ConfigError, match="--streams / --skills"):
        build.build(tmp_path, cfg, progress=False)
    with pytest.raises(ConfigError, match="--skills"):
        build.build(tmp_path, cfg, skills_n=-1, progress=False)


# ------------------------------------------------------------------ real rollouts (slow)

@pytest.fixture(scope="session")
def rolled(tmp_path_factory):
    """The six skills (demos 0-5) acted by the oracle with the head camera, plus demo 0 again in the
    same batch, written as `arms data build --skills 6` writes them."""
    cfg = config.override(config.preset("tiny"), {
        "sim.num_slots": "8", "sim.camera_width": "16", "sim.camera_height": "16", "sim.contact_horizon": "2"})
    b = build.Builder(cfg, batch=7)
    demos, recs, os = b.rollout_skills([0, 1, 2, 3, 4, 5, 0], seed=0)
    out = tmp_path_factory.mktemp("skills_real")
    run_config = config.to_dict(cfg)
    config.save(cfg, out / "config.json")
    for i in range(6):
        r = build.to_skill_record(i, 0, _row(demos, i), _row(recs, i), _row(os, i), run_config)
        mcap_io.write_stream(ds.shard_path(out, build.skill_id(i)), r)
    ds.build_index(out)
    return cfg, out, demos, recs


@pytest.mark.slow
def test_every_skill_completes_its_task_in_simulation(rolled):
    _, out, demos, recs = rolled
    for i in range(6):
        o = sd.outcome(_row(demos, i), _row(recs, i))
        assert o["success"], o
        di, ri = _row(demos, i), _row(recs, i)
        for u, dest in zip(di.target_obj, di.target_dest):  # read the facts directly too
            if u >= 0:
                (s,) = np.flatnonzero(ri.slot_obj[-1] == u)
                assert ri.containment[-1, s] == dest
        assert mcap_io.read_stream(ds.shard_path(out, build.skill_id(i))).meta["outcome"]["success"]


@pytest.mark.slow
def test_real_demo_labels_are_consistent(rolled):
    _, out, demos, recs = rolled
    for i in range(6):
        di, ri = _row(demos, i), _row(recs, i)
        assert not ri.trigger.any() and (ri.recall_target == -1).all()      # no guards, no recalls
        targets = [(int(u), int(dd), int(a)) for u, dd, a in zip(di.target_obj, di.target_dest, di.target_arm)
                   if u >= 0]
        ts, arms = np.nonzero(ri.event_valid)
        assert sorted((int(ri.event_uid[t, a]), int(ri.event_dest[t, a]), int(a)) for t, a in zip(ts, arms)) == \
            sorted(targets)
        for u, dest, arm in targets:
            (s,) = np.flatnonzero(ri.slot_obj[0] == u)
            busy = ri.arm_slot[:, arm] == s
            assert busy.any() and (ri.arm_dest[busy, arm] == dest).all()
            start = int(np.argmax(busy))
            assert ri.arm_mode[start, arm] == 1                              # "begin" where the task starts
            prims = ri.primitive[busy, arm]
            seq = [p for k, p in enumerate(prims) if k == 0 or p != prims[k - 1]]
            assert [p for p in seq if p] == [1, 2, 3, 4, 5, 6, 7], seq       # reach .. retreat, in order
            other = 1 - arm
            if len(targets) == 1:
                assert (ri.arm_slot[:, other] == -1).all() and (ri.primitive[:, other] == 0).all()
        back = mcap_io.read_stream(ds.shard_path(out, build.skill_id(i)))
        assert [(e["tick"], e["arm"]) for e in back.events] == sorted((int(t), int(a)) for t, a in zip(ts, arms))
        assert {e["verb"] for e in back.events} <= set(oracle.VERB_OF_DEST)
    # both_arms: the two arms work at the same time
    both = _row(recs, sd.BOTH_ARMS)
    assert ((both.primitive[:, 0] != 0) & (both.primitive[:, 1] != 0)).sum() > 100


@pytest.mark.slow
def test_real_demos_are_deterministic_and_the_build_resumes(rolled):
    cfg, out, _, recs = rolled
    for name in ("action", "proprio", "slot_obj", "containment", "primitive", "rgb"):
        np.testing.assert_array_equal(np.asarray(getattr(recs, name))[0], np.asarray(getattr(recs, name))[6])
    assert ds.validate(out).ok
    again = build.build(out, cfg, skills_n=6, progress=False)           # everything is there: nothing to do
    assert again["built"] == 0 and again["skipped"] == 6
    loader = Loader(out, DataConfig(horizon=4, max_instructions=streams.MAX_INSTR, history=4), batch_size=4,
                    split=None, seed=0)
    b = next(iter(loader))
    assert b["rgb"].shape[-3:] == (16, 16, 3) and b["instr_valid"][:, 0].all()
    summary = build.skill_summary(out)
    assert all(r["success"] == r["demos"] == 1 for r in summary.values())
