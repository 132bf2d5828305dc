"""LeRobot v3.0 export: layout, columns, values equal to the source streams, episode offsets,
video frames, stats and tasks."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from train import dataset as ds
from train import mcap_io
from train.lerobot import VIDEO_KEY, export_lerobot
from train.synthetic import synthetic_record

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
N, T = 3, 30


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    recs = [synthetic_record(f"s{i}", seed=i, ticks=T, height=32, width=48) for i in range(N)]
    recs[1].instructions.append({"tick": 20, "kind": "foreground", "text": "now wipe the table"})
    ds.write_dataset(src, recs)
    out = tmp_path_factory.mktemp("lerobot")
    info = export_lerobot(src, out)
    streams = [mcap_io.read_shard(src / e["file"]) for e in ds.select(ds.load_index(src), None)]
    return out, info, streams


def test_info_and_layout(exported):
    out, info, _ = exported
    assert json.loads((out / "meta/info.json").read_text()) == info
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50
    assert info["total_episodes"] == N and info["total_frames"] == N * T
    for k in ("observation.state", "action", VIDEO_KEY, "timestamp", "frame_index", "episode_index", "index",
              "task_index"):
        assert k in info["features"], k
    assert info["features"][VIDEO_KEY]["shape"] == [32, 48, 3]
    for ep in range(N):
        assert (out / info["data_path"].format(chunk_index=0, file_index=ep)).exists()
        assert (out / info["video_path"].format(video_key=VIDEO_KEY, chunk_index=0, file_index=ep)).exists()
    assert (out / "meta/tasks.parquet").exists() and (out / "meta/episodes/chunk-000/file-000.parquet").exists()


def test_frames_equal_the_source_and_indices_are_contiguous(exported):
    out, _, streams = exported
    tables = [pq.read_table(out / f"data/chunk-000/file-{ep:03d}.parquet") for ep in range(N)]
    assert tables[0].schema.field("observation.state").type == pa.list_(pa.float32(), 14)
    allidx = np.concatenate([t.column("index").to_numpy() for t in tables])
    np.testing.assert_array_equal(allidx, np.arange(N * T))
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    tasks = {r["task_index"]: r["task"] for r in pq.read_table(out / "meta/tasks.parquet").to_pylist()}
    for ep, (t, sh) in enumerate(zip(tables, streams)):
        np.testing.assert_array_equal(np.stack(t.column("observation.state").to_numpy(zero_copy_only=False)),
                                      sh.proprio)
        np.testing.assert_array_equal(np.stack(t.column("action").to_numpy(zero_copy_only=False)), sh.action)
        np.testing.assert_array_equal(t.column("frame_index").to_numpy(), np.arange(T))
        np.testing.assert_allclose(t.column("timestamp").to_numpy(), np.arange(T) / 50.0, atol=1e-6)
        assert set(t.column("episode_index").to_pylist()) == {ep}
        assert eps[ep]["dataset_from_index"] == ep * T and eps[ep]["dataset_to_index"] == (ep + 1) * T
        assert eps[ep]["length"] == T and eps[ep]["arms/stream_id"] == sh.header["stream_id"]
        frame_tasks = [tasks[i] for i in t.column("task_index").to_pylist()]
        assert frame_tasks[0] == "clear the cups into the box"
    second = [tasks[i] for i in tables[1].column("task_index").to_pylist()]
    assert second[19] == "clear the cups into the box" and second[20] == "now wipe the table"


def test_video_has_every_frame_close_to_the_source(exported):
    out, _, streams = exported
    cap = cv2.VideoCapture(str(out / f"videos/{VIDEO_KEY}/chunk-000/file-001.mp4"))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    assert len(frames) == T
    src = np.stack([mcap_io.decode_jpeg(b) for b in streams[1].jpeg]).astype(np.float64)
    mse = np.mean((np.stack(frames).astype(np.float64) - src) ** 2)
    assert 10 * np.log10(255 ** 2 / mse) > 22.0


def test_stats_match_numpy(exported):
    out, _, streams = exported
    st = json.loads((out / "meta/stats.json").read_text())
    state = np.concatenate([s.proprio for s in streams]).astype(np.float64)
    np.testing.assert_allclose(st["observation.state"]["mean"], state.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(st["observation.state"]["std"], state.std(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(st["observation.state"]["q01"], np.quantile(state, 0.01, axis=0), rtol=1e-9)
    assert st["observation.state"]["count"] == [N * T]
    img = np.asarray(st[VIDEO_KEY]["mean"])
    assert img.shape == (3, 1, 1) and np.all((img > 0) & (img < 1))
