"""Export an ARMS dataset folder to the LeRobot v3.0 layout (parquet + mp4).

One stream becomes one episode::

    OUT/meta/info.json                                  features, fps, counts, path templates
    OUT/meta/stats.json                                 min/max/mean/std/count/q01/q99 per feature
    OUT/meta/tasks.parquet                              task text (index) -> task_index
    OUT/meta/episodes/chunk-000/file-000.parquet        per-episode rows (length, offsets, files)
    OUT/data/chunk-CCC/file-FFF.parquet                 one file per episode (file = episode % 1000)
    OUT/videos/observation.images.head/chunk-CCC/file-FFF.mp4

Frame columns: `observation.state` f32[14], `action` f32[14], `timestamp` f32,
`frame_index`, `episode_index`, `index`, `task_index` (int64). A frame's task is the
latest foreground instruction issued at or before it (else the first instruction of
the stream, else the stream's family), so a LeRobot policy gets the language it
acts on. Videos are MPEG-4 Part 2 written by OpenCV (`mp4v`), decodable by
ffmpeg / PyAV. Needs `pyarrow`.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np

from arms_jax.plumbing.errors import DataError
from arms_jax.plumbing.progress import bar
from arms_jax.plumbing.rundir import atomic_write_json
from train import dataset as ds
from train import mcap_io

CHUNKS_SIZE = 1000
VIDEO_KEY = "observation.images.head"
FPS = int(round(1 / mcap_io.DT))


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise DataError("export-lerobot: needs the 'pyarrow' package (pip install pyarrow)") from None
    return pa, pq


def _frame_tasks(shard: mcap_io.Shard) -> list[str]:
    """Task text of every tick (see the module docstring)."""
    instr = sorted(shard.instructions, key=lambda d: d["tick"])
    fallback = instr[0]["text"] if instr else f"family {shard.header['family']}"
    out, current, k = [], None, 0
    fg = [d for d in instr if d["kind"] == "foreground"]
    for t in range(shard.ticks):
        while k < len(fg) and fg[k]["tick"] <= t:
            current, k = fg[k]["text"], k + 1
        out.append(current if current is not None else fallback)
    return out


def _write_video(path: Path, frames_jpeg: list[bytes], shape: tuple[int, int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.mp4")  # opencv picks the container from the suffix
    h, w = shape
    vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (w, h))
    if not vw.isOpened():
        raise DataError(f"{path}: OpenCV could not open an mp4v video writer")
    for b in frames_jpeg:
        vw.write(cv2.cvtColor(mcap_io.decode_jpeg(b), cv2.COLOR_RGB2BGR))
    vw.release()
    tmp.replace(path)


class _Stats:
    """Running min/max/sum/sumsq per feature plus a value sample for quantiles."""

    def __init__(self) -> None:
        self.parts: dict[str, list[np.ndarray]] = {}

    def add(self, name: str, x: np.ndarray) -> None:
        self.parts.setdefault(name, []).append(np.asarray(x, np.float64))

    def result(self) -> dict[str, dict[str, list]]:
        out = {}
        for name, parts in self.parts.items():
            x = np.concatenate(parts, 0)
            out[name] = {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
                         "std": x.std(0).tolist(), "count": [int(x.shape[0])],
                         "q01": np.quantile(x, 0.01, axis=0).tolist(), "q99": np.quantile(x, 0.99, axis=0).tolist()}
        return out


def _tasks_table(pa, tasks: dict[str, int]):
    """tasks.parquet with `task` as the (pandas) index and a `task_index` column, as LeRobot reads it."""
    names = sorted(tasks, key=tasks.get)
    table = pa.table({"task_index": pa.array([tasks[n] for n in names], pa.int64()), "task": pa.array(names)})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def export_lerobot(dataset_dir: str | Path, out_dir: str | Path, *, split: Optional[str] = None,
                   robot_type: str = "aloha") -> dict[str, Any]:
    """Write the LeRobot v3.0 layout of `dataset_dir` (all streams, or one split) to `out_dir`.
    Returns the info.json dict. Bad shards raise DataError naming the file (validate first)."""
    pa, pq = _pa()
    src, out = Path(dataset_dir), Path(out_dir)
    index = ds.load_index(src)
    entries = ds.select(index, split)
    if not entries:
        raise DataError(f"{src}: no streams to export (split {split!r})")
    H, W = int(entries[0]["height"]), int(entries[0]["width"])
    tasks: dict[str, int] = {}
    episodes: list[dict[str, Any]] = []
    stats = _Stats()
    total = 0
    vec = pa.list_(pa.float32(), mcap_io.NUM_JOINTS)
    for ep, entry in enumerate(bar(entries, desc="export-lerobot", unit="stream")):
        path = src / entry["file"]
        ds.check_shard(path, entry)
        shard = mcap_io.read_shard(path)
        if (int(shard.header["height"]), int(shard.header["width"])) != (H, W):
            raise DataError(f"{path}: frames are {shard.header['height']}x{shard.header['width']}, "
                            f"expected {H}x{W} like the first stream")
        T = shard.ticks
        frame_tasks = _frame_tasks(shard)
        task_idx = np.array([tasks.setdefault(x, len(tasks)) for x in frame_tasks], np.int64)
        chunk, fidx = ep // CHUNKS_SIZE, ep % CHUNKS_SIZE
        ts = (np.arange(T) / FPS).astype(np.float32)
        table = pa.table({
            "observation.state": pa.array(list(shard.proprio), type=vec),
            "action": pa.array(list(shard.action), type=vec),
            "timestamp": pa.array(ts, pa.float32()),
            "frame_index": pa.array(np.arange(T, dtype=np.int64)),
            "episode_index": pa.array(np.full(T, ep, np.int64)),
            "index": pa.array(np.arange(total, total + T, dtype=np.int64)),
            "task_index": pa.array(task_idx)})
        data_path = out / f"data/chunk-{chunk:03d}/file-{fidx:03d}.parquet"
        data_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, data_path)
        _write_video(out / f"videos/{VIDEO_KEY}/chunk-{chunk:03d}/file-{fidx:03d}.mp4", shard.jpeg, (H, W))
        stats.add("observation.state", shard.proprio)
        stats.add("action", shard.action)
        stats.add("timestamp", ts[:, None])
        for k, v in (("frame_index", np.arange(T)), ("episode_index", np.full(T, ep)),
                     ("index", np.arange(total, total + T)), ("task_index", task_idx)):
            stats.add(k, v[:, None])
        # image stats per channel in [0, 1] from a subsample of frames, shape [3, 1, 1] as LeRobot keeps them
        sub = np.stack([mcap_io.decode_jpeg(shard.jpeg[t]) for t in range(0, T, max(1, T // 20))])
        stats.add(VIDEO_KEY, (sub.reshape(-1, 3) / 255.0))
        episodes.append({
            "episode_index": ep, "tasks": sorted(set(frame_tasks), key=frame_tasks.index), "length": T,
            "data/chunk_index": chunk, "data/file_index": fidx,
            "dataset_from_index": total, "dataset_to_index": total + T,
            f"videos/{VIDEO_KEY}/chunk_index": chunk, f"videos/{VIDEO_KEY}/file_index": fidx,
            f"videos/{VIDEO_KEY}/from_timestamp": 0.0, f"videos/{VIDEO_KEY}/to_timestamp": T / FPS,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            "arms/stream_id": entry["id"], "arms/family": entry["family"], "arms/split": entry["split"]})
        total += T
    (out / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), out / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(_tasks_table(pa, tasks), out / "meta/tasks.parquet")
    st = stats.result()
    img = st[VIDEO_KEY]
    st[VIDEO_KEY] = {k: [[[v]] for v in img[k]] if k != "count" else img[k] for k in img}
    atomic_write_json(out / "meta/stats.json", st)
    joints = list(mcap_io.ALOHA_JOINTS)
    scalar = lambda dt: {"dtype": dt, "shape": [1], "names": None}  # noqa: E731
    info = {
        "codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": len(episodes),
        "total_frames": total, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": FPS,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            VIDEO_KEY: {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
                        "info": {"video.height": H, "video.width": W, "video.codec": "mpeg4",
                                 "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS,
                                 "video.channels": 3, "has_audio": False}},
            "observation.state": {"dtype": "float32", "shape": [14], "names": joints},
            "action": {"dtype": "float32", "shape": [14], "names": joints},
            "timestamp": scalar("float32"), "frame_index": scalar("int64"), "episode_index": scalar("int64"),
            "index": scalar("int64"), "task_index": scalar("int64")},
        "arms": {"source_fingerprint": index["fingerprint"], "split": split or "all"}}
    atomic_write_json(out / "meta/info.json", info)
    return info
