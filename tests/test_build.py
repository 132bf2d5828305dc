"""Dataset build: oracle rollouts -> MCAP shards with every label; resume; loader alignment."""
from __future__ import annotations

import hashlib

import jax
import numpy as np
import pytest

from arms_jax import config
from arms_jax.plumbing.errors import DataError
from sim_mjx import objects, streams
from train import build, dataset as ds, mcap_io
from train.config import DataConfig
from train.data import Loader
from tests.train_fixtures import random_tick_record

T, S, H, W = 30, 8, 16, 16
COMP = streams.Composer(slot_kind=tuple(objects.KINDS[s % 4] for s in range(S)), length=T, skill_ticks=6)


def _fake_rollout(seed: int):
    """A TickRecord [T] with known values (no physics) and the final oracle state."""
    ev_valid = np.zeros((T, 2), bool)
    ev_valid[10, 1] = ev_valid[20, 0] = True
    return random_tick_record(seed, T, S, H, W, ev_valid, trigger_p=0.3, collision_p=0.1, event_uid=3, event_class=5)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ds")
    cfg = config.to_dict(config.preset("tiny"))
    for i in range(4):
        prog = jax.tree.map(np.asarray, streams.compose(build.stream_key(0, i), build.stream_family(i), COMP))
        rec, os = _fake_rollout(i)
        r = build.to_record(i, 0, prog, rec, os, cfg)
        mcap_io.write_stream(ds.shard_path(d, build.stream_id(i)), r)
    ds.build_index(d)
    return d


def test_record_holds_every_label_and_the_program(dataset_dir):
    back = mcap_io.read_stream(ds.shard_path(dataset_dir, build.stream_id(1)))
    assert set(back.labels) == set(build.LABELS)
    rec, _ = _fake_rollout(1)
    for name in build.LABELS:
        np.testing.assert_array_equal(back.labels[name], np.asarray(getattr(rec, name)))
    np.testing.assert_array_equal(back.seg, rec.seg)
    assert [(e["tick"], e["arm"], e["verb"]) for e in back.events] == [(10, 1, "stowed"), (20, 0, "stowed")]
    assert back.events[0]["obj_class"] == objects.CLASS_NAMES[5]
    assert back.meta["family"] == "B" and back.meta["program"]["family"] == 1
    slots = [i["slot"] for i in back.instructions]
    assert slots == sorted(slots) and all(i["text"] for i in back.instructions)


def test_loader_puts_instructions_in_program_slots(dataset_dir):
    loader = Loader(dataset_dir, DataConfig(horizon=4, max_instructions=streams.MAX_INSTR, history=4),
                    batch_size=8, split=None, seed=0)
    b = next(iter(loader))
    assert b["seg"].shape == (8, 1, H, W)
    for j in range(8):
        sid = loader.stream_ids[b["stream"][j]]
        prog = mcap_io.read_stream(ds.shard_path(dataset_dir, sid)).meta["program"]
        spoken = np.asarray(prog["in_valid"]) & (np.asarray(prog["in_tick"]) <= b["tick"][j])
        np.testing.assert_array_equal(b["instr_valid"][j], spoken)  # slot n is instruction n


def test_stream_content_does_not_depend_on_batching():
    a = jax.tree.map(np.asarray, build.programs_for([0, 1, 2, 3], 7, COMP))
    b = jax.tree.map(np.asarray, build.programs_for([2], 7, COMP))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[2], y[0])


@pytest.mark.slow
def test_build_end_to_end_and_resume(tmp_path):
    """Real oracle rollouts (tiny, short streams): shards validate; a rebuild writes nothing new;
    a damaged shard is regenerated identically."""
    cfg = config.override(config.preset("tiny"), {
        "sim.num_slots": "8", "sim.camera_width": "16", "sim.camera_height": "16",
        "stream.ticks": "120", "stream.skill_ticks": "24"})
    out = build.build(tmp_path, cfg, streams_n=2, batch=2, progress=False)
    assert out["built"] == 2 and ds.validate(tmp_path).ok
    again = build.build(tmp_path, cfg, streams_n=2, batch=2, progress=False)
    assert again["built"] == 0 and again["fingerprint"] == out["fingerprint"]
    path = ds.shard_path(tmp_path, build.stream_id(1))
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])
    fixed = build.build(tmp_path, cfg, streams_n=2, batch=2, progress=False)
    assert fixed["built"] == 1
    rec_a = mcap_io.read_stream(path)
    assert rec_a.ticks == 120 and ds.validate(tmp_path).ok
    other = config.override(cfg, {"stream.skill_ticks": "25"})
    with pytest.raises(DataError, match="stream.skill_ticks"):
        build.build(tmp_path, other, streams_n=3, batch=2, progress=False)


def test_family_weights_set_the_families_of_stream_numbers():
    assert [build.stream_family(i) for i in range(12)] == [i % 4 for i in range(12)]   # default: in turn
    assert build.family_cycle((1, 2, 1, 2)) == (0, 1, 2, 3, 1, 3)
    assert build.family_cycle((0, 1, 0, 3)) == (1, 3, 3, 3)
    w = (2, 3, 0, 1)
    counts = np.bincount([build.stream_family(i, w) for i in range(60)], minlength=4)
    np.testing.assert_array_equal(counts, np.asarray(w) * 10)
    progs = jax.tree.map(np.asarray, build.programs_for(list(range(6)), 3, COMP, (1, 2, 1, 2)))
    np.testing.assert_array_equal(progs.family, [0, 1, 2, 3, 1, 3])
    cfg = config.to_dict(config.preset("tiny"))
    rec, os = _fake_rollout(0)
    prog = jax.tree.map(lambda x: x[4], progs)
    assert build.to_record(4, 3, prog, rec, os, cfg).meta["family"] == "B"   # read from the program


def test_family_weights_are_checked_and_part_of_the_live_fingerprint():
    from arms_jax.plumbing.errors import ConfigError
    from train import live
    base = config.preset("tiny")
    for bad in ("1,2,1", "0,0,0,0", "1,-1,1,1", "1,17,1,1"):
        with pytest.raises(ConfigError, match="stream.family_weights"):
            config.override(base, {"stream.family_weights": bad})
    weighted = config.override(base, {"stream.family_weights": "1,2,1,2"})
    assert weighted.stream.family_weights == (1, 2, 1, 2)
    assert live.fingerprint(weighted) != live.fingerprint(base)
    assert live.fingerprint(config.override(base, {"stream.family_weights": "1,1,1,1"})) == live.fingerprint(base)


@pytest.mark.parametrize("processes", [0, 2])
def test_shard_writer_writes_what_write_stream_writes(tmp_path, processes):
    """Shards written in processes are byte-identical to the inline writes, every one reported once;
    a write that cannot happen raises DataError naming the shard."""
    cfg = config.to_dict(config.preset("tiny"))
    recs = []
    for i in range(5):
        prog = jax.tree.map(np.asarray, streams.compose(build.stream_key(0, i), build.stream_family(i), COMP))
        rec, os = _fake_rollout(i)
        recs.append(build.to_record(i, 0, prog, rec, os, cfg))
    want = {}
    for i, r in enumerate(recs):
        want[f"s{i}.mcap"] = mcap_io.write_stream(tmp_path / "ref" / f"s{i}.mcap", r)["sha256"]
    got = {}
    out = tmp_path / "out"
    with build.ShardWriter(processes, max_pending=2, on_written=lambda p, o: got.setdefault(p.name, o["sha256"])) as w:
        for i, r in enumerate(recs):
            w.submit(out / f"s{i}.mcap", r)
            assert len(w._pending) <= 2
            w.poll()
        w.drain()
    assert got == want
    for name, sha in want.items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == sha
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(DataError, match="a_file/s0.mcap: writing the shard failed"):
        with build.ShardWriter(processes) as w:
            w.submit(blocker / "s0.mcap", recs[0])
            w.drain()
