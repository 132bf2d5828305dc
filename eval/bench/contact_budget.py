"""How much of the MJX contact budget real oracle episodes use (the evidence behind the defaults).

The Online protocol's episodes (families A-D, held-out paraphrases, seed 0)
run by the oracle in the world WITHOUT a budget (every contact slot, every
candidate pair), and per tick:
* the active contacts (dist < 0): `sim.max_contact_points` must stay above
  their maximum, or the deepest-K cut drops some;
* per collision function (geom-type pair), the rank by bounding-sphere
  distance of every pair that is actually touching: MJX's `max_geom_pairs`
  cull keeps the nearest K pairs of each function, so K must exceed the
  largest rank seen, or a touching pair would be culled.
Reads MJX's own pair grouping (`collision_driver._geom_groups`, a private
name), and checks its contact order against the contacts MJX returns.
"""
from __future__ import annotations

import argparse
import time

HELP = "contacts used by oracle episodes without a budget: active contacts, rank of touching pairs"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=2, help="episodes per family (B = 4 x this, one batch)")
    p.add_argument("--first", type=int, default=0, help="first episode index per family")
    p.add_argument("--ticks", type=int, default=1300, help="ticks per episode (the Online protocol's 1300; "
                   "fewer: the episodes' first ticks)")
    p.add_argument("--num-slots", type=int, default=8, help="object slots (the eval world's 8)")
    p.add_argument("--out", default="runs/bench")


def _groups(m):
    """(per-contact group index, per-contact pair index within its group, [pairs [P_g, 2]], names, exempt)."""
    import mujoco
    import numpy as np
    from mujoco.mjx._src import collision_driver as cd

    c_group, c_pair, c_geom, pairs, names, exempt = [], [], [], [], [], []
    for gi, (key, ids) in enumerate(cd._geom_groups(m).items()):
        ids = np.array(ids)
        ncon = cd._COLLISION_FUNC[key.types].ncon
        for j, (g1, g2, _) in enumerate(ids):
            c_group += [gi] * ncon
            c_pair += [j] * ncon
            c_geom += [(g1, g2)] * ncon
        pairs.append(ids[:, :2])
        names.append("-".join(mujoco.mjtGeom(int(t)).name[len("mjGEOM_"):].lower() for t in key.types))
        exempt.append(bool(set(key.types) & cd._GEOM_NO_BROADPHASE))   # planes: never culled
    return np.array(c_group), np.array(c_pair), np.array(c_geom), pairs, names, np.array(exempt)


def run(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from arms_jax.plumbing import compile_cache
    from arms_jax.plumbing.errors import SimError
    from eval import online
    from eval.bench.common import write_results
    from sim_mjx import oracle, streams
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    compile_cache.enable()

    default = SimConfig()
    env = DualArmEnv(SimConfig(num_slots=args.num_slots, camera=False, max_contact_points=0, max_geom_pairs=0))
    c_group, c_pair, c_geom, pairs, names, exempt = _groups(env.scene.model)
    probe = jax.jit(env.step)(env.reset(jax.random.PRNGKey(0)), jnp.asarray(env.scene.home_qpos14, jnp.float32))
    if not (np.asarray(probe.pipeline_state._impl.contact.geom) == c_geom).all():
        raise SimError("bench contact_budget: MJX's contact order differs from its pair groups (mujoco-mjx changed?)")
    G, L = len(pairs), max(len(p) for p in pairs)
    pair_idx = jnp.asarray(np.stack([np.pad(p, ((0, L - len(p)), (0, 0))) for p in pairs]))   # [G, L, 2]
    valid = jnp.asarray(np.stack([np.arange(L) < len(p) for p in pairs]))                       # [G, L]
    rbound = jnp.asarray(env.scene.model.geom_rbound)
    cg, cp, ex = jnp.asarray(c_group), jnp.asarray(c_pair), jnp.asarray(exempt)

    def ranks(data):
        """[C] rank (0 = nearest) of each contact's pair by bounding-sphere distance within its group."""
        a, b = pair_idx[..., 0], pair_idx[..., 1]
        d = jnp.linalg.norm(data.geom_xpos[b] - data.geom_xpos[a], axis=-1) - rbound[a] - rbound[b]
        d = jnp.where(valid, d, jnp.inf)
        return jnp.argsort(jnp.argsort(d, axis=1), axis=1)[cg, cp]

    comp = online.composer_for(env, max(args.ticks, 5 * streams.Composer.skill_ticks))  # a shorter run: a prefix
    fams = [f for i in range(args.episodes) for f in range(4)]
    idx = [args.first + i for i in range(args.episodes) for _ in range(4)]
    programs, keys = online.compose_episodes(comp, 0, fams, idx)
    ocfg = oracle.OracleConfig()

    def one(program, key):
        s, o = oracle.start(env, key)

        def tick(carry, _):
            s, o, _rec = oracle.tick(env, ocfg, *carry, program)
            touch = s.pipeline_state._impl.contact.dist < 0
            rk = jnp.where(touch & ~ex[cg], ranks(s.pipeline_state), -1)
            return (s, o), (jnp.sum(touch), jax.ops.segment_max(rk, cg, num_segments=G),
                            jax.ops.segment_sum(touch.astype(jnp.int32), cg, num_segments=G))
        return jax.lax.scan(tick, (s, o), None, length=args.ticks)[1]

    t0 = time.perf_counter()
    active, rank, touching = map(np.asarray, jax.block_until_ready(jax.jit(jax.vmap(one))(programs, keys)))
    secs = time.perf_counter() - t0
    rows = [{"group": "all contacts", "pairs": int(sum(len(p) for p in pairs)), "contact_slots": int(len(c_group)),
             "max_active": int(active.max()), "mean_active": round(float(active.mean()), 2),
             "max_touching_rank": "", "budget": f"max_contact_points {default.max_contact_points}"}]
    for g in range(G):
        rows.append({"group": names[g], "pairs": len(pairs[g]), "contact_slots": int((c_group == g).sum()),
                     "max_active": int(touching[:, :, g].max()), "mean_active": "",
                     "max_touching_rank": "never culled" if exempt[g] else int(rank[:, :, g].max()),
                     "budget": "" if exempt[g] else f"max_geom_pairs {default.max_geom_pairs}"})
    write_results(args.out, "contact_budget", rows,
                  header=f"{len(fams)} oracle episodes (families A-D, indices {args.first}..{args.first + args.episodes - 1}), "
                         f"{args.ticks} ticks, {args.num_slots} slots, no budget; {secs:.0f} s incl. compile. "
                         "max_touching_rank -1: no pair of that function touched.\n")
    return 0
