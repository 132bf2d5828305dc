"""`arms compare A B`: two evaluations' rows, episode by episode (eval.compare_runs)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = ("compare two `arms eval` outputs episode by episode: each row's EAS in both, the difference and "
        "the exact McNemar test on the episodes both ran")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("a", help="run A: an `arms eval` output directory (episodes.jsonl) or that file")
    p.add_argument("b", help="run B, likewise")
    p.add_argument("--row", action="append", default=None, metavar="ROW",
                   help="a row of A to compare (repeatable; default: every row both runs have)")
    p.add_argument("--row-b", action="append", default=None, metavar="ROW",
                   help="the row of B to set against each --row (default: the same name)")
    p.add_argument("--out", default=None, help="also write compare.md and compare.jsonl here")


def run(args: argparse.Namespace) -> int:
    from arms_jax.plumbing.errors import ConfigError
    from arms_jax.plumbing.metrics_log import JsonlWriter
    from arms_jax.plumbing.rundir import atomic_write_text
    from eval import compare_runs as cr
    cr.check_same_streams(args.a, args.b)
    a, b = cr.read_verdicts(args.a), cr.read_verdicts(args.b)
    pairs = None
    if args.row_b and not args.row:
        raise ConfigError("--row-b: expected it with --row (the row of A it is set against)")
    if args.row:
        rb = args.row_b or list(args.row)
        if len(rb) != len(args.row):
            raise ConfigError(f"--row-b: expected one per --row ({len(args.row)}), got {len(rb)}")
        pairs = list(zip(args.row, rb))
    rows = cr.compare_runs(a, b, pairs)
    text = f"A: {args.a}\nB: {args.b}\n\n" + cr.markdown(rows)
    print(text, end="")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "compare.md", "# arms compare\n\n" + text)
        with JsonlWriter(out / "compare.jsonl", mode="w") as w:
            for r in rows:
                w.write(r, a=str(args.a), b=str(args.b))
    return 0
