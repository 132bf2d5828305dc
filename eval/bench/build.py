"""`arms data build` throughput: stream-ticks/s of generation, of shard writing, and end to end.

    python -m eval.bench build --preset compact --streams 512 --batch 256 --write-processes 0,8   # one GPU
    python -m eval.bench build --preset tiny --streams 4 --batch 4 --write-processes 0,2 \\
        --set sim.num_slots=8 sim.camera_width=32 sim.camera_height=32 stream.ticks=300 stream.skill_ticks=60

Three parts, each its own rows:
* `generate`: `train.build.Builder.rollout` of one batch of oracle streams with the
  head camera and every label (the second call, so compile is left out);
* `write`: `--streams` shards (that batch's StreamRecords, cycled) through
  `train.build.ShardWriter` (JPEG + MCAP + atomic write) per `--write-processes` value;
* `build`: the whole `arms data build --streams N` into a fresh folder per value,
  compile included (what a user waits for), as `train.build.build` reports it.
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

HELP = "arms data build: stream-ticks/s of oracle generation, shard writing (per write_processes) and end to end"
PARTS = ("generate", "write", "build")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="tiny", help="run preset whose sim / stream / data sections are built")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides, e.g. sim.num_slots=8 stream.ticks=300")
    p.add_argument("--streams", type=int, default=8, help="shards written (`write`) and streams built (`build`)")
    p.add_argument("--batch", type=int, default=4, help="streams generated at once")
    p.add_argument("--write-processes", default="0,2", help="comma list of data.write_processes values")
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma list of {', '.join(PARTS)}")
    p.add_argument("--out", default="bench_out", help="where build.md / build.jsonl go")


def _options(args) -> tuple[list[int], list[str]]:
    from arms_jax.plumbing.errors import ConfigError
    from eval.bench.common import int_list
    procs = int_list(args.write_processes, "--write-processes", least=0)
    parts = [x.strip() for x in args.parts.split(",") if x.strip()]
    bad = [x for x in parts if x not in PARTS]
    if bad or not parts:
        raise ConfigError(f"--parts: expected a comma list of {', '.join(PARTS)}, got {args.parts!r}")
    for name in ("streams", "batch"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name}: expected an int >= 1, got {getattr(args, name)}")
    return procs, parts


def run(args: argparse.Namespace) -> int:
    import jax

    from arms_jax import config
    from arms_jax.plumbing.errors import ConfigError
    from eval.bench.common import write_results
    from train import build

    procs, parts = _options(args)
    bad = [item for item in args.set if "=" not in item]
    if bad:
        raise ConfigError(f"--set: expected KEY=VALUE, got {bad[0]!r}")
    try:   # the arms commands' override parser and checks, keys named as `--set` gave them
        pairs = config.parse_override_args([f"--{item}" for item in args.set])
        cfg = config.override(config.preset(args.preset), pairs)
    except ConfigError as e:
        raise ConfigError(f"--set: {e}") from e
    rows = []
    T = cfg.stream.ticks
    rec_shape = f"{T} ticks, {cfg.sim.camera_height}x{cfg.sim.camera_width} camera, {cfg.sim.num_slots} slots"

    def row(part, wp, streams, seconds, **kw):
        r = {"part": part, "write_processes": wp, "streams": streams, "ticks": streams * T, "seconds": seconds,
             "stream_ticks_per_s": streams * T / seconds, **kw}
        print(r, flush=True)
        rows.append(r)

    if "generate" in parts or "write" in parts:
        B = args.batch
        builder = build.Builder(cfg, batch=B)
        ids = list(range(B))
        builder.rollout(ids, 0)                       # compile
        t0 = time.perf_counter()
        progs, recs, os_ = builder.rollout(ids, 0)    # host numpy, as the build writes them
        if "generate" in parts:
            row("generate", None, B, time.perf_counter() - t0)
        run_config = config.to_dict(cfg)
        records = [build.to_record(i, 0, *(jax.tree.map(lambda x: x[j], t) for t in (progs, recs, os_)), run_config)
                   for j, i in enumerate(ids)]
        if "write" in parts:
            for wp in procs:
                with tempfile.TemporaryDirectory(prefix="arms-bench-write-") as d:
                    with build.ShardWriter(wp, jpeg_quality=cfg.data.jpeg_quality, max_pending=B) as w:
                        if wp:   # start the processes before the clock (the build starts them once per run)
                            w.submit(Path(d) / "warm.mcap", records[0])
                            w.drain()
                        t0 = time.perf_counter()
                        for i in range(args.streams):
                            w.submit(Path(d) / f"s{i}.mcap", records[i % B])
                        w.drain()
                        row("write", wp, args.streams, time.perf_counter() - t0)
    if "build" in parts:
        for wp in procs:
            c = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, write_processes=wp))
            with tempfile.TemporaryDirectory(prefix="arms-bench-build-") as d:
                out = build.build(d, c, streams_n=args.streams, batch=args.batch, progress=False)
                row("build", wp, args.streams, out["wall_s"], compile_included=True)
    header = (f"Preset {args.preset}, overrides {pairs or 'none'}; streams of {rec_shape}; "
              f"batch {args.batch}.\n`generate`: one warm batch of oracle rollouts; `write`: that batch's shards "
              "(cycled to --streams) through ShardWriter; `build`: `arms data build --streams N` end to end, compile included.\n")
    write_results(args.out, "build", rows, header=header)
    return 0
