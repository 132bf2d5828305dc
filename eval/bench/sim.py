"""World throughput: env ticks/s of the batched dual-arm world, with the MuJoCo C reference.

Columns (each a row per impl x batch): `physics` (env.step, joint targets held),
`camera` (physics + the 64x64 RGB-D head camera), `expert` (physics + scripted
expert + arm-arm contact queries over the expert's plan, no camera: the issue's
120 K / 820 K goal), `full` (`expert` + the camera), `mujoco_c`
(`mujoco.rollout.rollout` of the same MJCF on all cores and on one thread), and
`c_expert`: the C-backed env (`sim_mjx.cpu_env`, MuJoCo C worlds on all cores)
driven by the jitted JAX expert, beside `mujoco.rollout` alone replaying the
same controls on the same cores (the two interleaved, median of `--repeats`;
`ratio` = median over repeats of C path ticks/s / rollout-alone ticks/s).
A tick is one 50 Hz control step (`substeps` physics steps). `--contact-budget`
times the MJX columns under several contact budgets in one run (points/pairs:
`sim.max_contact_points` / `sim.max_geom_pairs`, 0/0 = every contact slot), and
`--jacobian` under several MJX Jacobian layouts (`sim.mjx_jacobian`), `--solver` under
several constraint solvers (`sim.solver`), `--cup-sides` with several cup hulls
(`sim.cup_sides`); a column's variants are all compiled first, then timed in turn
(best of `--repeats` rounds after a warm-up round), so a shared host's drift hits them
alike; `speedup` is each MJX row's rate over the first variant listed at the same
column and batch.
"""
from __future__ import annotations

import argparse
import os
import time

HELP = "env ticks/s: physics, +camera, +expert+contact queries, vs mujoco.rollout"
COLUMNS = ("physics", "camera", "expert", "full", "mujoco_c", "c_expert")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", default="", help="comma list of batch sizes (default 1,16,64,256 on CPU; "
                   "1,64,512,4096,8192 on GPU)")
    p.add_argument("--ticks", type=int, default=10, help="control ticks per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--impl", default="jax", help="comma list of MJX impls: jax, warp")
    p.add_argument("--columns", default=",".join(COLUMNS), help=f"comma list of {', '.join(COLUMNS)}")
    p.add_argument("--num-slots", type=int, default=4, help="object slots in the scene (sim.num_slots)")
    p.add_argument("--contact-budget", default="", help="comma list of MJX contact budgets POINTS/PAIRS "
                   "(sim.max_contact_points / sim.max_geom_pairs; 0/0 = none), e.g. 64/16,0/0 "
                   "(default: the SimConfig defaults)")
    p.add_argument("--jacobian", default="auto", help="comma list of MJX Jacobian layouts (sim.mjx_jacobian): "
                   "auto, dense, sparse")
    p.add_argument("--solver", default="", help="comma list of constraint solvers (sim.solver): Newton, CG "
                   "(default: the SimConfig default)")
    p.add_argument("--cup-sides", default="", help="comma list of cup hull sides (sim.cup_sides), e.g. 12,8,6 "
                   "(default: the SimConfig default)")
    p.add_argument("--cpu-kinematics", default="host", help="comma list of frame sources for c_expert: "
                   "host (mj_kinematics per world), jax (mjx.kinematics in the jitted expert)")
    p.add_argument("--out", default="runs/bench", help="directory for sim.md / sim.jsonl")


def _csv(text: str, options=None, field="") -> list[str]:
    from arms_jax.plumbing.errors import ConfigError, did_you_mean
    items = [t.strip() for t in text.split(",") if t.strip()]
    for t in items:
        if options is not None and t not in options:
            raise ConfigError(f"{field}: expected a comma list of {', '.join(options)}, got {t!r}"
                              + did_you_mean(t, options))
    return items


def _budgets(text: str) -> list[tuple[int, int]]:
    """[(max_contact_points, max_geom_pairs)] from "64/16,0/0" (empty: the SimConfig defaults)."""
    from arms_jax.plumbing.errors import ConfigError
    from sim_mjx.config import SimConfig
    out = []
    for item in _csv(text):
        parts = item.split("/")
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            raise ConfigError(f"--contact-budget: expected a comma list of POINTS/PAIRS (ints >= 0, e.g. 64/16), "
                              f"got {item!r}")
        out.append((int(parts[0]), int(parts[1])))
    d = SimConfig()
    return out or [(d.max_contact_points, d.max_geom_pairs)]


def _tick_fn(env, column: str, scene, ticks: int):
    """A jitted (states, expert_states) -> same, advancing `ticks` ticks of the whole batch."""
    import jax
    import jax.numpy as jnp

    from sim_mjx import contacts, expert

    home = jnp.asarray(scene.home_qpos14, jnp.float32)
    cmds = expert.stack_commands(expert.command(0, expert.receptacle_target(scene, "bin"), cmd_id=1),
                                 expert.command(1, expert.receptacle_target(scene, "tray"), cmd_id=1))

    def one(s, es):
        if column in ("physics", "camera"):
            return env.step(s, home), es
        mm = env.model_for(s.info)
        action, es, info = expert.expert_step(scene, mm, s.pipeline_state, es, cmds)
        _, collide = contacts.plan_distance(scene, mm, s.pipeline_state, info["plan"], env.cfg)
        s = env.step(s, action)
        return s.replace(reward=collide.astype(jnp.float32)), es

    def run(s, es):
        return jax.lax.scan(lambda c, _: (jax.vmap(one)(*c), None), (s, es), None, length=ticks)[0]
    return jax.jit(run, donate_argnums=(0, 1))


def bench_layout(scene) -> list[tuple[int, int, tuple[float, float, float], tuple[float, ...]]]:
    """[(slot, class id, pos, quat)]: every slot's first class resting on the table, apart.

    Rows of four 14 cm apart in x (a lying capsule reaches 7.8 cm from its centre, a cup 4 cm), 9 cm
    apart in y (a slot and the one four on share a kind: two spheres or cups 8 cm across), in front of
    the receptacles (their front walls start at y 0.358; the second row reaches 0.35)."""
    from sim_mjx import objects
    xs, ys = (-0.21, -0.07, 0.07, 0.21), (0.22, 0.31, 0.13, 0.04)
    out = []
    for slot in range(scene.num_slots):
        cls = int(scene.slot_classes(slot)[0])
        c = objects.CLASSES[cls]
        out.append((slot, cls, (xs[slot % 4], ys[slot // 4], c.rest_half_height), c.rest_quat))
    return out


def _init(env, scene, batch: int):
    import jax

    from sim_mjx import expert

    def one(k):
        s = env.reset(k)
        for slot, cls, pos, quat in bench_layout(scene):
            s = env.place_object(s, slot, cls, pos, quat)
        return s, expert.expert_init(scene)
    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(0), batch))


def _prepare_jax(impl: str, column: str, batch: int, args, budget: tuple[int, int], jacobian: str = "auto",
                 solver: str = "Newton", cup_sides: int = 12):
    """(call, compile seconds): `call()` advances the variant's batch `args.ticks` ticks and blocks."""
    import jax

    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv

    cfg = SimConfig(num_envs=batch, impl=impl, num_slots=args.num_slots, camera=column in ("camera", "full"),
                    max_contact_points=budget[0], max_geom_pairs=budget[1], mjx_jacobian=jacobian,
                    solver=solver, cup_sides=cup_sides)
    env = DualArmEnv(cfg)
    fn = _tick_fn(env, column, env.scene, args.ticks)
    box = list(_init(env, env.scene, batch))
    t0 = time.perf_counter()
    box[:] = jax.block_until_ready(fn(*box))
    compile_s = time.perf_counter() - t0

    def call():
        box[:] = jax.block_until_ready(fn(*box))
    return call, compile_s


def _time_interleaved(calls: list, repeats: int) -> list[float]:
    """Best seconds per call of each of `calls`, timed in turn `repeats` rounds (a shared host's drift
    hits every variant alike) after one warm-up round."""
    from eval.bench.common import time_call
    best = [float("inf")] * len(calls)
    for r in range(repeats + 1):
        for i, call in enumerate(calls):
            secs = time_call(call, warmup=0, repeats=1)[0]
            if r:
                best[i] = min(best[i], secs)
    return best


def _time_mujoco_c(batch: int, nthread: int, args, cup_sides: int) -> dict:
    import mujoco
    import numpy as np
    from mujoco import rollout

    from eval.bench.common import time_call
    from sim_mjx.config import SimConfig
    from sim_mjx.scene import build_scene

    scene = build_scene(SimConfig(num_slots=args.num_slots, cup_sides=cup_sides))
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home_qpos()
    d.ctrl[:] = scene.home_qpos14
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, x0, spec)
    nstep = args.ticks * scene.substeps
    ctrl = np.tile(scene.home_qpos14, (batch, nstep, 1))
    x0 = np.tile(x0, (batch, 1))
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    with rollout.Rollout(nthread=nthread) as r:
        secs = min(time_call(lambda: r.rollout(m, datas, x0, ctrl), warmup=1, repeats=args.repeats))
    return {"impl": f"mujoco C, {nthread} thread{'s' if nthread > 1 else ''}", "column": "physics",
            "cup_sides": cup_sides,
            "batch": batch, "ticks_per_s": batch * args.ticks / secs, "ms_per_tick": 1e3 * secs / args.ticks,
            "compile_s": 0.0}


def _time_c_expert(batch: int, kinematics: str, args) -> list[dict]:
    """The C-backed env under the JAX expert, then mujoco.rollout alone on the same controls."""
    import statistics

    import numpy as np
    from mujoco import rollout

    from sim_mjx import cpu_env, expert
    from sim_mjx.config import SimConfig

    env = cpu_env.CpuDualArmEnv(SimConfig(num_envs=batch, num_slots=args.num_slots))
    sc = env.scene
    s0 = env.reset(np.zeros(2, np.uint32))
    for slot, cls, pos, quat in bench_layout(sc):                 # as _init
        s0 = env.place_object(s0, slot, cls, pos, quat)
    cmds = expert.stack_commands(expert.command(0, expert.receptacle_target(sc, "bin"), cmd_id=1),
                                 expert.command(1, expert.receptacle_target(sc, "tray"), cmd_id=1))
    t0 = time.perf_counter()
    cpu_env.run_expert_cpu(env, s0, cmds, 2, kinematics=kinematics)  # compiles the expert
    compile_s = time.perf_counter() - t0
    _, _, trace = cpu_env.run_expert_cpu(env, s0, cmds, args.ticks, kinematics=kinematics)
    # the same controls, open loop, in one mujoco.rollout call over the same worlds and threads
    ctrl = np.clip(trace["action"].astype(np.float64), sc.ctrl_low, sc.ctrl_high).transpose(1, 0, 2)
    ctrl = np.ascontiguousarray(np.repeat(ctrl, sc.substeps, axis=1))
    x0 = np.ascontiguousarray(s0.pipeline_state.state)
    secs, ref = [], []
    with rollout.Rollout(nthread=env.nthread) as r:
        r.rollout(env.models, env._datas, x0, ctrl)
        for _ in range(args.repeats):  # interleaved, so a shared machine's load drift hits both alike
            t0 = time.perf_counter()
            cpu_env.run_expert_cpu(env, s0, cmds, args.ticks, kinematics=kinematics)
            secs.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r.rollout(env.models, env._datas, x0, ctrl)
            ref.append(time.perf_counter() - t0)
    env.close()
    ours, alone = statistics.median(secs), statistics.median(ref)
    ratio = statistics.median([a / o for a, o in zip(ref, secs)])
    tps = lambda sec: batch * args.ticks / sec  # noqa: E731
    return [{"impl": f"mujoco C ({env.nthread} threads) + JAX expert, kinematics {kinematics}",
             "column": "c_expert", "batch": batch, "ticks_per_s": tps(ours), "ms_per_tick": 1e3 * ours / args.ticks,
             "compile_s": compile_s, "ratio": ratio},
            {"impl": f"mujoco.rollout alone ({env.nthread} threads), same controls", "column": "c_expert",
             "batch": batch, "ticks_per_s": tps(alone), "ms_per_tick": 1e3 * alone / args.ticks,
             "compile_s": 0.0, "ratio": 1.0}]


def run(args: argparse.Namespace) -> int:
    import jax

    from arms_jax.plumbing import compile_cache
    from eval.bench.common import add_speedups, int_list, write_results
    from sim_mjx.config import SimConfig
    compile_cache.enable()  # first compiles of the world take minutes on a small CPU
    columns = _csv(args.columns, COLUMNS, "--columns")
    impls = _csv(args.impl, ("jax", "warp"), "--impl")
    gpu = jax.devices()[0].platform == "gpu"
    batches = [int(b) for b in _csv(args.batch)] or ([1, 64, 512, 4096, 8192] if gpu else [1, 16, 64, 256])
    if not gpu:
        batches = [b for b in batches if b <= 256] or [256]  # shared CPU: cap the batch
    budgets = _budgets(args.contact_budget)
    jacobians = _csv(args.jacobian, ("auto", "dense", "sparse"), "--jacobian")
    solvers = _csv(args.solver, ("Newton", "CG"), "--solver") or [SimConfig().solver]
    sides = int_list(args.cup_sides, "--cup-sides") if args.cup_sides.strip() else [SimConfig().cup_sides]
    from arms_jax.plumbing.sections import check_section
    for n in sides:                        # a bad value is named now, not an error row after compiles
        check_section(SimConfig(cup_sides=n), "sim")
    rows = []
    for b in batches:
        for impl in impls:
            for col in [c for c in columns if c not in ("mujoco_c", "c_expert")]:
                variants, calls = [], []
                for bud, jac, sol, n in [(bud, jac, sol, n) for bud in budgets for jac in jacobians
                                         for sol in solvers for n in sides]:
                    row = {"impl": impl, "column": col, "batch": b, "budget": "%d/%d" % bud, "jacobian": jac,
                           "solver": sol, "cup_sides": n}
                    try:        # every variant compiled first, then timed in turn
                        call, compile_s = _prepare_jax(impl, col, b, args, bud, jac, sol, n)
                        variants.append({**row, "compile_s": compile_s})
                        calls.append(call)
                    except Exception as e:  # an impl missing here (e.g. warp without a GPU) is a row, not a crash
                        rows.append({**row, "error": f"{type(e).__name__}: {e}"[:120]})
                        print(rows[-1], flush=True)
                for row, secs in zip(variants, _time_interleaved(calls, args.repeats) if calls else []):
                    rows.append({**row, "ticks_per_s": b * args.ticks / secs, "ms_per_tick": 1e3 * secs / args.ticks})
                    print(rows[-1], flush=True)
                del calls                           # the variants' device buffers go before the next column
        if "mujoco_c" in columns:
            for n in sorted({os.cpu_count() or 1, 1}, reverse=True):
                for k in sides:
                    rows.append(_time_mujoco_c(b, n, args, k))
                    print(rows[-1], flush=True)
        if "c_expert" in columns:
            for kin in _csv(args.cpu_kinematics, ("host", "jax"), "--cpu-kinematics"):
                rows += _time_c_expert(b, kin, args)
                print(rows[-2], rows[-1], sep="\n", flush=True)
    # side by side: each MJX row against the first variant listed (impl, budget, layout, solver, cup)
    add_speedups([r for r in rows if r["impl"] in impls and r.get("ms_per_tick")], "ms_per_tick", ("column", "batch"))
    cols = ("impl", "column", "batch", "budget", "jacobian", "solver", "cup_sides", "ticks_per_s", "ms_per_tick",
            "compile_s", "speedup", "ratio", "error")
    rows = [{c: r.get(c, "") for c in cols} for r in rows]
    write_results(args.out, "sim", rows, header=f"ticks per call {args.ticks}, num_slots {args.num_slots}, "
                  "camera 64x64 (SimConfig defaults)\n")
    return 0

