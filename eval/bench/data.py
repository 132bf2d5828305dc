"""Loader throughput: training samples/s from MCAP shards on this host, per worker setup.

Builds a synthetic dataset (or uses --data DIR), then times `train.data.Loader` for
in-caller decoding, thread workers and process workers. The GPU side is left as a
ratio: the loader keeps a train step fed when

    samples/s  >=  batch_size * train_steps_per_s

(`--train-steps-per-s` from `python -m eval.bench train` on the target card fills it in).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

HELP = "loader samples/s (JPEG decode in threads vs processes) and the ratio a GPU train step needs"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=None, help="dataset folder (default: build a synthetic one in a temp dir)")
    p.add_argument("--streams", type=int, default=6, help="synthetic streams to build")
    p.add_argument("--ticks", type=int, default=500, help="ticks per synthetic stream")
    p.add_argument("--size", type=int, default=224, help="synthetic frame height = width")
    p.add_argument("--batch-size", type=int, default=64, help="samples per batch (the `small` train preset: 64)")
    p.add_argument("--frames", type=int, default=1, help="frames per sample")
    p.add_argument("--seconds", type=float, default=6.0, help="timed seconds per setup")
    p.add_argument("--setups", default="0,thread:1,thread:2,process:2",
                   help="comma list: 0 (decode in the caller), thread:N, process:N")
    p.add_argument("--visit-ticks", type=int, default=0,
                   help="read streams in visits of this many samples, as a training run does "
                        "(train.data.plan_visits; no stream cache, so every visit reads its shard: the "
                        "case of a dataset larger than data.stream_cache_mb); 0: whole streams in turn")
    p.add_argument("--read-processes", default="0",
                   help="comma list of data.read_processes values to time (0: shards read on one thread)")
    p.add_argument("--train-steps-per-s", type=float, default=None,
                   help="measured train steps/s of the target GPU (fills in the ratio)")
    p.add_argument("--out", default="bench_out", help="where data.md / data.jsonl go")


def _setups(text: str) -> list[tuple[str, int]]:
    out = []
    for item in text.split(","):
        item = item.strip()
        if item == "0":
            out.append(("thread", 0))
        else:
            kind, n = item.split(":")
            if kind not in ("thread", "process"):
                raise SystemExit(f"--setups: expected 0, thread:N or process:N, got {item!r}")
            out.append((kind, int(n)))
    return out


def _time_loader(data_dir: Path, cfg, batch_size: int, seconds: float, visits=None) -> dict:
    from train.data import Loader
    with Loader(data_dir, cfg, batch_size=batch_size, seed=0, visits=visits) as loader:
        for _ in range(2):  # warm-up: worker start, first shards read
            next(loader)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            next(loader)
            n += 1
        dt = time.perf_counter() - t0
    return {"batches": n, "seconds": dt, "samples_per_s": n * batch_size / dt}


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from eval.bench.common import write_results
    from train import dataset as ds
    from train import mcap_io
    from train.config import DataConfig
    from train.synthetic import synthetic_record

    tmp = None
    if args.data:
        data_dir = Path(args.data)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="arms-bench-data-")
        data_dir = Path(tmp.name)
        t0 = time.perf_counter()
        ds.write_dataset(data_dir, (synthetic_record(f"b{i:03d}", seed=i, ticks=args.ticks, height=args.size,
                                                     width=args.size) for i in range(args.streams)),
                         val_fraction=0.0)
        print(f"built {args.streams} synthetic streams x {args.ticks} ticks at {args.size}px "
              f"in {time.perf_counter() - t0:.1f} s")
    index = ds.load_index(data_dir)
    first = data_dir / ds.select(index, "train")[0]["file"]
    t0 = time.perf_counter()
    shard = mcap_io.read_shard(first)
    read_s = time.perf_counter() - t0
    sample = shard.jpeg[: min(200, len(shard.jpeg))]
    t0 = time.perf_counter()
    for b in sample:
        mcap_io.decode_jpeg(b)
    decode_us = (time.perf_counter() - t0) / len(sample) * 1e6
    H, W = shard.header["height"], shard.header["width"]
    header = (f"Dataset: {len(index['streams'])} streams, {index['totals']['ticks']} ticks, frames {H}x{W}; "
              f"reading one {shard.ticks}-tick shard: {read_s * 1e3:.0f} ms; JPEG decode: {decode_us:.0f} us/frame "
              f"({np.mean([len(b) for b in sample]) / 1e3:.1f} kB); batch {args.batch_size}, "
              f"{args.frames} frame(s)/sample; os.cpu_count() = {os.cpu_count()}.\n")
    rows = []
    base = DataConfig(frames=args.frames, shuffle_buffer=4096, resident_streams=4, prefetch=4)
    visits = None
    if args.visit_ticks > 0:
        from train.data import plan_visits
        base = dataclasses.replace(base, visit_ticks=args.visit_ticks)
        ticks = [e["ticks"] for e in ds.select(index, "train")]
        # Segments as in a run whose checkpoint interval covers a small part of an epoch (half as
        # many samples as one slice per stream), so a visit is about one slice; as many segments as
        # any timed run needs (the loader stops when the plan ends, not the clock).
        seg = max(args.visit_ticks, args.visit_ticks * len(ticks) // 2)
        planned = 20 * sum(ticks)                                       # samples: 20 epochs
        visits = [v for k in range(max(1, planned // seg))
                  for v in plan_visits(ticks, seg, base, seed=0, segment=k)]
        header += (f"Visits: {seg}-sample segments of {args.visit_ticks}-sample slices over {len(ticks)} "
                   f"streams ({len(visits) / (planned / args.visit_ticks):.2f} visits per slice), "
                   "no stream cache (every visit reads and parses its shard).\n")
    for kind, n in _setups(args.setups):
        for rp in [int(x) for x in args.read_processes.split(",")]:
            cfg = dataclasses.replace(base, workers=n, worker_kind=kind, read_processes=rp)
            r = _time_loader(data_dir, cfg, args.batch_size, args.seconds, visits)
            row = {"workers": f"{kind}:{n}" if n else "0 (caller)", "read_processes": rp,
                   "visit_ticks": args.visit_ticks, "samples_per_s": r["samples_per_s"],
                   "batches": r["batches"], "seconds": r["seconds"],
                   "max_train_steps_per_s_fed": r["samples_per_s"] / args.batch_size}
            if args.train_steps_per_s:
                row["ratio_loader_over_gpu"] = r["samples_per_s"] / (args.batch_size * args.train_steps_per_s)
            rows.append(row)
            print(row)
    header += ("\nRatio = samples_per_s / (batch_size * train_steps_per_s); >= 1 keeps the step fed. "
               "`max_train_steps_per_s_fed` is the train-step rate at which the ratio is 1.\n")
    write_results(args.out, "data", rows, header=header)
    if tmp is not None:
        tmp.cleanup()
    return 0
