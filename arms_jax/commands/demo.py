"""`arms demo`: the whole pipeline at tiny scale on CPU.

1. build a small ARMS dataset with the oracle (one stream per family),
2. train the `tiny` ARMS policy on it,
3. evaluate ARMS and the Oracle on all four families (held-out paraphrases),
4. write the report, and say where everything went.

Every stage is the same code the full-size commands run (`arms data build`,
`arms train`, `arms eval`); only the sizes are small, so a fresh CPU machine
finishes in minutes. The Oracle row needs neither the dataset nor the trained
model, so it runs in a background thread from the start (one stage of the
pipeline keeps about one core busy; the Oracle row takes the other). The numbers a tiny model reaches in a few dozen steps are
not the paper's: the demo shows the pipeline, `docs/RESULTS.md` the results.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import pickle
import time
from pathlib import Path

HELP = "run the whole pipeline at tiny scale on CPU: dataset -> train -> eval (ARMS + Oracle) -> report"

# Sizes that keep the demo within minutes on two CPU cores; --config/--section.field still override.
DEMO_OVERRIDES = {
    "sim.num_slots": "8", "sim.num_envs": "4", "sim.camera_width": "32", "sim.camera_height": "32",
    "sim.contact_horizon": "2",
    # episodes as short as the families allow (5 skills of 225 ticks; the expert's takes 217)
    "stream.ticks": "1125", "stream.skill_ticks": "225",
    "train.steps": "40", "train.batch_size": "8", "train.eval_every": "20", "train.checkpoint_every": "20",
    "eval.episodes_per_family": "1",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="arms_out/demo", metavar="DIR", help="where the demo writes (default %(default)s)")
    p.add_argument("--streams", type=int, default=4, help="dataset streams (families A-D in turn)")
    p.add_argument("--video", action="store_true", help="also write one MP4 per family (a few more minutes)")


def demo_config(cfg):
    """The demo's run config: the resolved config with the demo sizes where the user kept the defaults."""
    from arms_jax import config as config_lib
    base = config_lib.preset(cfg.preset)
    keep = {k: v for k, v in DEMO_OVERRIDES.items()
            if getattr(getattr(cfg, k.split(".")[0]), k.split(".")[1])
            == getattr(getattr(base, k.split(".")[0]), k.split(".")[1])}
    return config_lib.override(cfg, keep)


def oracle_row(config_path: str, eval_dir: str, result_path: str) -> None:
    """The demo's Oracle row, in its own process: evaluate it and pickle (results, extra, failures)."""
    os.environ["ARMS_PROGRESS"] = "0"      # one set of progress bars (the main process's)
    from arms_jax import config as config_lib
    from arms_jax.plumbing import compile_cache
    from arms_jax.plumbing.rundir import atomic_write_bytes
    from eval import baselines, suites
    compile_cache.enable()
    part = suites.evaluate_rows(eval_dir, rows=(baselines.ORACLE,), cli_cfg=config_lib.load(config_path))
    atomic_write_bytes(result_path, pickle.dumps((part.results, part.extra, part.failures)))


def run(args: argparse.Namespace) -> int:
    from arms_jax import config as config_lib
    from arms_jax.plumbing import compile_cache
    from eval import baselines, suites
    from train import build, loop

    compile_cache.enable()
    cfg = demo_config(args.cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config_lib.save(cfg, out / "config.json")
    t0 = time.perf_counter()
    stages = {}

    # the Oracle row in a second process: its rollouts need no dataset and no trained model. (Not a
    # thread: two XLA:CPU programs running at once in one process can stall each other's workers.)
    oracle_file = out / "eval" / "oracle_row.pkl"
    oracle_file.unlink(missing_ok=True)
    worker = multiprocessing.get_context("spawn").Process(
        target=oracle_row, args=(str(out / "config.json"), str(out / "eval"), str(oracle_file)),
        name="oracle-row", daemon=True)
    worker.start()

    print(f"[1/3] dataset: {args.streams} staged streams with the oracle -> {out / 'data'} "
          f"(the Oracle row is evaluated meanwhile)", flush=True)
    s = time.perf_counter()
    data = build.build(out / "data", cfg, streams_n=args.streams, batch=min(args.streams, cfg.sim.num_envs))
    stages["data_s"] = time.perf_counter() - s

    print(f"[2/3] train: {cfg.train.steps} steps of the {cfg.model.name} policy -> {out / 'run'}", flush=True)
    s = time.perf_counter()
    result = loop.train(cfg, out / "data", out / "run", resume=(out / "run" / "checkpoints").exists())
    stages["train_s"] = time.perf_counter() - s

    print(f"[3/3] eval: ARMS and the Oracle, {cfg.eval.episodes_per_family} episode(s) per family "
          f"-> {out / 'eval'}", flush=True)
    s = time.perf_counter()
    run_dir = str(out / "run")
    arms_part = suites.evaluate_rows(out / "eval", ckpt=run_dir, rows=(baselines.ARMS,))
    worker.join()
    if worker.exitcode != 0 or not oracle_file.exists():
        raise RuntimeError(f"the Oracle row's process failed (exit code {worker.exitcode}); its error is above")
    with open(oracle_file, "rb") as f:
        oracle_part = suites.RowResults(None, *pickle.load(f))
    report = suites.write_table2(out / "eval", [arms_part, oracle_part], ckpt=run_dir, video=args.video)
    stages["eval_s"] = time.perf_counter() - s

    summary = {"dataset": data["dir"], "streams": data["streams"], "run": str(out / "run"),
               "train_steps": int(result.step), "report": str(report), "wall_s": time.perf_counter() - t0,
               **stages}
    (out / "demo.json").write_text(json.dumps(summary, indent=2) + "\n")
    print()
    print(Path(report).read_text())
    print(f"demo finished in {summary['wall_s']:.0f} s. Outputs under {out.resolve()}:")
    print(f"  dataset  {summary['dataset']}   (arms data inspect {summary['dataset']})")
    print(f"  run      {summary['run']}   (metrics.jsonl, checkpoints/)")
    print(f"  report   {summary['report']}   (+ metrics.jsonl, PNG plots, videos beside it)")
    return 0
