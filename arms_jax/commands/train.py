"""`arms train`: train a policy on an ARMS dataset folder, on live oracle streams, or by DAgger (see train/loop.py)."""
from __future__ import annotations

import argparse
import sys

HELP = ("train the ARMS policy: --data DIR or --source live, --out RUN [--steps N] [--dagger K] [--resume]; "
        "progress bar, metrics.jsonl, validation, checkpoints")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=None, metavar="DIR", help="dataset folder (with index.json); "
                   "not needed with --source live")
    p.add_argument("--source", choices=("mcap", "live"), default=None,
                   help="mcap: the --data folder (default); live: oracle streams generated on the device "
                        "(train/live.py, data.live_streams per pool), no dataset on disk")
    p.add_argument("--dagger", type=int, default=None, metavar="K",
                   help="K DAgger rounds (train/dagger.py): the steps are split into K+1 phases; after each "
                        "phase the policy is rolled out, relabelled by the oracle and aggregated "
                        "(overrides train.dagger_rounds)")
    p.add_argument("--out", required=True, metavar="RUN", help="run directory (created if missing)")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps in total (overrides train.steps)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in RUN")
    p.add_argument("--stop-at", type=int, default=None, metavar="STEP",
                   help="stop (with a checkpoint) after STEP steps; resume later with --resume")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop (with a checkpoint) at the first step that ends after SECONDS of wall time; "
                        "continue later with --resume (training in segments of bounded length)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--row", default=None, metavar="NAME",
                   help="train a Table 2 row's own model: the row's PolicyConfig (eval.baselines.row_config, "
                        "e.g. MemoryVLA: untagged 16-entry memory, hard interrupt, no embodied state) replaces "
                        "the policy section, same data and budget as ARMS; evaluate it with "
                        "arms eval --row-ckpt NAME=RUN")
    p.add_argument("--rows", default=None, metavar="NAMES",
                   help="train several Table 2 rows' models at once, on the same batches and keys in one "
                        "vmapped step: 'paper' (the four baselines and ARMS), 'all' (every learned row) or "
                        "comma-separated row names; rows that train identically share a model "
                        "(eval/row_runs.py); --out RUNS gets one run per model and rows.json, and "
                        "arms eval --ckpt RUNS gives each row its own model")
    p.add_argument("--seeds", default=None, metavar="S,S,...",
                   help="train the run (or every --rows model) once per init seed, in the same vmapped step: "
                        "--out RUNS gets RUNS/seed<S> per instance, each an ordinary run (or --rows run) with "
                        "train.init_seed S; instances differ in their initial params only (the same streams, "
                        "batches and step keys, from train.seed), so they show how much a result depends on "
                        "the training instance")


def oom_hint(args: argparse.Namespace) -> str:
    """What to change when the train step does not fit the device (cli prints it after the error)."""
    t = args.cfg.train
    per = " per model" if args.rows else ""
    return (f"lower --train.batch_size (now {t.batch_size}{per}), or keep it and split each update into "
            f"K micro-batches with --train.grad_accum K (now {t.grad_accum}), or recompute activations in "
            f"the backward pass with --model.remat true")


def make_source(cfg, source: str, data: str | None, run_dir: str, progress):
    """The `loop.train(source=...)` factory for --source / --dagger (None: the plain --data path)."""
    from arms_jax.plumbing.errors import ConfigError
    from train import loop
    if source == "mcap" and data is None:
        raise ConfigError("--data: expected a dataset folder with --source mcap")
    if source == "live" and data is not None:
        raise ConfigError("--data: not used with --source live (the oracle generates the streams); drop one")
    if source != "live" and data is None:
        raise ConfigError("--data: expected a dataset folder (or --source live)")
    dagger = cfg.train.dagger_rounds > 0
    if source != "live" and not dagger:
        return None

    def factory(micro_batch: int, segment_len: int):
        from train import live
        base = (live.LiveSource(cfg, batch_size=micro_batch, progress=progress) if source == "live"
                else loop.McapSource(data, cfg, micro_batch, segment_len))
        if not dagger:
            return base
        from train import dagger as dagger_lib
        return dagger_lib.DaggerSource(cfg, base, run_dir, micro_batch, progress=progress)
    return factory


def parse_seeds(text: str) -> list[int]:
    """--seeds "0,1,2" -> [0, 1, 2] (distinct integers >= 0: train.loop.check_seeds)."""
    from arms_jax.plumbing.errors import ConfigError
    from train import loop
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--seeds: expected comma-separated integers, got {text!r}") from None
    return loop.check_seeds(seeds)


def run(args: argparse.Namespace) -> int:
    from arms_jax import config
    from arms_jax.plumbing import compile_cache
    from train import loop

    cfg = args.cfg
    variants = None
    if args.row is not None and args.rows is not None:
        from arms_jax.plumbing.errors import ConfigError
        raise ConfigError("--row / --rows: give one (a row's own run, or several rows' models at once)")
    if args.rows is not None:
        from eval import row_runs
        plan = row_runs.plan(row_runs.parse_rows(args.rows), cfg.policy)
        variants = {name: pc for name, (pc, _) in plan.items()}
    if args.row is not None:
        import dataclasses

        from eval import baselines
        baselines.check_trainable(args.row, "--row")
        cfg = dataclasses.replace(cfg, policy=baselines.row_config(args.row, cfg.policy))
    seeds = parse_seeds(args.seeds) if args.seeds is not None else None
    if args.steps is not None:
        cfg = config.override(cfg, {"train.steps": args.steps})
    if args.dagger is not None:
        cfg = config.override(cfg, {"train.dagger_rounds": args.dagger})
    compile_cache.enable()
    progress = False if args.no_progress else None
    source = make_source(cfg, args.source or "mcap", args.data, args.out, progress)
    if (variants is not None or seeds is not None) and cfg.train.dagger_rounds > 0:
        from arms_jax.plumbing.errors import ConfigError
        raise ConfigError(f"{'--rows' if variants is not None else '--seeds'}: DAgger rolls out one policy; train "
                          f"several models with --source live or --data")
    if variants is not None:
        for name, (_, rows) in plan.items():
            print(f"arms train: model {name} for {', '.join(rows)}", file=sys.stderr)
        from pathlib import Path
        for root in ([Path(args.out)] if seeds is None else [Path(args.out) / loop.seed_dir(s) for s in seeds]):
            row_runs.write(root, plan)
    result = loop.train(cfg, args.data, args.out, resume=args.resume, stop_at=args.stop_at,
                        progress=progress, source=source, time_limit=args.time_limit, variants=variants,
                        seeds=seeds)
    val = result.last_val or {}
    line = f"arms train: step {result.step}"
    if result.step < cfg.train.steps:
        line += f" of {cfg.train.steps} (stopped early; continue with --resume)"
    line += f", skipped {result.skipped} non-finite steps"
    if "total" in val:
        line += f", val loss {val['total']:.4f}"
    if result.models:
        line += f"; {len(result.models)} models in {args.out}"
        line += " (rows.json: which row is which)" if variants is not None else ""
    else:
        line += f"; checkpoint {result.checkpoint}"
    print(line, file=sys.stderr)
    return 0
