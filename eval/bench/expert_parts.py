"""Where the `expert` and `full` columns' time goes: each part of one tick, timed alone on the same states.

    python -m eval.bench expert_parts --batch 64 --num-slots 8

Parts, each a jitted vmap over the batch (one env's function, as in the rollout):
`physics` (env.step at the home pose), `expert` (expert_step: keyframes, IK,
plan), `plan_distance` (what the expert column adds per tick: forward
kinematics at the sim.contact_horizon plan poses, then every arm-arm pair at
each), `plan_kinematics` (the kinematics alone) and, per shape kind,
`pairs:seg_seg`, `pairs:seg_box`, `pairs:box_box` and `pairs:all` over
batch x horizon poses (the pair evaluations of one tick), `camera` (the head
camera's RGB-D + object-id frame: what the `full` column adds), and the physics
step itself:

* `step:STAGE`, MJX's stages (`physics_stages`): `position` (kinematics, centres
  of mass, inertia, the mass matrix's factor), `collision` (broad and narrow
  phase, the contact budget), `constraint` (the constraint rows), `dynamics`
  (transmission, velocity terms, actuation, the unconstrained acceleration),
  `solve` (the constraint solver), `integrate` (implicitfast); each timed on the
  data the stage before it leaves, so together they are about the `physics` row;
* `collide:TYPES`, `step:collision` by MJX collision group (one per pair of geom
  types, mesh and condim: its broad-phase cull to `sim.max_geom_pairs`, then its
  narrow phase), with the pairs it keeps of its candidates.

Both count `substeps` physics steps per tick. States are the sim bench's (every
slot filled, arms at home) after `--settle` physics ticks (objects resting on
the table, so the contacts are live), the plan the expert's first. `--parts`
times a subset, e.g. `--parts physics,step,collide`.
"""
from __future__ import annotations

import argparse

PART_KINDS = ("physics", "expert", "plan_distance", "plan_kinematics", "pairs", "camera", "step", "collide")
HELP = "a tick's parts: physics (and its MJX stages), expert step, plan kinematics, pair distances, camera"


def physics_stages():
    """[(name, fn(m, d) -> d)]: one MJX physics step (impl jax), stage by stage.

    Composed in order they are `mjx.step` for the implicitfast integrator the scene uses
    (tests/test_bench_parts.py checks it against mjx.step). MJX-internal functions, so the list
    follows the pinned mujoco-mjx's `forward.forward` / `forward.step`.
    """
    from mujoco.mjx._src import collision_driver, constraint, forward, sensor, smooth, solver

    def position(m, d):
        for f in (smooth.kinematics, smooth.com_pos, smooth.camlight, smooth.tendon, smooth.crb,
                  smooth.tendon_armature, smooth.factor_m):
            d = f(m, d)
        return d

    def dynamics(m, d):
        d = smooth.transmission(m, d)           # the tail of fwd_position
        for f in (sensor.sensor_pos, forward.fwd_velocity, sensor.sensor_vel, forward.fwd_actuation,
                  forward.fwd_acceleration):
            d = f(m, d)
        return d

    def solve(m, d):
        if d._impl.efc_J.size == 0:             # no constraint rows: as forward.forward
            return d.replace(qacc=d.qacc_smooth)
        return sensor.sensor_acc(m, solver.solve(m, d))

    return [("position", position), ("collision", collision_driver.collision), ("constraint", constraint.make_constraint),
            ("dynamics", dynamics), ("solve", solve), ("integrate", forward.implicit)]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", type=int, default=64, help="envs")
    p.add_argument("--num-slots", type=int, default=8, help="object slots (the eval world's 8)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--parts", default=",".join(PART_KINDS),
                   help=f"comma list of the part kinds to time: {', '.join(PART_KINDS)}")
    p.add_argument("--settle", type=int, default=5, help="physics ticks before timing (objects come to rest)")
    p.add_argument("--out", default="runs/bench")


def run(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp

    from arms_jax.plumbing import compile_cache
    from eval.bench.common import time_call, write_results
    from eval.bench.sim import _csv, _init
    from sim_mjx import camera, contacts, expert
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv

    wanted = set(_csv(args.parts, PART_KINDS, "--parts"))
    compile_cache.enable()
    env = DualArmEnv(SimConfig(num_envs=args.batch, num_slots=args.num_slots, camera=False))
    sc, h = env.scene, env.cfg.contact_horizon
    s, es = _init(env, sc, args.batch)
    home = jnp.asarray(sc.home_qpos14, jnp.float32)
    settle = jax.jit(jax.vmap(lambda s: jax.lax.fori_loop(0, args.settle, lambda _, s: env.step(s, home), s)))
    s = settle(s)
    cmds = expert.stack_commands(expert.command(0, expert.receptacle_target(sc, "bin"), cmd_id=1),
                                 expert.command(1, expert.receptacle_target(sc, "tray"), cmd_id=1))

    def expert_part(s, es):
        _, _, info = expert.expert_step(sc, env.model_for(s.info), s.pipeline_state, es, cmds)
        return info["plan"]

    parts = [("physics", jax.vmap(lambda s: env.step(s, home)), (s,))]
    size, tb = env.mjx_model.geom_size, contacts.pair_table(sc)
    counts = {k: len(getattr(tb, k)) for k in contacts.PAIR_KINDS}
    if wanted & {"expert", "plan_distance", "plan_kinematics", "pairs"}:
        plan = jax.jit(jax.vmap(expert_part))(s, es)
        poses = jax.jit(jax.vmap(lambda s, p: contacts._plan_poses(sc, env.model_for(s.info), s.pipeline_state, p, h)))
        xpos, xmat = poses(s, plan)
        xpos, xmat = xpos.reshape((-1,) + xpos.shape[2:]), xmat.reshape((-1,) + xmat.shape[2:])  # [B*H, ...]
        parts += [("expert", jax.vmap(expert_part), (s, es)),
                  ("plan_distance", jax.vmap(lambda s, p: contacts.plan_distance(sc, env.model_for(s.info),
                                                                                   s.pipeline_state, p, env.cfg)),
                   (s, plan)),
                  ("plan_kinematics", poses, (s, plan))]
        for k in [k for k in contacts.PAIR_KINDS if counts[k]]:
            f = lambda x, m, k=k: contacts.pair_distances_by_kind(sc, x, m, size, (k,))[k]  # noqa: E731
            parts.append((f"pairs:{k}", jax.vmap(f), (xpos, xmat)))
        parts.append(("pairs:all", jax.vmap(lambda x, m: contacts.pair_distances(sc, x, m, size)), (xpos, xmat)))
    parts.append(("camera", jax.vmap(lambda s: camera.render(sc, env.model_for(s.info), s.pipeline_state, env.cfg)),
                  (s,)))
    if wanted & {"step", "collide"}:
        parts += _stage_parts(env, s, home)

    rows = []
    parts = [p for p in parts if p[0].split(":")[0] in wanted]
    for name, fn, inputs, *pairs in parts:
        f = jax.jit(fn)
        jax.block_until_ready(f(*inputs))                                  # compile
        secs = min(time_call(lambda: jax.block_until_ready(f(*inputs)), warmup=1, repeats=args.repeats))
        kind = name.split(":")[-1]
        per_tick = sc.substeps if name.startswith(("step:", "collide:")) else 1   # once per physics step
        rows.append({"part": name, "batch": args.batch, "ms_per_tick": 1e3 * secs * per_tick,
                     "pairs_per_pose": "" if name.startswith("collide:") else
                     counts.get(kind, sum(counts.values()) if kind == "all" else ""),
                     "pairs_kept": pairs[0] if pairs else ""})
    total = {r["part"]: r["ms_per_tick"] for r in rows}
    stages = sum(r["ms_per_tick"] for r in rows if r["part"].startswith("step:"))
    if stages:
        rows.append({"part": "step:all stages", "batch": args.batch, "ms_per_tick": stages, "pairs_per_pose": "",
                     "pairs_kept": ""})
    column = sum(total.get(k, float("nan")) for k in ("physics", "expert", "plan_distance"))
    for r in rows:
        r["share_of_expert_column"] = ("" if r["part"] == "camera" else  # not in that column
                                       r["ms_per_tick"] / column)
        r["share_of_physics"] = (r["ms_per_tick"] / total.get("physics", float("nan"))
                                 if r["part"].startswith(("step:", "collide:", "physics")) else "")
    write_results(args.out, "expert_parts", rows,
                  header=f"One tick's parts at batch {args.batch}, {args.num_slots} slots, contact horizon {h}, "
                         f"after {args.settle} settling ticks; pairs:* over batch x horizon poses; step:* are "
                         f"MJX's stages of one physics step x {sc.substeps} substeps.\n")
    return 0


def collision_groups(m):
    """[(label, key, candidate pairs, pairs kept)]: MJX's collision groups of model `m` (impl jax).

    One group per collision function, mesh pair and condim (`collision_driver._geom_groups`); the
    label names the geom types (and the mesh for mesh geoms), e.g. "box-mesh:cup". Kept = what the
    broad-phase cull leaves (`max_geom_pairs`; plane and height-field groups are never culled)."""
    import mujoco
    from mujoco.mjx._src import collision_driver as cd

    cap = cd._numeric(m, "max_geom_pairs")
    out = []
    for key, pairs in cd._geom_groups(m).items():
        names = []
        for t, i in zip(key.types, key.data_ids):
            name = mujoco.mjtGeom(int(t)).name.removeprefix("mjGEOM_").lower()
            names.append(f"{name}:{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, int(i)) or i}" if i >= 0 else name)
        culled = cap > -1 and len(pairs) > cap and not set(key.types) & cd._GEOM_NO_BROADPHASE
        out.append(("-".join(names) + (f" (condim {key.condim})" if key.condim != 3 else ""), key, len(pairs),
                    cap if culled else len(pairs)))
    return out


def collide_group(m, d, key):
    """One collision group's work in `collision_driver.collision`: cull, then its narrow phase.

    -> (dist, pos, frame) of the group's contact slots."""
    import jax
    import jax.numpy as jnp
    from mujoco.mjx._src import collision_driver as cd

    contact = cd._contact_groups(m, d)[key]
    cap = cd._numeric(m, "max_geom_pairs")
    if cap > -1 and contact.geom.shape[0] > cap and not set(key.types) & cd._GEOM_NO_BROADPHASE:
        pos1, pos2 = d.geom_xpos[contact.geom.T]
        size1, size2 = m.geom_rbound[contact.geom.T]
        dist = jax.vmap(jnp.linalg.norm)(pos2 - pos1) - (size1 + size2)
        geom = contact.geom[jax.lax.top_k(-dist, k=cap)[1]]
    else:
        geom = contact.geom
    return cd._COLLISION_FUNC[key.types](m, d, key, geom)


def stage_inputs(env, s, action):
    """Per env, the MJX data each stage of the first physics step of `env.step(s, action)` starts from.

    s: a batched env State; action [14]. Returns ([data before stage i] for each stage, data after
    the last stage), batched; as env.step, under full float32 matmul precision.
    """
    import jax
    import jax.numpy as jnp

    from sim_mjx import precision

    @precision.physics
    def one(s):
        m = env.model_for(s.info)
        d = s.pipeline_state.replace(ctrl=jnp.clip(action.astype(jnp.float32), env._low, env._high))
        before = []
        for _, fn in physics_stages():
            before.append(d)
            d = fn(m, d)
        return before, d
    return jax.jit(jax.vmap(one))(s)


def _stage_parts(env, s, action):
    """[(f"step:{stage}", vmapped fn(info, d) -> d, (s.info, data before it))] for the timing loop.

    The env's model is rebuilt from its slot classes inside each (a few gathers, as env.step does
    once per tick): MJX needs the model's static fields concrete, so it is not an input."""
    import jax

    from sim_mjx import precision
    before, _ = stage_inputs(env, s, action)
    parts = [(f"step:{name}", jax.vmap(precision.physics(lambda info, d, fn=fn: fn(env.model_for(info), d))),
              (s.info, d)) for (name, fn), d in zip(physics_stages(), before)]
    d = before[[n for n, _ in physics_stages()].index("collision")]
    for label, key, n, kept in collision_groups(env.scene.model):
        fn = lambda info, d, key=key: collide_group(env.model_for(info), d, key)  # noqa: E731
        parts.append((f"collide:{label}", jax.vmap(precision.physics(fn)), (s.info, d), f"{kept} of {n}"))
    return parts
