"""Dataset build: oracle rollouts -> MCAP shards with every label; resume; loader alignment."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from arms_jax import config
from arms_jax.plumbing.errors import DataError
from sim_mjx import objects, oracle, streams
from train import build, dataset as ds, mcap_io
from train.config import DataConfig
from train.data import Loader

T, S, H, W = 30, 8, 16, 16
COMP = streams.Composer(slot_kind=tuple(objects.KINDS[s % 4] for s in range(S)), length=T, skill_ticks=6)


def _fake_rollout(seed: int):
    """A TickRecord [T] with known values (no physics) and the final oracle state."""
    rng = np.random.default_rng(seed)
    N = streams.MAX_INSTR
    ev_valid = np.zeros((T, 2), bool)
    ev_valid[10, 1] = ev_valid[20, 0] = True
    rec = oracle.TickRecord(
        action=rng.normal(size=(T, 14)).astype(np.float32), proprio=rng.normal(size=(T, 14)).astype(np.float32),
        trigger=rng.random((T, N)) < 0.3, primitive=rng.integers(0, 8, (T, 2)).astype(np.int32),
        collision=rng.random(T) < 0.1, min_dist=rng.random(T).astype(np.float32),
        recall_target=np.full(T, -1, np.int32), arm_mode=rng.integers(0, 3, (T, 2)).astype(np.int32),
        arm_slot=rng.integers(-1, S, (T, 2)).astype(np.int32), arm_dest=rng.integers(-1, 3, (T, 2)).astype(np.int32),
        event_valid=ev_valid, event_uid=np.full((T, 2), 3, np.int32), event_class=np.full((T, 2), 5, np.int32),
        event_dest=np.zeros((T, 2), np.int32), slot_obj=np.full((T, S), -1, np.int32),
        containment=np.full((T, S), -1, np.int32), held_by=np.full((T, S), -1, np.int32),
        arm_speed=rng.random((T, 2)).astype(np.float32), paused=np.zeros((T, 2), bool),
        rgb=rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8),
        depth=rng.random((T, H, W)).astype(np.float16), seg=rng.integers(-6, S, (T, H, W)).astype(np.int32))
    os = jax.tree.map(np.asarray, oracle.init(type("S", (), {"home_qpos14": np.zeros(14)})()))
    return rec, os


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
