"""Where the `expert` and `full` columns' time goes: each part of one tick, timed alone on the same states.

    python -m eval.bench expert_parts --batch 64 --num-slots 8

Parts, each a jitted vmap over the batch (one env's function, as in the rollout):
`physics` (env.step at the home pose), `expert` (expert_step: keyframes, IK,
plan), `plan_distance` (what the expert column adds per tick: forward
kinematics at the sim.contact_horizon plan poses, then every arm-arm pair at
each), `plan_kinematics` (the kinematics alone) and, per shape kind,
`pairs:seg_seg`, `pairs:seg_box`, `pairs:box_box` and `pairs:all` over
batch x horizon poses (the pair evaluations of one tick), and `camera` (the
head camera's RGB-D + object-id frame: what the `full` column adds). States
are the sim bench's (every slot filled, arms at home), the plan the expert's
first.
"""
from __future__ import annotations

import argparse

HELP = "a tick's parts: physics, expert step, plan kinematics, pair distances by kind, camera"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", type=int, default=64, help="envs")
    p.add_argument("--num-slots", type=int, default=8, help="object slots (the eval world's 8)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default="runs/bench")


def run(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp

    from arms_jax.plumbing import compile_cache
    from eval.bench.common import time_call, write_results
    from eval.bench.sim import _init
    from sim_mjx import camera, contacts, expert
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv

    compile_cache.enable()
    env = DualArmEnv(SimConfig(num_envs=args.batch, num_slots=args.num_slots, camera=False))
    sc, h = env.scene, env.cfg.contact_horizon
    s, es = _init(env, sc, args.batch)
    cmds = expert.stack_commands(expert.command(0, expert.receptacle_target(sc, "bin"), cmd_id=1),
                                 expert.command(1, expert.receptacle_target(sc, "tray"), cmd_id=1))
    home = jnp.asarray(sc.home_qpos14, jnp.float32)

    def expert_part(s, es):
        _, _, info = expert.expert_step(sc, env.model_for(s.info), s.pipeline_state, es, cmds)
        return info["plan"]

    plan = jax.jit(jax.vmap(expert_part))(s, es)
    poses = jax.jit(jax.vmap(lambda s, p: contacts._plan_poses(sc, env.model_for(s.info), s.pipeline_state, p, h)))
    xpos, xmat = poses(s, plan)
    xpos, xmat = xpos.reshape((-1,) + xpos.shape[2:]), xmat.reshape((-1,) + xmat.shape[2:])  # [B*H, ...]
    parts = [("physics", jax.vmap(lambda s: env.step(s, home)), (s,)),
             ("expert", jax.vmap(expert_part), (s, es)),
             ("plan_distance", jax.vmap(lambda s, p: contacts.plan_distance(sc, env.model_for(s.info),
                                                                              s.pipeline_state, p, env.cfg)), (s, plan)),
             ("plan_kinematics", poses, (s, plan))]
    size, tb = env.mjx_model.geom_size, contacts.pair_table(sc)
    counts = {k: len(getattr(tb, k)) for k in contacts.PAIR_KINDS}
    for k in [k for k in contacts.PAIR_KINDS if counts[k]]:
        f = lambda x, m, k=k: contacts.pair_distances_by_kind(sc, x, m, size, (k,))[k]  # noqa: E731
        parts.append((f"pairs:{k}", jax.vmap(f), (xpos, xmat)))
    parts.append(("pairs:all", jax.vmap(lambda x, m: contacts.pair_distances(sc, x, m, size)), (xpos, xmat)))
    parts.append(("camera", jax.vmap(lambda s: camera.render(sc, env.model_for(s.info), s.pipeline_state, env.cfg)),
                  (s,)))

    rows = []
    for name, fn, inputs in parts:
        f = jax.jit(fn)
        jax.block_until_ready(f(*inputs))                                  # compile
        secs = min(time_call(lambda: jax.block_until_ready(f(*inputs)), warmup=1, repeats=args.repeats))
        kind = name.split(":")[-1]
        rows.append({"part": name, "batch": args.batch, "ms_per_tick": 1e3 * secs,
                     "pairs_per_pose": counts.get(kind, sum(counts.values()) if kind == "all" else "")})
    total = {r["part"]: r["ms_per_tick"] for r in rows}
    for r in rows:
        r["share_of_expert_column"] = ("" if r["part"] == "camera" else  # not in that column
                                       r["ms_per_tick"] / (total["physics"] + total["expert"] + total["plan_distance"]))
    write_results(args.out, "expert_parts", rows,
                  header=f"One tick's parts at batch {args.batch}, {args.num_slots} slots, contact horizon {h}; "
                         "pairs:* over batch x horizon poses.\n")
    return 0
