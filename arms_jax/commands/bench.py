"""`arms bench NAME ...`: the benchmarks of eval/bench (same as `python -m eval.bench NAME ...`).

    arms bench runtime --preset tiny       # trigger-to-decision latency and tick jitter
    arms bench model --presets tiny        # model speed
"""
from __future__ import annotations

import argparse

HELP = "run a benchmark of eval/bench (runtime, model, sim, data, train, ...): a table + JSONL"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from eval.bench import add_subparsers
    add_subparsers(p)


def run(args: argparse.Namespace) -> int:
    return int(args._bench_run(args) or 0)
