"""Policy two-rate: ticks/s of the ARMS policy tick with event-driven backbone calls vs the backbone every tick.

The policy alone (no physics) on the scripted stream of arms_jax.synthetic_stream,
each env of a batch offset in time so their events do not line up. Variants:

  every_tick     backbone_stride = 1: the backbone runs on every tick (Fixed-rate)
  event_select   event-driven, `vmap(Policy.step)`: under vmap the per-env `lax.cond`
                 becomes a select, so the backbone is still computed every tick
  event_cond     event-driven, `Policy.batch_step`: one batch-level `lax.cond`, the
                 backbone runs only on ticks where some env wakes

Columns: ticks/s (env-ticks per second = batch x ticks / time), backbone calls per
env-tick, speedup over every_tick at the same batch.
"""
from __future__ import annotations

import argparse
import dataclasses

HELP = "policy ticks/s: event-driven backbone (lax.cond) vs every tick"
VARIANTS = ("every_tick", "event_select", "event_cond")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="tiny", help="model + policy preset")
    p.add_argument("--batch", default="1,8", help="comma list of batch sizes")
    p.add_argument("--ticks", type=int, default=200, help="ticks per timed call (one lax.scan)")
    p.add_argument("--horizon", type=int, default=0, help="action chunk length H (0: the preset's)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="runs/bench", help="directory for policy.md / policy.jsonl")


def _runner(policy, params, spec, ticks: int, batch: int, variant: str):
    import jax
    import jax.numpy as jnp

    from arms_jax import synthetic_stream as SS

    offsets = jnp.arange(batch, dtype=jnp.int32) * 13
    obs_at = jax.vmap(lambda t: SS.stream_obs(spec, t))

    def body(s, t):
        obs = obs_at(t + offsets)
        if variant == "event_cond":
            _, s, info = policy.batch_step(params, s, obs)
        else:
            _, s, info = jax.vmap(policy.step, in_axes=(None, 0, 0))(params, s, obs)
        return s, None

    @jax.jit
    def run(ps):
        return jax.lax.scan(body, ps, jnp.arange(ticks, dtype=jnp.int32))[0]
    return run


def run(args) -> int:
    import jax
    import numpy as np

    from arms_jax import synthetic_stream as SS
    from arms_jax.plumbing.errors import ConfigError
    from arms_jax.policy import Policy
    from arms_jax.policy_config import PRESETS as POLICY
    from eval.bench.common import time_call, write_results
    from models.config import PRESETS as MODEL

    if args.preset not in MODEL:
        raise ConfigError(f"--preset: expected one of {', '.join(MODEL)}, got {args.preset!r}")
    if args.ticks < 1:
        raise ConfigError(f"--ticks: expected an int >= 1, got {args.ticks}")
    mc = MODEL[args.preset]
    if args.horizon:
        mc = dataclasses.replace(mc, action_horizon=args.horizon)
    batches = [int(b) for b in args.batch.split(",") if b.strip()]
    rows = []
    for b in batches:
        base = None
        for variant in VARIANTS:
            pc = dataclasses.replace(POLICY[args.preset], executor="flow",
                                     backbone_stride=1 if variant == "every_tick" else 0)
            spec = SS.StreamSpec(image_hw=(mc.image_size, mc.image_size), num_slots=4, instr_len=pc.instr_len,
                                 done_every=50, recall_every=200)
            policy = Policy(pc, mc, spec.num_slots)
            params = policy.init_params(jax.random.PRNGKey(0))
            ps0 = jax.vmap(lambda k: policy.init_state(k, np.zeros(14)))(jax.random.split(jax.random.PRNGKey(1), b))
            fn = _runner(policy, params, spec, args.ticks, b, variant)
            out = {}

            def call():
                out["ps"] = jax.block_until_ready(fn(ps0))
            secs = float(np.median(time_call(call, warmup=1, repeats=args.repeats)))
            calls = float(np.asarray(out["ps"].backbone_calls).mean()) / args.ticks
            rate = b * args.ticks / secs
            base = rate if variant == "every_tick" else base
            rows.append({"variant": variant, "batch": b, "horizon": mc.action_horizon, "ticks_per_s": rate,
                         "calls_per_tick": calls, "speedup": rate / base})
    header = (f"Policy tick ({args.preset} model, flow executor, scripted stream, no physics), "
              f"{args.ticks} ticks per timed scan, median of {args.repeats}.\n")
    write_results(args.out, "policy", rows, header)
    return 0
