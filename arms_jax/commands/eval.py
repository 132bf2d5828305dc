"""`arms eval --suite table2 --ckpt RUN`: every Table 2 row on families A–D, one report.

`--suite long`: the same rows on >= 10-minute never-reset streams (retention, memory over time).
"""
from __future__ import annotations

import argparse
import os

HELP = "evaluate a trained run (every baseline, ARMS, every ablation, Oracle) and write report.md + plots"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", default="table2", help="evaluation suite: table2, or long (never-reset streams of "
                   "--minutes, retention and memory size over time)")
    p.add_argument("--minutes", type=float, default=10.0, help="stream length of --suite long (default 10)")
    p.add_argument("--ckpt", default=None, help="training run directory (RUN with config.json and checkpoints/), "
                   "or a folder from arms train --rows (each row its own model, ARMS's for the rest); "
                   "without it only the Oracle row runs")
    p.add_argument("--device", choices=("cpu", "gpu"), default=None, help="JAX platform (default: JAX's choice)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per family (default: eval.episodes_per_family)")
    p.add_argument("--rows", nargs="*", default=None, help="only these rows (names as in the report)")
    p.add_argument("--families", default="ABCD", help="families to run, e.g. AB")
    p.add_argument("--batch", type=int, default=None, help="envs per batch (default: sim.num_envs)")
    p.add_argument("--ticks", type=int, default=None, help="ticks per episode (default: stream.ticks)")
    p.add_argument("--instructions", default=None, help="a template file with your own paraphrases "
                   "(the keys of sim_mjx/data/instructions.json)")
    p.add_argument("--no-video", action="store_true", help="skip the MP4s")
    p.add_argument("--probe-rows", nargs="*", default=None, help="table2: learned rows whose Probe readouts "
                   "(the oracle acts, the row's policy perceives) go beside the Online table (default: ARMS and "
                   "Recognition→Controller where run; no names: none)")
    p.add_argument("--resume", action="store_true", help="table2: keep the planned episodes each row's log in "
                   "--out already holds: complete rows are read back, not rerun, and a row cut short runs only "
                   "its missing episodes (every batch's logs are written as it finishes), so an interrupted "
                   "suite continues where it stopped; also rebuilds the report")
    p.add_argument("--row-ckpt", action="append", default=[], metavar="NAME=RUN",
                   help="table2: row NAME uses its own training run (e.g. from arms train --row NAME) instead "
                        "of --ckpt's weights with the row's switches; repeat for several rows")
    p.add_argument("--out", default="arms_out/eval", help="output directory")


def oom_hint(args: argparse.Namespace) -> str:
    """What to change when a rollout batch does not fit the device (cli prints it after the error)."""
    return f"lower --batch (now {args.batch or args.cfg.sim.num_envs} envs at once)"


def run(args: argparse.Namespace) -> int:
    from arms_jax.plumbing.errors import ConfigError
    if args.device is not None:
        os.environ["JAX_PLATFORMS"] = "cuda" if args.device == "gpu" else "cpu"
    import jax
    if args.device is not None:
        want = "gpu" if args.device == "gpu" else "cpu"
        got = jax.devices()[0].platform
        if got != want:
            raise ConfigError(f"--device: expected a {want} device, JAX runs on {got}")
    from arms_jax.plumbing import compile_cache
    compile_cache.enable()
    from eval import suites
    if args.suite not in suites.SUITES:
        raise ConfigError(f"--suite: expected one of {', '.join(suites.SUITES)}, got {args.suite!r}")
    if args.episodes is not None and args.episodes < 1:
        raise ConfigError(f"--episodes: expected an int >= 1, got {args.episodes}")
    if args.instructions is not None and not os.path.exists(args.instructions):
        raise ConfigError(f"--instructions: file {args.instructions} not found")
    row_ckpts, ckpt = {}, args.ckpt
    if ckpt is not None and os.path.exists(os.path.join(ckpt, "rows.json")):
        from eval import row_runs
        ckpt, row_ckpts = row_runs.resolve(ckpt, args.rows)   # a folder from `arms train --rows`
    if args.suite == "long" and (args.row_ckpt or row_ckpts):
        raise ConfigError("--row-ckpt: rows with their own runs are evaluated by --suite table2 only "
                          "(for --suite long pass one run, e.g. --ckpt RUNS/arms)")
    if args.suite == "long":
        if not args.minutes > 0:
            raise ConfigError(f"--minutes: expected a number > 0, got {args.minutes}")
        path = suites.run_long(args.out, ckpt=ckpt, episodes=args.episodes, rows=args.rows,
                               instructions=args.instructions, batch=args.batch, minutes=args.minutes,
                               ticks=args.ticks, families=tuple(args.families), cli_cfg=getattr(args, "cfg", None))
        print(f"report: {path}")
        return 0
    given = set()
    for item in args.row_ckpt:       # these override a --rows folder's models
        name, sep, run_dir = item.partition("=")
        if not sep or not name or not run_dir:
            raise ConfigError(f"--row-ckpt: expected NAME=RUN, got {item!r}")
        if name in given:
            raise ConfigError(f"--row-ckpt: row {name!r} given twice")
        given.add(name)
        row_ckpts[name] = run_dir
    path = suites.run_table2(args.out, ckpt=ckpt, episodes=args.episodes, rows=args.rows,
                             instructions=args.instructions, batch=args.batch, ticks=args.ticks,
                             families=tuple(args.families), video=not args.no_video,
                             cli_cfg=getattr(args, "cfg", None), resume=args.resume, probe=args.probe_rows,
                             row_ckpts=row_ckpts)
    print(f"report: {path}")
    return 0
