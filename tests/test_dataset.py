"""Dataset folder: index, checksums, fingerprint, 90/10 split by whole stream, validate, inspect."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from arms_jax.plumbing.errors import DataError
from train import dataset as ds
from train.synthetic import synthetic_record

N = 10


@pytest.fixture(scope="module")
def records():
    return [synthetic_record(f"s{i:03d}", seed=i, ticks=30, height=16, width=16) for i in range(N)]


@pytest.fixture()
def dset(tmp_path, records):
    ds.write_dataset(tmp_path, records, seed=0, val_fraction=0.1)
    return tmp_path


def test_split_is_by_whole_stream_deterministic_and_90_10():
    ids = [f"s{i:04d}" for i in range(200)]
    a = ds.assign_splits(ids, seed=1, val_fraction=0.1)
    assert a == ds.assign_splits(list(reversed(ids)), seed=1, val_fraction=0.1)
    assert sum(v == "val" for v in a.values()) == 20
    b = ds.assign_splits(ids, seed=2, val_fraction=0.1)
    assert a != b and sum(v == "val" for v in b.values()) == 20
    assert sum(v == "val" for v in ds.assign_splits(ids[:3], val_fraction=0.1).values()) == 1
    with pytest.raises(DataError, match="val_fraction"):
        ds.assign_splits(ids, val_fraction=1.0)


def test_index_lists_every_stream_with_checksums(dset, records):
    index = ds.load_index(dset)
    assert index["totals"] == {"streams": N, "ticks": 30 * N, "train": N - 1, "val": 1}
    for e, rec in zip(sorted(index["streams"], key=lambda e: e["id"]), records):
        raw = (dset / e["file"]).read_bytes()
        assert e["sha256"] == hashlib.sha256(raw).hexdigest() and e["bytes"] == len(raw)
        assert e["id"] == rec.meta["stream_id"] and e["family"] == rec.meta["family"] and e["ticks"] == 30
        assert e["labels"]["trigger"] == {"dtype": "bool", "shape": [3]}
    tr, va = ds.select(index, "train"), ds.select(index, "val")
    assert not {e["id"] for e in tr} & {e["id"] for e in va} and len(tr) + len(va) == N


def test_fingerprint_tracks_content_and_split(dset, records):
    fp = ds.load_index(dset)["fingerprint"]
    assert ds.build_index(dset, seed=0, write=False)["fingerprint"] == fp  # reproducible
    assert ds.build_index(dset, seed=5, write=False)["fingerprint"] != fp
    other = synthetic_record("s004", seed=99, ticks=30, height=16, width=16)
    ds.write_dataset(dset, [other])
    assert ds.load_index(dset)["fingerprint"] != fp
    index = json.loads((dset / ds.INDEX_NAME).read_text())
    index["streams"][0]["split"] = "val" if index["streams"][0]["split"] == "train" else "train"
    (dset / ds.INDEX_NAME).write_text(json.dumps(index))
    with pytest.raises(DataError, match="fingerprint"):
        ds.load_index(dset)


def test_validate_reports_each_bad_file_with_a_reason(dset):
    assert ds.validate(dset, decode_frames=True).ok
    streams = dset / ds.STREAMS_DIR
    raw = (streams / "s001.mcap").read_bytes()
    (streams / "s001.mcap").write_bytes(raw[:-100])                       # truncated
    flipped = bytearray((streams / "s002.mcap").read_bytes())
    flipped[len(flipped) // 2] ^= 0x01                                    # one flipped bit
    (streams / "s002.mcap").write_bytes(bytes(flipped))
    (streams / "s003.mcap").unlink()                                      # missing
    (streams / "stray.mcap").write_bytes(b"not an mcap file")             # not in the index
    (streams / ".s005.mcap.abc.tmp").write_bytes(b"half")                 # interrupted write
    rep = ds.validate(dset)
    by_file = {p.file.rsplit("/", 1)[-1]: p.reason for p in rep.problems}
    assert set(by_file) == {"s001.mcap", "s002.mcap", "s003.mcap", "stray.mcap"}
    assert "truncated" in by_file["s001.mcap"]
    assert "sha256" in by_file["s002.mcap"]
    assert "missing" in by_file["s003.mcap"]
    assert "not listed" in by_file["stray.mcap"]
    assert any(".s005.mcap.abc.tmp" in n for n in rep.notes) and not rep.ok
    assert "s001.mcap" in rep.format()


def test_validate_catches_damage_that_keeps_size_and_checksum_consistent(dset):
    """An index rebuilt over a damaged file carries the damaged file's checksum: the MCAP
    structure / CRC checks must still catch it."""
    p = dset / ds.STREAMS_DIR / "s006.mcap"
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    p.write_bytes(bytes(raw))
    index = ds.load_index(dset)
    for e in index["streams"]:
        if e["id"] == "s006":
            e["sha256"] = hashlib.sha256(bytes(raw)).hexdigest()
    index["fingerprint"] = ds.fingerprint(index)
    (dset / ds.INDEX_NAME).write_text(json.dumps(index))
    rep = ds.validate(dset)
    assert [p.file.rsplit("/", 1)[-1] for p in rep.problems] == ["s006.mcap"]


def test_inspect_counts_match_the_records(dset, records):
    info = ds.inspect(dset)
    fams = {}
    for r in records:
        f = fams.setdefault(r.meta["family"], {"streams": 0, "ticks": 0, "events": 0, "guard": 0})
        f["streams"] += 1
        f["ticks"] += r.ticks
        f["events"] += len(r.events)
        f["guard"] += sum(i["kind"] == "guard" for i in r.instructions)
    for name, f in fams.items():
        for k, v in f.items():
            assert info["families"][name][k] == v, (name, k)
    trig = np.concatenate([r.labels["trigger"].ravel() for r in records])
    assert info["labels"]["trigger"]["positive_fraction"] == pytest.approx(trig.mean())
    prim = np.concatenate([r.labels["primitive"].ravel() for r in records])
    assert info["labels"]["primitive"]["fractions"]["3"] == pytest.approx((prim == 3).mean())
    md = np.concatenate([r.labels["min_dist"] for r in records]).astype(np.float64)
    assert info["labels"]["min_dist"]["mean"] == pytest.approx(md.mean(), rel=1e-9)
    text = ds.format_inspect(info)
    assert "| family |" in text and "trigger" in text


def test_missing_or_broken_index_is_a_clear_error(tmp_path):
    with pytest.raises(DataError, match="index not found"):
        ds.load_index(tmp_path)
    (tmp_path / ds.INDEX_NAME).write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        ds.load_index(tmp_path)
    rep = ds.validate(tmp_path)
    assert not rep.ok and rep.problems[0].file.endswith(ds.INDEX_NAME)
