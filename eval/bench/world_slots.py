"""World object-slot count: MJX steps/s at a batch and contact candidates, per number of slots."""
from __future__ import annotations

import argparse
import time

HELP = "MJX (jax impl) throughput and contact candidates of the dual-arm scene for several object-slot counts"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--slots", type=int, nargs="+", default=[2, 4, 6, 8])
    p.add_argument("--batch", type=int, default=16,
                   help="envs (batch 64 hung inside XLA CPU execution on the 2-core host; see docs/BENCHMARKS.md)")
    p.add_argument("--ticks", type=int, default=20, help="control ticks timed per repeat")
    p.add_argument("--out", default="runs/bench")


def _measure(num_slots: int, batch: int, ticks: int) -> dict:
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco.mjx._src import collision_driver

    from eval.bench.common import time_call
    from sim_mjx import objects
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv

    env = DualArmEnv(SimConfig(num_slots=num_slots))
    sc = env.scene

    def filled(rng):  # every slot present, spread over the table
        s = env.reset(rng)
        for k in range(num_slots):
            cid = int(sc.slot_classes(k)[0])
            c = objects.CLASSES[cid]
            pos = jnp.array([-0.3 + 0.6 * k / max(num_slots - 1, 1), 0.25, c.rest_half_height + 0.002])
            s = env.place_object(s, k, cid, pos, c.rest_quat)
        return s

    state = jax.jit(jax.vmap(filled))(jax.random.split(jax.random.PRNGKey(0), batch))
    act = jnp.tile(jnp.asarray(sc.home_qpos14, jnp.float32), (batch, 1))

    @jax.jit
    def run(s):
        return jax.lax.scan(lambda s, _: (jax.vmap(env.step)(s, act), None), s, None, length=ticks)[0]

    t0 = time.perf_counter()
    state = jax.block_until_ready(run(state))
    compile_s = time.perf_counter() - t0
    secs = min(time_call(lambda: jax.block_until_ready(run(state)), warmup=0, repeats=3))
    m = sc.model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(jax.tree.map(lambda x: x[0], state).pipeline_state.qpos)
    n_c = 2000
    t0 = time.perf_counter()
    for _ in range(n_c):
        mujoco.mj_step(m, d)
    c_rate = n_c / (time.perf_counter() - t0)
    return {
        "slots": num_slots, "nv": m.nv,
        "candidate_pairs": len(list(collision_driver.geom_pairs(m))),
        "contact_slots": int(state.pipeline_state._impl.contact.dist.shape[-1]),
        "mjx_physics_steps_per_s": batch * ticks * sc.substeps / secs,
        "env_ticks_per_s": batch * ticks / secs,
        "mujoco_c_steps_per_s": c_rate,
        "first_compile_s": compile_s,
        "batch": batch,
    }


def run(args: argparse.Namespace) -> int:
    from arms_jax.plumbing import compile_cache
    from eval.bench.common import write_results
    compile_cache.enable()
    rows = [_measure(s, args.batch, args.ticks) for s in args.slots]
    write_results(args.out, "world_slots", rows,
                  header="Dual-arm scene, all slots occupied, home-pose hold, 4 physics substeps per tick.\n")
    return 0
