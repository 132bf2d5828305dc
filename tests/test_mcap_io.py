"""Stream files: exact round trip, readable by an independent MCAP reader path, schema-valid
JSON messages, Foxglove schema names, atomic writes and clear errors on bad input."""
from __future__ import annotations

import base64
import json
import os

import numpy as np
import pytest
from mcap.reader import NonSeekingReader

from arms_jax.plumbing.errors import DataError
from train import mcap_io
from train.synthetic import synthetic_record


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    rec = synthetic_record("s000", seed=3, ticks=50, height=32, width=32, depth=True, seg=True)
    path = tmp_path_factory.mktemp("mcap") / "s000.mcap"
    info = mcap_io.write_stream(path, rec, jpeg_quality=95)
    return rec, path, info


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


def test_round_trip_is_exact_except_jpeg(written):
    rec, path, _ = written
    back = mcap_io.read_stream(path)
    np.testing.assert_array_equal(back.proprio, rec.proprio)
    np.testing.assert_array_equal(back.action, rec.action)
    np.testing.assert_array_equal(back.depth, rec.depth)
    np.testing.assert_array_equal(back.seg, rec.seg)  # segmentation is lossless (PNG)
    assert set(back.labels) == set(rec.labels)
    for name, arr in rec.labels.items():
        assert back.labels[name].dtype == arr.dtype
        np.testing.assert_array_equal(back.labels[name], arr)
    key = lambda d: (d["tick"], json.dumps(d, sort_keys=True))  # noqa: E731
    assert sorted(back.instructions, key=key) == sorted(rec.instructions, key=key)
    assert sorted(back.events, key=key) == sorted(rec.events, key=key)
    assert back.meta == rec.meta
    assert back.rgb.shape == rec.rgb.shape and back.rgb.dtype == np.uint8
    assert _psnr(back.rgb, rec.rgb) > 30.0


def test_independent_reader_sees_foxglove_schemas_valid_json_and_times(written):
    jsonschema = pytest.importorskip("jsonschema")
    rec, path, info = written
    with open(path, "rb") as f:
        raw = f.read()
    assert raw[:8] == b"\x89MCAP0\r\n"
    import hashlib
    assert hashlib.sha256(raw).hexdigest() == info["sha256"] and len(raw) == info["bytes"]
    counts: dict[str, int] = {}
    schema_of: dict[str, str] = {}
    with open(path, "rb") as f:
        # The streaming reader parses every record front to back (different path from the seeking one).
        for schema, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            schema_of[channel.topic] = schema.name
            msg = json.loads(message.data)
            jsonschema.validate(msg, json.loads(schema.data))
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if "tick" in msg:
                assert message.log_time == round(msg["tick"] * 0.02 * 1e9)
            if channel.topic == mcap_io.TOPIC_RGB:
                jpg = base64.b64decode(msg["data"])
                assert jpg[:2] == b"\xff\xd8" and jpg[-2:] == b"\xff\xd9" and msg["format"] == "jpeg"
            if channel.topic == mcap_io.TOPIC_JOINTS:
                assert [j["name"] for j in msg["joints"]] == list(mcap_io.ALOHA_JOINTS)
    assert schema_of["/camera/head/compressed"] == "foxglove.CompressedImage"
    assert schema_of["/camera/head/depth"] == "foxglove.RawImage"
    assert schema_of["/camera/head/segmentation"] == "foxglove.CompressedImage"
    assert schema_of["/joint_states"] == "foxglove.JointStates"
    T = rec.ticks
    for topic in ["/camera/head/compressed", "/joint_states", "/action", *("/labels/" + n for n in rec.labels)]:
        assert counts[topic] == T, topic
    assert counts["/instructions"] == len(rec.instructions) and counts["/events"] == len(rec.events)
    md = mcap_io.read_metadata(path)
    assert json.loads(md["arms.config"]["json"]) == rec.meta["config"]
    assert md["arms.stream"]["seed"] == str(rec.meta["seed"])
    assert md["arms.stream"]["code_version"] == rec.meta["code_version"]
    assert md["arms.stream"]["ticks"] == str(T)


def test_record_validation_names_the_field():
    rec = synthetic_record("x", ticks=10)
    rec.proprio = rec.proprio.astype(np.float64)
    with pytest.raises(DataError, match=r"stream\.proprio: expected dtype float32"):
        mcap_io.encode_stream(rec)
    rec = synthetic_record("x", ticks=10)
    rec.instructions.append({"tick": 3, "kind": "shout", "text": "hi"})
    with pytest.raises(DataError, match=r"instructions\[\d+\]\.kind"):
        mcap_io.encode_stream(rec)
    rec = synthetic_record("x", ticks=10)
    rec.labels["trigger"] = rec.labels["trigger"][:5]
    with pytest.raises(DataError, match=r"labels\['trigger'\]: expected leading axis of 10"):
        mcap_io.encode_stream(rec)
    rec = synthetic_record("x", ticks=10)
    del rec.meta["code_version"]
    with pytest.raises(DataError, match="missing code_version"):
        mcap_io.encode_stream(rec)


def test_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "s.mcap"
    bad = synthetic_record("s", ticks=10)
    bad.action = bad.action[:, :3]
    with pytest.raises(DataError):
        mcap_io.write_stream(path, bad)
    assert list(tmp_path.iterdir()) == []
    good = synthetic_record("s", ticks=10)
    info = mcap_io.write_stream(path, good)

    def killed(*a, **k):  # the process dies between writing the temp file and renaming it
        raise KeyboardInterrupt
    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        mcap_io.write_stream(path, synthetic_record("s", seed=9, ticks=10))
    monkeypatch.undo()
    assert mcap_io.file_sha256(path) == info["sha256"]
    assert [p.name for p in tmp_path.iterdir()] == ["s.mcap"]


def test_truncated_and_flipped_files_raise_data_error_naming_the_file(written, tmp_path):
    _, path, _ = written
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) * 2 // 3])
    with pytest.raises(DataError, match="cut.mcap"):
        mcap_io.read_shard(cut)
    flipped = bytearray(raw)
    flipped[len(raw) // 3] ^= 0xFF  # inside a compressed chunk
    flip = tmp_path / "flip.mcap"
    flip.write_bytes(bytes(flipped))
    with pytest.raises(DataError, match="flip.mcap"):
        mcap_io.read_shard(flip)
    with pytest.raises(DataError, match="not found"):
        mcap_io.read_shard(tmp_path / "nope.mcap")
