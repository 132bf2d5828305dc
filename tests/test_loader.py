"""Loader: fixed shapes, values equal to a direct read of the streams, one epoch covers every
(stream, tick) exactly once, determinism across worker kinds, bad shards skipped or fatal."""
from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from arms_jax.plumbing.errors import DataError
from train import dataset as ds
from train import mcap_io
from train.config import DataConfig
from train.data import KIND_IDS, Loader, StreamCache, Visit, plan_visits, text_encoder
from train.synthetic import synthetic_record

N, T = 6, 40
CFG = DataConfig(horizon=8, frames=2, frame_stride=3, max_instructions=3, instr_len=32, history=4,
                 shuffle_buffer=50, resident_streams=2, workers=0, prefetch=2)


@pytest.fixture(scope="module")
def dset(tmp_path_factory):
    d = tmp_path_factory.mktemp("loader")
    ds.write_dataset(d, [synthetic_record(f"s{i:02d}", seed=i, ticks=T, height=16, width=16) for i in range(N)],
                     val_fraction=0.2)
    return d


@pytest.fixture(scope="module")
def streams(dset):
    """Reference: each stream read directly (frames decoded), by stream id."""
    return {e["id"]: mcap_io.read_stream(dset / e["file"]) for e in ds.load_index(dset)["streams"]}


def _take(loader, n):
    return [next(loader) for _ in range(n)]


def test_batches_have_the_declared_fixed_shapes(dset):
    with Loader(dset, CFG, batch_size=5) as L:
        spec = L.spec()
        for b in _take(L, 3):
            assert set(b) == set(spec)
            for k, v in spec.items():
                if k == "labels":
                    assert set(b["labels"]) == set(v)
                    for n, (shape, dt) in v.items():
                        assert b["labels"][n].shape == shape and b["labels"][n].dtype == dt, n
                    continue
                shape, dt = v
                assert b[k].shape == shape and b[k].dtype == dt, k
    assert spec["rgb"][0] == (5, CFG.frames, 16, 16, 3) and spec["labels"]["trigger"][0] == (5, 3)


def test_every_field_matches_a_direct_read(dset, streams):
    with Loader(dset, CFG, batch_size=7, epochs=1) as L:
        batches = list(L)
        ids = L.stream_ids
        vocab = L.vocab
        enc = text_encoder()
    H, F, S, I, K = CFG.horizon, CFG.frames, CFG.frame_stride, CFG.max_instructions, CFG.history
    for b in batches:
        for i in np.flatnonzero(b["valid"]):
            rec, t = streams[ids[b["stream"][i]]], int(b["tick"][i])
            np.testing.assert_array_equal(b["proprio"][i], rec.proprio[t])
            for n, arr in rec.labels.items():
                np.testing.assert_array_equal(b["labels"][n][i], arr[t])
            for k in range(F):
                ft = t - (F - 1 - k) * S
                assert b["frame_mask"][i, k] == (ft >= 0)
                np.testing.assert_array_equal(b["rgb"][i, k], rec.rgb[max(ft, 0)])
            for h in range(H):
                assert b["action_mask"][i, h] == (t + h < T)
                np.testing.assert_array_equal(b["action"][i, h], rec.action[min(t + h, T - 1)])
            issued = sorted((d for d in rec.instructions if d["tick"] <= t), key=lambda d: d["tick"])
            fg = [d for d in issued if d["kind"] == "foreground"][-1:]
            want = fg + [d for d in issued if d["kind"] != "foreground"][-(I - len(fg)):]
            assert b["instr_valid"][i].sum() == len(want)
            for slot, d in enumerate(want):
                ids_, mask = enc(d["text"], CFG.instr_len)
                np.testing.assert_array_equal(b["instr_ids"][i, slot], ids_)
                np.testing.assert_array_equal(b["instr_mask"][i, slot], mask)
                assert b["instr_kind"][i, slot] == KIND_IDS[d["kind"]]
                assert b["instr_age"][i, slot] == t - d["tick"]
                assert b["instr_guard"][i, slot] == d.get("guard_id", -1)
            past = sorted((e for e in rec.events if e["tick"] <= t), key=lambda e: e["tick"])[-K:] if K else []
            assert b["hist_valid"][i].sum() == len(past)
            for j, e in enumerate(past):
                slot = K - len(past) + j
                assert b["hist_obj_id"][i, slot] == e["obj_id"] and b["hist_arm"][i, slot] == e["arm"]
                assert b["hist_tick"][i, slot] == e["tick"]
                assert b["hist_verb"][i, slot] == vocab["verb"][e["verb"]]
                assert b["hist_obj_class"][i, slot] == vocab["obj_class"][str(e["obj_class"])]


def test_one_epoch_covers_every_train_tick_exactly_once(dset):
    index = ds.load_index(dset)
    train = ds.select(index, "train")
    with Loader(dset, CFG, batch_size=16, epochs=1) as L:
        seen = [(L.stream_ids[s], t) for b in L for s, t, v in zip(b["stream"], b["tick"], b["valid"]) if v]
    want = {(e["id"], t) for e in train for t in range(e["ticks"])}
    assert len(seen) == len(want) and set(seen) == want
    assert {e["id"] for e in ds.select(index, "val")}.isdisjoint({s for s, _ in seen})


def test_visit_plans_partition_each_epoch_and_spread_a_short_run():
    ticks = [int(t) for t in np.random.default_rng(0).integers(30, 90, size=11)]
    cfg = DataConfig(visit_ticks=16, decision_fraction=0.2)
    plans = [plan_visits(ticks, 64, cfg, seed=5, segment=s) for s in range(60)]
    assert plans == [plan_visits(ticks, 64, cfg, seed=5, segment=s) for s in range(60)]   # pure
    assert plans != [plan_visits(ticks, 64, cfg, seed=6, segment=s) for s in range(60)]
    chunks: dict = {}                     # (stream, epoch order) -> chunks read, over all segments
    for plan in plans:
        assert len({(v.stream, v.order_seed) for v in plan}) == len(plan)            # merged per stream
        for v in plan:
            chunks.setdefault((v.stream, v.order_seed, v.of), []).extend(v.chunks)
    for (i, _, of), got in chunks.items():
        assert of == -(-int(ticks[i] / 0.8) // 16) and len(got) == len(set(got))     # no slice read twice
    per_stream = {}
    for (i, _, of), got in chunks.items():
        per_stream.setdefault(i, []).append(len(got) == of)
    assert all(sum(full) >= 2 for full in per_stream.values())   # 60 segments: >= 2 whole epochs each
    # A segment shorter than one stream still reads a slice of many streams.
    short = plan_visits([1000] * 50, 2000, DataConfig(visit_ticks=100), seed=0, segment=0)
    assert len({v.stream for v in short}) >= 15 and sum(len(v.chunks) for v in short) == 20


def test_visits_read_exactly_their_slices(dset):
    train = ds.select(ds.load_index(dset), "train")
    parts = [Visit(1, 99, (0, 2), 3), Visit(3, 7, (1,), 2)]
    with Loader(dset, CFG, batch_size=16, epochs=1, visits=parts) as L:
        seen = [(L.stream_ids[s], t) for b in L for s, t, v in zip(b["stream"], b["tick"], b["valid"]) if v]
    for v in parts:
        order = np.random.default_rng(v.order_seed).permutation(train[v.stream]["ticks"])
        want = np.concatenate([np.array_split(order, v.of)[c] for c in v.chunks])
        assert sorted(t for sid, t in seen if sid == train[v.stream]["id"]) == sorted(want.tolist())
    assert {sid for sid, _ in seen} == {train[1]["id"], train[3]["id"]}
    # Every slice of a stream, over visits, is every tick once.
    whole = [Visit(2, 3, (c,), 4) for c in range(4)]
    with Loader(dset, CFG, batch_size=16, epochs=1, visits=whole) as L:
        ticks = [t for b in L for t, v in zip(b["tick"], b["valid"]) if v]
    assert sorted(ticks) == list(range(train[2]["ticks"]))
    for bad in ([], [Visit(len(train), 0, (0,), 1)], [Visit(0, 0, (2,), 2)]):
        with pytest.raises(DataError, match="visits"):
            Loader(dset, CFG, batch_size=4, visits=bad)


def test_stream_cache_serves_later_visits_and_stays_bounded(dset, monkeypatch):
    from train import data as data_lib
    parts = [Visit(1, 99, (0,), 2), Visit(3, 7, (1,), 2)]

    def batches(cache):
        with Loader(dset, CFG, batch_size=8, epochs=1, visits=parts, cache=cache) as L:
            return [(b["stream"].copy(), b["tick"].copy(), b["rgb"].copy()) for b in L]

    calls = []
    real = data_lib._prepare
    monkeypatch.setattr(data_lib, "_prepare", lambda *a, **k: calls.append(a[2]) or real(*a, **k))
    cache = StreamCache(1 << 30)
    first, again = batches(cache), batches(cache)
    assert sorted(calls) == [1, 3]                       # the second loader read no shard
    for (s0, t0, r0), (s1, t1, r1) in zip(first, again):
        np.testing.assert_array_equal(s0, s1)
        np.testing.assert_array_equal(t0, t1)
        np.testing.assert_array_equal(r0, r1)
    one = data_lib._nbytes(cache.get(1))
    small = StreamCache(int(one * 1.5))                  # room for one stream: the older one leaves
    for i in (1, 3):
        small.put(cache.get(i))
    assert small.get(1) is None and small.get(3) is not None and small.bytes <= small.max_bytes


def _order(dset, cfg, seed, n=6):
    with Loader(dset, cfg, batch_size=8, seed=seed) as L:
        return [(b["stream"].copy(), b["tick"].copy(), b["rgb"].copy()) for b in _take(L, n)]


def test_deterministic_by_seed_whatever_the_workers(dset):
    """Decode threads or processes, shards read in processes: the same batches."""
    ref = _order(dset, CFG, seed=3)
    for cfg in (dataclasses.replace(CFG, workers=2, worker_kind="thread"),
                dataclasses.replace(CFG, workers=1, worker_kind="process"),
                dataclasses.replace(CFG, read_processes=2)):
        got = _order(dset, cfg, seed=3)
        for (s0, t0, r0), (s1, t1, r1) in zip(ref, got):
            np.testing.assert_array_equal(s0, s1)
            np.testing.assert_array_equal(t0, t1)
            np.testing.assert_array_equal(r0, r1)
    other = _order(dset, CFG, seed=4)
    assert not all(np.array_equal(a[1], b[1]) for a, b in zip(ref, other))


def test_shuffle_mixes_streams_within_a_batch(dset):
    with Loader(dset, CFG, batch_size=16, seed=0) as L:
        b = next(L)
    assert len(set(b["stream"].tolist())) >= 2
    assert len(set(b["tick"].tolist())) >= 8


def test_bad_shard_is_skipped_with_a_warning_or_fatal_when_strict(dset, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(dset, d)
    victim = ds.select(ds.load_index(d), "train")[0]
    p = d / victim["file"]
    p.write_bytes(p.read_bytes()[:1000])
    with pytest.warns(RuntimeWarning, match=f"skipping bad shard.*{victim['id']}"):
        with Loader(d, CFG, batch_size=16, epochs=2) as L:
            seen = {L.stream_ids[s] for b in L for s, v in zip(b["stream"], b["valid"]) if v}
    assert L.skipped == 1 and victim["id"] in L.bad_shards and victim["id"] not in seen
    assert len(seen) == len(ds.select(ds.load_index(d), "train")) - 1
    with pytest.raises(DataError, match=victim["id"]):
        with Loader(d, CFG, batch_size=16, epochs=1, strict=True) as L:
            list(L)


def test_val_split_in_order_pads_the_last_batch(dset):
    with Loader(dset, CFG, batch_size=32, split="val", epochs=1, shuffle=False) as L:
        batches = list(L)
    n_val = sum(e["ticks"] for e in ds.select(ds.load_index(dset), "val"))
    assert sum(int(b["valid"].sum()) for b in batches) == n_val
    assert all(b["tick"].shape == (32,) for b in batches)
    ticks = np.concatenate([b["tick"][b["valid"]] for b in batches])
    np.testing.assert_array_equal(ticks[:T], np.arange(T))
