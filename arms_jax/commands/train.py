"""`arms train`: train a policy on an ARMS dataset folder (see train/loop.py for the run directory)."""
from __future__ import annotations

import argparse
import sys

HELP = ("train the ARMS policy on a dataset: --data DIR --out RUN [--steps N] [--resume]; "
        "progress bar, metrics.jsonl, validation, checkpoints")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder (with index.json)")
    p.add_argument("--out", required=True, metavar="RUN", help="run directory (created if missing)")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps in total (overrides train.steps)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in RUN")
    p.add_argument("--stop-at", type=int, default=None, metavar="STEP",
                   help="stop (with a checkpoint) after STEP steps; resume later with --resume")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from arms_jax import config
    from arms_jax.plumbing import compile_cache
    from train import loop

    cfg = args.cfg
    if args.steps is not None:
        cfg = config.override(cfg, {"train.steps": args.steps})
    compile_cache.enable()
    result = loop.train(cfg, args.data, args.out, resume=args.resume, stop_at=args.stop_at,
                        progress=False if args.no_progress else None)
    val = result.last_val or {}
    line = f"arms train: step {result.step}, skipped {result.skipped} non-finite steps"
    if "total" in val:
        line += f", val loss {val['total']:.4f}"
    print(line + f"; checkpoint {result.checkpoint}", file=sys.stderr)
    return 0
