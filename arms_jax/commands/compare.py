"""`arms compare A B`: two evaluations' rows, episode by episode (eval.compare_runs); `arms compare
--instances R1 R2 ...`: several training instances of one recipe on the same episodes (eval.instances)."""
from __future__ import annotations

import argparse
from pathlib import Path

HELP = ("compare two `arms eval` outputs episode by episode: each row's EAS in both, the difference and "
        "the exact McNemar test on the episodes both ran; with --instances, k evaluations of k training "
        "instances: each row's EAS per instance, mean, sd and range")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="run A and run B: `arms eval` output directories (episodes.jsonl) or those files; "
                        "with --instances, two or more")
    p.add_argument("--instances", action="store_true",
                   help="the runs are instances of one recipe (e.g. `arms train --seeds`) on the same episodes: "
                        "each row's EAS per instance and family, mean ± sd and range over the instances")
    p.add_argument("--against", default=None, metavar="ROW",
                   help="with --instances: each row's paired difference from ROW in every instance, and whether "
                        "all instances agree on its sign")
    p.add_argument("--row", action="append", default=None, metavar="ROW",
                   help="a row of A to compare (repeatable; default: every row both runs have)")
    p.add_argument("--row-b", action="append", default=None, metavar="ROW",
                   help="the row of B to set against each --row (default: the same name)")
    p.add_argument("--out", default=None,
                   help="also write compare.md and compare.jsonl here (instances.md and .jsonl with --instances)")


def run(args: argparse.Namespace) -> int:
    from arms_jax.plumbing.errors import ConfigError
    from eval import compare_runs as cr
    if args.instances:
        return _instances(args)
    if args.against:
        raise ConfigError("--against: expected it with --instances")
    if len(args.runs) != 2:
        raise ConfigError(f"arms compare: expected two runs, A and B, got {len(args.runs)} (several instances "
                          f"of one recipe: --instances)")
    args.a, args.b = args.runs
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
    return _emit(args.out, "compare", "arms compare", text, rows, a=str(args.a), b=str(args.b))


def _emit(out_dir, stem: str, title: str, text: str, recs, **extra) -> int:
    """Print the table; with --out also write STEM.md (atomic) and STEM.jsonl (one record each, + extra)."""
    from arms_jax.plumbing.metrics_log import JsonlWriter
    from arms_jax.plumbing.rundir import atomic_write_text
    print(text, end="")
    if out_dir:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / f"{stem}.md", f"# {title}\n\n" + text)
        with JsonlWriter(out / f"{stem}.jsonl", mode="w") as w:
            for r in recs:
                w.write(r, **extra)
    return 0


def _instances(args: argparse.Namespace) -> int:
    from arms_jax.plumbing.errors import ConfigError
    from eval import compare_runs as cr
    from eval import instances
    if args.row_b:
        raise ConfigError("--row-b: not used with --instances (every instance is read for the same rows)")
    for other in args.runs[1:]:
        cr.check_same_streams(args.runs[0], other)
    recs = instances.spread([cr.read_verdicts(r) for r in args.runs], args.row, args.against)
    labels = [str(i + 1) for i in range(len(args.runs))]
    text = "".join(f"{lab}: {r}\n" for lab, r in zip(labels, args.runs)) + "\n" + instances.markdown(recs, labels)
    return _emit(args.out, "instances", "arms compare --instances", text, recs, runs=[str(x) for x in args.runs])
