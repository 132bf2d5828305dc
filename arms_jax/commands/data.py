"""`arms data`: build, inspect, validate and export the ARMS dataset."""
from __future__ import annotations

import argparse
import json

HELP = "build the ARMS dataset from oracle rollouts (resumable), inspect, validate, export to LeRobot"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="data_cmd", metavar="ACTION", required=True)
    b = sub.add_parser("build", help="generate N staged streams with the oracle into DIR (resumes)")
    b.add_argument("--streams", type=int, required=True, help="number of streams (families A-D in turn)")
    b.add_argument("--out", required=True, metavar="DIR")
    b.add_argument("--batch", type=int, default=8, help="streams rolled out together (vmap)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--instructions", default=None, metavar="FILE", help="instruction template file")
    i = sub.add_parser("inspect", help="table of streams, ticks, events per family, label balance")
    i.add_argument("dir", metavar="DIR")
    i.add_argument("--json", action="store_true")
    v = sub.add_parser("validate", help="check the index and every shard; exit 1 if any is bad")
    v.add_argument("dir", metavar="DIR")
    v.add_argument("--decode", action="store_true", help="also decode every frame")
    e = sub.add_parser("export-lerobot", help="write the LeRobot v3 layout of DIR to OUT")
    e.add_argument("dir", metavar="DIR")
    e.add_argument("out", metavar="OUT")
    e.add_argument("--split", default=None, choices=("train", "val"))


def run(args: argparse.Namespace) -> int:
    from train import dataset as ds
    if args.data_cmd == "build":
        from train.build import build
        out = build(args.out, args.cfg, streams_n=args.streams, batch=args.batch, seed=args.seed,
                    instructions_path=args.instructions)
        rate = out["stream_ticks_per_s"]
        print(f"wrote {out['built']} streams ({out['skipped']} already complete) to {out['dir']}"
              + (f", {rate:.0f} stream-ticks/s" if rate else "") + f"; fingerprint {out['fingerprint']}")
        return 0
    if args.data_cmd == "inspect":
        info = ds.inspect(args.dir)
        print(json.dumps(info, indent=2) if args.json else ds.format_inspect(info))
        return 0
    if args.data_cmd == "validate":
        report = ds.validate(args.dir, decode_frames=args.decode)
        print(report.format())
        return 0 if report.ok else 1
    from train.lerobot import export_lerobot
    info = export_lerobot(args.dir, args.out, split=args.split)
    print(f"wrote LeRobot v3 dataset to {args.out}: {info.get('total_episodes')} episodes, "
          f"{info.get('total_frames')} frames")
    return 0
