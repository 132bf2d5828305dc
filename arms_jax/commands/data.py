"""`arms data`: build, inspect, validate and export the ARMS dataset."""
from __future__ import annotations

import argparse
import json

HELP = ("build the ARMS dataset (staged streams, skill demos) from oracle rollouts (resumable), inspect, validate, "
        "export to LeRobot")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="data_cmd", metavar="ACTION", required=True)
    b = sub.add_parser("build", help="generate staged streams and/or skill demos with the oracle into DIR (resumes)")
    b.add_argument("--streams", type=int, default=0, help="number of staged streams (families A-D in turn)")
    b.add_argument("--skills", type=int, default=0,
                   help="number of short skill demos (the six skills of sim_mjx.skill_demos in turn)")
    b.add_argument("--out", required=True, metavar="DIR")
    b.add_argument("--batch", type=int, default=8, help="streams rolled out together (vmap)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--instructions", default=None, metavar="FILE", help="instruction template file")
    b.add_argument("--skill-instructions", default=None, metavar="FILE",
                   help="skill instruction template file (default sim_mjx/data/skills.json)")
    i = sub.add_parser("inspect", help="table of streams, ticks, events per family, skill demos, label balance")
    i.add_argument("dir", metavar="DIR")
    i.add_argument("--json", action="store_true")
    v = sub.add_parser("validate", help="check the index and every shard; exit 1 if any is bad")
    v.add_argument("dir", metavar="DIR")
    v.add_argument("--decode", action="store_true", help="also decode every frame")
    e = sub.add_parser("export-lerobot", help="write the LeRobot v3 layout of DIR to OUT")
    e.add_argument("dir", metavar="DIR")
    e.add_argument("out", metavar="OUT")
    e.add_argument("--split", default=None, choices=("train", "val"))


def oom_hint(args: argparse.Namespace) -> str:
    """What to change when the oracle rollouts of a build do not fit the device (cli prints it)."""
    if getattr(args, "data_cmd", None) != "build":
        return ""
    return f"lower --batch (now {args.batch} streams rolled out together)"


def run(args: argparse.Namespace) -> int:
    from train import dataset as ds
    if args.data_cmd == "build":
        from train.build import build
        out = build(args.out, args.cfg, streams_n=args.streams, skills_n=args.skills, batch=args.batch,
                    seed=args.seed, instructions_path=args.instructions, skill_instructions=args.skill_instructions)
        rate = out["stream_ticks_per_s"]
        what = " and ".join(f"{n} {w}" for n, w in ((out["streams_built"], "streams"),
                                                     (out["skills_built"], "skill demos")) if n) or "nothing"
        print(f"wrote {what} ({out['skipped']} already complete) to {out['dir']}"
              + (f", {rate:.0f} stream-ticks/s" if rate else "") + f"; fingerprint {out['fingerprint']}")
        if out["skill_success"]:
            print("skill demos that succeeded: " + ", ".join(f"{k} {ok}/{n}" for k, (ok, n) in
                                                             out["skill_success"].items()))
        return 0
    if args.data_cmd == "inspect":
        from train.build import format_skill_summary, skill_summary
        info = ds.inspect(args.dir)
        info["skills"] = skill_summary(args.dir)
        if args.json:
            print(json.dumps(info, indent=2))
        else:
            text = ds.format_inspect(info)
            skills = format_skill_summary(info["skills"])
            print(text + ("\nskill demos (success: the target ended in its receptacle, moved by the expected arm, "
                          "distractors untouched)\n" + skills if skills else ""))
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
