"""Evaluation throughput: Online episodes/s of the table2 suite's rows, and the suite's projected wall time.

Times `eval.online.evaluate` (compile excluded: one warm-up batch first) for
the Oracle row and, when a model preset is given, one learned row (the ARMS
policy, freshly initialised: throughput does not depend on the weights). The
projection is the table2 suite: 11 rows x 4 families x `--episodes` episodes.

`--own-models N` (with `--model`) also times N learned rows on N different
weights (as after `arms train --rows`) both ways, side by side: one rollout
in model blocks (`eval.online.evaluate_rows`, N x `--batch` envs) and N
rollouts one after another (`--batch` envs each), and gives the ratio.
"""
from __future__ import annotations

import argparse
import time

HELP = "Online episodes/s (Oracle and a learned row) and the table2 suite's projected wall time"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", type=int, default=8, help="envs per batch")
    p.add_argument("--ticks", type=int, default=100, help="ticks per timed episode (the suite uses stream.ticks)")
    p.add_argument("--suite-ticks", type=int, default=1500, help="ticks per episode in the projected suite")
    p.add_argument("--episodes", type=int, default=150, help="episodes per family in the projected suite")
    p.add_argument("--model", default="", help="model preset for a learned row (empty: Oracle only)")
    p.add_argument("--own-models", type=int, default=0, metavar="N",
                   help="with --model: also time N rows on N different weights as one rollout in model "
                        "blocks vs N rollouts one after another")
    p.add_argument("--out", default="runs/bench", help="directory for eval.md / eval.jsonl")


def _time(env, agent, comp, cfg, ticks: int, batch: int) -> float:
    from eval import online
    online.evaluate(env, agent, comp, cfg, ticks=ticks, batch=batch, families=("A",), episodes=batch,
                    chunk=ticks)                                  # warm-up: compile
    t0 = time.perf_counter()
    online.evaluate(env, agent, comp, cfg, ticks=ticks, batch=batch, families=("D",), episodes=batch,
                    chunk=ticks)
    return time.perf_counter() - t0


def _time_rows(env, agents, comp, cfg, ticks: int, batch: int, blocked: bool) -> float:
    """Seconds for every agent's `batch` episodes of family D: one evaluate_rows (model blocks) or one
    evaluate per agent; compile excluded (a warm-up on family A first)."""
    from eval import online

    def once(fam: str) -> float:
        t0 = time.perf_counter()
        if blocked:
            online.evaluate_rows(env, agents, comp, cfg, ticks=ticks, batch=batch * len(agents), families=(fam,),
                                 episodes=batch, chunk=ticks, model_blocks=True)
        else:
            for a in agents:
                online.evaluate(env, a, comp, cfg, ticks=ticks, batch=batch, families=(fam,), episodes=batch,
                                chunk=ticks)
        return time.perf_counter() - t0
    once("A")
    return once("D")


def run(args: argparse.Namespace) -> int:

    import jax

    from arms_jax.plumbing import compile_cache
    from eval import baselines, online
    from eval.bench.common import write_results
    from eval.config import EvalConfig
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    compile_cache.enable()
    cfg = EvalConfig(episodes_per_family=args.batch)
    rows = []
    suite_eps = len(baselines.TABLE2_ROWS) * 4 * args.episodes
    targets = [("Oracle", False)] + ([(baselines.ARMS, True)] if args.model else [])
    for name, learned in targets:
        env = DualArmEnv(SimConfig(num_slots=8, camera=learned))
        comp = online.composer_for(env, max(args.suite_ticks, 1300))
        if learned:
            from arms_jax.config import preset
            from arms_jax.policy import Policy
            rc = preset(args.model)
            pol = Policy(rc.policy, rc.model, env.scene.num_slots, env.scene)
            agent = baselines.policy_agent(name, pol, pol.init_params(jax.random.PRNGKey(0)))
        else:
            agent = online.oracle_agent()
        sec = _time(env, agent, comp, cfg, args.ticks, args.batch)
        eps = args.batch * args.ticks / args.suite_ticks / sec    # full-length episodes per second
        rows.append({"row": name, "batch": args.batch, "ticks": args.ticks, "seconds": sec,
                     "env_ticks_per_s": args.batch * args.ticks / sec, "episodes_per_s": eps,
                     "suite_minutes_if_all_rows_like_this": suite_eps / eps / 60})
    if args.own_models > 1 and args.model:
        from arms_jax.policy import Policy
        n = args.own_models
        agents = [baselines.policy_agent(f"{baselines.ARMS} #{k}", pol, pol.init_params(jax.random.PRNGKey(k)))
                  for k in range(n)]
        timed = {}
        for blocked in (True, False):
            sec = _time_rows(env, agents, comp, cfg, args.ticks, args.batch, blocked)
            timed[blocked] = sec
            rows.append({"row": f"{n} rows on own weights, " + ("one rollout (model blocks)" if blocked
                                                               else "one rollout each"),
                         "batch": args.batch * n if blocked else args.batch, "ticks": args.ticks, "seconds": sec,
                         "env_ticks_per_s": n * args.batch * args.ticks / sec,
                         "episodes_per_s": n * args.batch * args.ticks / args.suite_ticks / sec})
        rows[-2]["speedup_vs_one_each"] = timed[False] / timed[True]
    write_results(args.out, "eval", rows, header=f"table2 suite: {suite_eps} episodes of {args.suite_ticks} ticks\n")
    return 0
