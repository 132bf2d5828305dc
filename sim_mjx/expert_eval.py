"""Measure the scripted expert: single pick-and-place success per (object class, arm, receptacle).

    python -m sim_mjx.expert_eval --envs-per-cell 256 --out docs/expert_success.json

Every env places one object of its cell's class at a random pose (xy uniform in
a patch in front of the active arm, yaw uniform) in the class's rest
orientation, lets it settle, then commands that arm to put it into the
receptacle while the other arm idles. Success: after the command finished (a
completion event fired and the arm gave up nowhere), the object's centre lies
inside the receptacle's inner volume (xy within the inner half extents, below
the rim) and it is at rest (speed < 5 cm/s) at the last tick.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.rundir import atomic_write_json
from sim_mjx import expert as ex
from sim_mjx import objects
from sim_mjx.config import SimConfig
from sim_mjx.env import DualArmEnv

# object patch in front of each arm: x = arm base x + [-dx, dx], y in [y0, y1]
PATCH_DX, PATCH_Y = 0.08, (0.18, 0.30)
SETTLE_TICKS = 10
REST_SPEED = 0.05


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def make_episode(env: DualArmEnv, ticks: int, cfg: ex.ExpertConfig = ex.ExpertConfig()):
    """episode(key, class_id, slot, arm, target [3], target_axis [2]) -> dict of final facts (one env; vmap it)."""
    sc = env.scene
    table = objects.class_table()
    rest_quat, rest_h = jnp.asarray(table["rest_quat"]), jnp.asarray(table["rest_half_height"])
    arm_x = jnp.asarray([sc.model.body_pos[sc.model.body(f"{a}/base_link").id][0] for a in ("left", "right")])
    slot_body, slot_dof = jnp.asarray(sc.slot_body), jnp.asarray(sc.slot_dof_adr)

    def episode(key, class_id, slot, arm, target, target_axis):
        kxy, kyaw = jax.random.split(key)
        lo = jnp.array([arm_x[arm] - PATCH_DX, PATCH_Y[0]])
        hi = jnp.array([arm_x[arm] + PATCH_DX, PATCH_Y[1]])
        xy = jax.random.uniform(kxy, (2,), minval=lo, maxval=hi)
        yaw = jax.random.uniform(kyaw, (), maxval=2 * jnp.pi)
        quat = _quat_mul(jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]), rest_quat[class_id])
        st = env.reset(key)
        st = env.place_object(st, slot, class_id, jnp.concatenate([xy, rest_h[class_id][None] + 0.002]), quat)
        es = ex.expert_init(sc)
        mine = ex.command(slot, target, cmd_id=1, target_axis=target_axis)
        none = ex.command(0, jnp.zeros(3), cmd_id=-1, active=False)
        cmds = jax.tree_util.tree_map(lambda m, n: jnp.where((jnp.arange(2) == arm).reshape((2,) + (1,) * (m.ndim - 1)), m, n),
                                      jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), mine),
                                      jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), none))

        def tick(carry, t):
            st, es, events = carry
            go = dataclasses.replace(cmds, active=cmds.active & (t >= SETTLE_TICKS))
            action, es, info = ex.expert_step(sc, env.model_for(st.info), st.pipeline_state, es, go, cfg)
            st = env.step(st, action)
            return (st, es, events + info["event"]["valid"][arm].astype(jnp.int32)), None

        (st, es, events), _ = jax.lax.scan(tick, (st, es, jnp.zeros((), jnp.int32)), jnp.arange(ticks))
        d = st.pipeline_state
        pos = d.xpos[slot_body[slot]]
        vel = jax.lax.dynamic_slice(d.qvel, (slot_dof[slot],), (3,))
        return {"pos": pos, "speed": jnp.linalg.norm(vel), "events": events,
                "retries": es.arms.retries[arm], "aborted": es.arms.aborted[arm], "busy": es.arms.busy[arm],
                "nan": st.metrics["nan_resets"]}

    return episode


def inside(scene, name: str, pos: np.ndarray) -> np.ndarray:
    """bool [...]: centre inside receptacle `name`'s inner volume."""
    r = scene.receptacles[name]
    rim = r.pos[2] + r.half_size[2]
    return np.all(np.abs(pos[..., :2] - r.pos[:2]) < r.half_size[:2], -1) & (pos[..., 2] < rim) & (pos[..., 2] > 0)


def evaluate(classes, arms, receptacles, per_cell: int, ticks: int, seed: int, chunk: int, log=print,
             on_rows=None, sim: SimConfig = SimConfig()):
    """Run every (class, arm, receptacle) cell with `per_cell` envs; returns a list of row dicts.

    Envs run in jitted batches of `chunk` (rounded to whole cells); `on_rows(rows)` is called with the
    rows of the cells finished so far after each batch (so a long run leaves partial results).
    `sim`: the world (its slots must host every class asked for).
    """
    env = DualArmEnv(sim)
    sc = env.scene
    cells = [(c, a, r) for r in receptacles for a in arms for c in classes]
    cid = np.repeat([objects.class_id(c) for c, _, _ in cells], per_cell).astype(np.int32)
    slot = np.array([sc.slot_for_class(int(i))[0] for i in cid], np.int32)
    arm = np.repeat([("left", "right").index(a) for _, a, _ in cells], per_cell).astype(np.int32)
    tgt = np.repeat([ex.receptacle_target(sc, r) for _, _, r in cells], per_cell, axis=0)
    axis = np.repeat([np.asarray(ex.receptacle_command(sc, 0, r).target_axis) for _, _, r in cells], per_cell, 0)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(cid))
    run = jax.jit(jax.vmap(make_episode(env, ticks)))
    n = len(cid)
    chunk = min(max(chunk // per_cell, 1) * per_cell, n)
    outs, rows = [], []
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        idx = np.arange(s, e)
        if len(idx) < chunk:  # pad the last batch so the jitted shape stays the same
            idx = np.concatenate([idx, np.full(chunk - len(idx), idx[-1])])
        t0 = time.time()
        o = jax.device_get(run(keys[idx], cid[idx], slot[idx], arm[idx], tgt[idx], axis[idx]))
        outs.append({k: v[:e - s] for k, v in o.items()})
        log(f"envs {s}..{e} of {n}: {time.time() - t0:.1f} s")
        out = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
        for i in range(len(rows), e // per_cell):
            c, a, r = cells[i]
            sl = slice(i * per_cell, (i + 1) * per_cell)
            ok_in = inside(sc, r, out["pos"][sl])
            rest = out["speed"][sl] < REST_SPEED
            done = (out["events"][sl] >= 1) & ~out["aborted"][sl]
            succ = ok_in & rest & done
            rows.append({"class": c, "arm": a, "receptacle": r, "n": per_cell, "success": float(succ.mean()),
                         "released": float(done.mean()), "retried": float((out["retries"][sl] > 0).mean()),
                         "nan_resets": int(out["nan"][sl].sum())})
        if on_rows is not None:
            on_rows(rows)
    return rows


def table(rows) -> str:
    """Markdown table: one row per class, one column per (arm, receptacle)."""
    cols = sorted({(r["arm"], r["receptacle"]) for r in rows}, key=lambda x: (x[1], x[0]))
    by = {(r["class"], r["arm"], r["receptacle"]): r for r in rows}
    classes = list(dict.fromkeys(r["class"] for r in rows))
    head = "| class | " + " | ".join(f"{a} → {rc}" for a, rc in cols) + " |"
    lines = [head, "|---" * (len(cols) + 1) + "|"]
    for c in classes:
        lines.append(f"| {c} | " + " | ".join(f"{100 * by[(c, a, rc)]['success']:.1f}%" for a, rc in cols) + " |")
    n = sum(r["n"] for r in rows)
    tot = sum(r["success"] * r["n"] for r in rows) / n
    lines.append(f"| **all** ({n} episodes) | {100 * tot:.1f}% overall" + " |" * len(cols))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_mjx.expert_eval", description=__doc__.split("\n")[0])
    p.add_argument("--envs-per-cell", type=int, default=256)
    p.add_argument("--classes", nargs="*", default=list(objects.CLASS_NAMES))
    p.add_argument("--arms", nargs="*", default=["left", "right"], choices=["left", "right"])
    p.add_argument("--receptacles", nargs="*", default=["bin", "box"])
    p.add_argument("--ticks", type=int, default=340, help="control ticks per episode (settle + schedule + an early retry)")
    p.add_argument("--chunk", type=int, default=4352, help="envs per jitted batch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="", help="write the rows as JSON here")
    a = p.parse_args(argv)
    for c in a.classes:
        objects.class_id(c)
    t0 = time.time()

    def save(rows):
        if a.out:
            atomic_write_json(a.out, {"argv": sys.argv, "devices": str(jax.devices()), "rows": rows,
                                      "wall_s": time.time() - t0})

    rows = evaluate(a.classes, a.arms, a.receptacles, a.envs_per_cell, a.ticks, a.seed, a.chunk, on_rows=save)
    print(table(rows))
    print(f"devices {jax.devices()}, wall {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
