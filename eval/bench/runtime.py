"""Real-time runtime: trigger-to-decision latency and tick jitter of the two-rate ARMS loop.

    python -m eval.bench runtime --preset tiny                  # CPU: scripted stream, forced gate firings
    python -m eval.bench runtime --preset small,pi05            # one GPU
    python -m eval.bench runtime --preset tiny --source sim     # the MJX world with its camera, skill executor
    python -m eval.bench runtime --preset tiny --source replay --replay s000001.mcap

The gate + embodied-state head + queue pop run in the tick worker at
--rate-hz (50 Hz), the backbone in the decision worker (arms_jax.runtime).
Random-init weights: the gate network runs every tick but its on/off is forced
(every --trigger-every ticks on the scripted stream, from the `trigger` label
on a replay), so firings happen on schedule; the backbone's work is real.
Latency per gate firing: `decision` = start of the firing tick -> decision
ready on the host; `applied` = start of the firing tick -> start of the tick
that applies it (a multiple of the tick period). Device work is synchronised
(`block_until_ready`) in both workers. Reported: p50 / p95 over firings, the
backbone's own time, tick time, |tick start - schedule| (jitter), overruns.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

HELP = "runtime: trigger-to-decision latency (p50/p95) and tick jitter of the two-rate real-time loop"
SOURCES = ("synthetic", "sim", "replay")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="tiny", help="comma list of presets (model + policy sections)")
    p.add_argument("--source", default="synthetic", choices=SOURCES)
    p.add_argument("--replay", default=None, metavar="FILE", help="MCAP stream file for --source replay")
    p.add_argument("--ticks", type=int, default=500, help="timed ticks (after --warmup-ticks)")
    p.add_argument("--warmup-ticks", type=int, default=60, help="untimed ticks first (thread and cache warm-up)")
    p.add_argument("--rate-hz", type=float, default=50.0, help="tick rate of the gate worker (camera rate)")
    p.add_argument("--free-run", action="store_true", help="no pacing: ticks back to back")
    p.add_argument("--trigger-every", type=int, default=50, help="scripted stream: ticks between gate firings")
    p.add_argument("--executor", default=None, choices=("flow", "skill"),
                   help="default: skill for --source sim, flow otherwise")
    p.add_argument("--num-slots", type=int, default=8, help="object slots (sim: sim.num_slots)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/bench", help="directory for runtime.md / runtime.jsonl")


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _setup(args, name: str):
    """(policy, params, pstate, source factory) for one preset."""
    import jax
    import jax.numpy as jnp

    from arms_jax import config, runtime_sources as rs, synthetic_stream
    from arms_jax.plumbing.errors import ConfigError
    from arms_jax.policy import Policy

    cfg = config.preset(name)
    mc = cfg.model
    executor = args.executor or ("skill" if args.source == "sim" else "flow")
    pc = dataclasses.replace(cfg.policy, executor=executor)
    key = jax.random.key(args.seed)
    if args.source == "sim":
        from sim_mjx import streams
        from sim_mjx.env import DualArmEnv
        env = DualArmEnv(dataclasses.replace(cfg.sim, camera=True, num_slots=args.num_slots, num_envs=1))
        comp = streams.Composer(slot_kind=tuple(env.scene.slot_kind), length=max(cfg.stream.ticks, args.ticks),
                                skill_ticks=cfg.stream.skill_ticks)
        program = streams.compose(jax.random.fold_in(key, 1), 0, comp)
        policy = Policy(pc, mc, env.scene.num_slots, env.scene)
        home = env.scene.home_qpos14

        def make_source():
            return rs.SimSource(env, program, pc.instr_len, jax.random.fold_in(key, 2),
                                with_world=executor == "skill")
    elif args.source == "replay":
        if not args.replay:
            raise ConfigError("--replay: expected an MCAP stream file for --source replay")
        from train import mcap_io
        rec = mcap_io.read_stream(args.replay)
        slots = rec.labels["slot_obj"].shape[1] if "slot_obj" in rec.labels else args.num_slots
        policy = Policy(pc, mc, int(slots))
        home = rec.proprio[0]
        if args.warmup_ticks + args.ticks > rec.ticks:
            raise ConfigError(f"--ticks: {args.replay} has {rec.ticks} ticks, expected --warmup-ticks + --ticks "
                              f"<= that, got {args.warmup_ticks} + {args.ticks}")

        def make_source():
            return rs.ReplaySource(rec, instr_len=pc.instr_len, num_slots=int(slots), teacher_gate=True,
                                   where=args.replay)
    else:
        spec = synthetic_stream.StreamSpec(image_hw=(mc.image_size, mc.image_size), num_slots=args.num_slots,
                                           instr_len=pc.instr_len, recall_every=10 ** 6)
        policy = Policy(pc, mc, args.num_slots)
        home = jnp.zeros((14,), jnp.float32)

        def make_source():
            return rs.SyntheticSource(spec, trigger_every=args.trigger_every)
    params = policy.init_params(jax.random.fold_in(key, 3))
    pstate = policy.init_state(jax.random.fold_in(key, 4), home)
    return policy, params, pstate, make_source, executor


def run_preset(args, name: str) -> dict:
    """Compile, warm up, then one timed run; returns the result row."""
    import jax

    from arms_jax import runtime

    policy, params, pstate, make_source, executor = _setup(args, name)
    parts = runtime.arms_two_rate(policy)
    t0 = time.perf_counter()
    src = make_source()
    _, ps1, ev = parts.fast(params, pstate, src.observe())
    jax.block_until_ready(parts.apply(ps1, parts.slow(params, ev["snapshot"])))
    compile_s = time.perf_counter() - t0
    clock = runtime.FreeRunClock() if args.free_run else runtime.WallClock()
    rt = runtime.Runtime(parts, params, pstate, src, rate_hz=args.rate_hz, clock=clock)
    drain = args.source != "replay"     # a recording ends: no ticks past it to wait for a late decision
    if args.warmup_ticks:
        rt.run(args.warmup_ticks, drain=drain)
    res = rt.run(args.ticks, drain=drain)
    s = res.summary("fire")
    w = res.summary("wake")
    return {"preset": name, "source": args.source, "executor": executor, "rate_hz": args.rate_hz,
            "paced": not args.free_run, "firings": s["triggers"],
            "decision_ms_p50": s["decision_ms_p50"], "decision_ms_p95": s["decision_ms_p95"],
            "applied_ms_p50": s["applied_ms_p50"], "applied_ms_p95": s["applied_ms_p95"],
            "lag_ticks_max": s["lag_ticks_max"], "backbone_ms_p50": s["backbone_ms_p50"],
            "tick_ms_p50": s["tick_ms_p50"], "tick_ms_p95": s["tick_ms_p95"],
            "jitter_ms_p50": s["jitter_ms_p50"], "jitter_ms_p95": s["jitter_ms_p95"],
            "overruns": s["overruns"], "achieved_hz": s["achieved_hz"], "ticks": s["ticks"],
            "wakes": w["triggers"], "wake_applied_ms_p50": w["applied_ms_p50"],
            "backbone_calls": s["backbone_calls"], "compile_s": compile_s}


def run(args: argparse.Namespace) -> int:
    from arms_jax.plumbing import compile_cache
    from eval.bench.common import write_results
    compile_cache.enable()
    rows = []
    for name in _csv(args.preset):
        rows.append(run_preset(args, name))
    header = (f"Source {args.source}, {args.ticks} timed ticks at {args.rate_hz:g} Hz"
              f"{' (free-running)' if args.free_run else ''}; latency over gate firings (ms).\n")
    write_results(args.out, "runtime", rows, header=header)
    return 0
