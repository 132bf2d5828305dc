"""Rollout-log I/O: bytes per episode and seconds to write / read a row's logs, per log format.

The table2 suite keeps every episode's `RolloutLog` (eval/rollout_log.py) in logs/<row>.jsonl,
appends each batch as it ends, and on `--resume` reads every row's file back and rewrites it in
plan order, so a 10-row suite at 150 episodes per family moves 6000 logs through this code at
every stage. Times `write_jsonl` and `read_jsonl` of `--episodes` logs in each format of
`rollout_log.FORMATS` side by side; `speedup` is the first format's time over the row's.

The logs are the episodes of `--logs FILE` (a logs/<row>.jsonl of an `arms eval` run), else
synthetic ones shaped like the suite's (`--ticks`, `--slots`): float arm distance and speeds as
noisy random walks, primitives and grasps as piecewise-constant runs, so the floats do not
compress better than a simulator's.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

HELP = "rollout-log bytes per episode and write / read seconds, per log format"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=600, help="logs written and read per format (a row at 150 per family)")
    p.add_argument("--ticks", type=int, default=1300, help="synthetic logs: ticks per episode")
    p.add_argument("--slots", type=int, default=8, help="synthetic logs: pool slots")
    p.add_argument("--logs", default="", help="time these logs (a logs/<row>.jsonl) instead of synthetic ones")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats (the best is kept)")
    p.add_argument("--out", default="runs/bench", help="directory for logs.md / logs.jsonl")


def synthetic_log(seed: int, ticks: int, slots: int):
    """One plausible episode: objects 1..slots in their slots, a few served into receptacles."""
    import numpy as np

    from eval import rollout_log as rl
    rng = np.random.default_rng(seed)
    T, S = ticks, slots
    dist = np.clip(0.35 + np.cumsum(rng.normal(0, 0.004, T)), 0.02, 1.0).astype(np.float32)
    speed = np.abs(np.cumsum(rng.normal(0, 0.01, (T, 2)), axis=0)).astype(np.float32)
    prim = np.repeat(rng.integers(0, len(rl.PRIMITIVES), (T // 40 + 1, 2)), 40, axis=0)[:T].astype(np.int8)
    slot_obj = np.tile(np.arange(1, S + 1, dtype=np.int32), (T, 1))
    held = np.full((T, S), -1, np.int8)
    cont = np.full((T, S), -1, np.int8)
    for k, s in enumerate(rng.choice(S, size=min(3, S), replace=False)):
        a = 100 + 350 * k + int(rng.integers(0, 50))
        b = a + 80
        held[a:b + 1, s] = k % 2
        cont[b + 2:, s] = int(rng.integers(0, len(rl.RECEPTACLES)))
    spec = rl.EpisodeSpec("A", seed, tuple(rl.ObjectInfo(i, "cup") for i in range(1, S + 1)))
    return rl.from_arrays(spec, arm_distance=dist, arm_speed=speed, primitive=prim, slot_obj=slot_obj,
                          containment=cont, held_by=held)


def run(args: argparse.Namespace) -> int:
    from arms_jax.plumbing.errors import ConfigError
    from eval import rollout_log as rl
    from eval.bench.common import add_speedups, write_results
    if args.episodes < 1 or args.ticks < 1 or args.slots < 1 or args.repeats < 1:
        raise ConfigError("--episodes, --ticks, --slots, --repeats: expected integers >= 1, got "
                          f"{args.episodes}, {args.ticks}, {args.slots}, {args.repeats}")
    if args.logs:
        if not Path(args.logs).is_file():
            raise ConfigError(f"--logs: expected a logs/<row>.jsonl file, got {args.logs!r} (no such file)")
        source = rl.read_jsonl(args.logs)
        if not source:
            raise ConfigError(f"--logs: {args.logs} holds no logs")
        logs = [source[i % len(source)] for i in range(args.episodes)]
        what = f"{len(source)} logs of {args.logs}, cycled to {args.episodes}"
    else:
        logs = [synthetic_log(i, args.ticks, args.slots) for i in range(args.episodes)]
        what = f"{args.episodes} synthetic logs, {args.ticks} ticks, {args.slots} slots"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in rl.FORMATS:
            path = Path(tmp) / "row.jsonl"
            best_w = best_r = float("inf")
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                rl.write_jsonl(path, logs, fmt)
                best_w = min(best_w, time.perf_counter() - t0)
                t0 = time.perf_counter()
                back = rl.read_jsonl(path)
                best_r = min(best_r, time.perf_counter() - t0)
            assert len(back) == len(logs) and all(
                (x.slot_obj == y.slot_obj).all() and (x.arm_distance == y.arm_distance).all()
                for x, y in zip(back, logs)), fmt     # a timing of a lossy round trip would mean nothing
            size = os.path.getsize(path)
            rows.append({"format": fmt, "episodes": len(logs), "MB": size / 1e6,
                         "KB_per_episode": size / 1e3 / len(logs), "write_s": best_w, "read_s": best_r,
                         "write_read_s": best_w + best_r})
    add_speedups(rows, "write_read_s", ("episodes",))
    write_results(args.out, "logs", rows, header=f"{what}; best of {args.repeats}\n")
    return 0
