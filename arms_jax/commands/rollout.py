"""`arms rollout`: a batched MJX rollout that writes an MP4 of a few envs and a JSONL summary."""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

HELP = "run N envs for T ticks with a policy (expert|random|hold); write rollout.mp4 and summary.jsonl"

_PRIMITIVES = ("idle", "reach", "grasp", "lift", "transport", "place", "release", "retreat")  # sim_mjx.expert order


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--envs", type=int, default=4, help="number of parallel envs (divisible by the device count)")
    p.add_argument("--ticks", type=int, default=250, help="control ticks (50 Hz)")
    p.add_argument("--policy", default="random", help="expert | random | hold")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--video-envs", type=int, default=2, help="how many envs appear in the video")
    p.add_argument("--chunk", type=int, default=50, help="ticks per jitted scan chunk (progress granularity)")
    p.add_argument("--slots", type=int, default=None, help="object slots (default: sim.num_slots)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)


def _renderer(model, width: int, height: int):
    """A mujoco.Renderer (offscreen GL chosen by MUJOCO_GL, default egl), or None when GL fails here."""
    import mujoco
    try:
        return mujoco.Renderer(model, height, width)
    except Exception:  # noqa: BLE001 - any GL failure means: draw the top-down fallback instead
        return None


def _top_down(scene, m, data, width: int, height: int):
    """Fallback drawing without GL: a top-down orthographic projection of every collision geom."""
    import cv2
    import numpy as np
    img = np.full((height, width, 3), (184, 158, 128), np.uint8)  # table colour (RGB)
    scale = min(width / 1.3, height / 1.0)

    def px(x, y):
        return int(width / 2 + x * scale), int(height - (y + 0.15) * scale)
    for g in np.argsort(data.geom_xpos[:, 2]):
        if m.geom_type[g] == 0 or not (m.geom_contype[g] | m.geom_conaffinity[g]):
            continue
        pos, rgba = data.geom_xpos[g], m.geom_rgba[g]
        colour = tuple(int(255 * c) for c in rgba[:3])
        r = max(2, int(float(m.geom_rbound[g]) * scale * 0.7))
        cv2.circle(img, px(pos[0], pos[1]), r, colour, -1)
    return img


def _arm_distance(scene, m, data) -> float:
    """Min distance (m) between any left-arm and right-arm collision geom (MuJoCo C, 0.5 m cap)."""
    import mujoco
    best = 0.5
    fromto = __import__("numpy").zeros(6)
    for g1 in scene.arm_geoms[0]:
        for g2 in scene.arm_geoms[1]:
            best = min(best, mujoco.mj_geomDistance(m, data, int(g1), int(g2), 0.5, fromto))
    return best


def _set_slot_classes(scene, m, slot_class) -> None:
    """Give the MuJoCo C model one env's slot classes (size and colour; hull slots keep their mesh)."""
    from sim_mjx import objects
    for s, cid in enumerate(slot_class):
        c = objects.CLASSES[int(cid)]
        g = scene.slot_geom[s]
        if c.kind != "hull":
            m.geom_size[g] = c.size
        m.geom_rgba[g] = c.rgba


def _frames(scene, m, qpos_tb, class_tb, ticks0: int, prims_tb, width: int, height: int, renderer):
    """Yield one BGR frame per tick: the video envs side by side with overlays.

    m: a private copy of the scene's MjModel (slot classes are written into it per env)."""
    import cv2
    import mujoco
    import numpy as np
    d = mujoco.MjData(m)
    for t in range(qpos_tb.shape[0]):
        tiles = []
        for e in range(qpos_tb.shape[1]):
            _set_slot_classes(scene, m, class_tb[t, e])
            d.qpos[:] = qpos_tb[t, e]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)  # camera and light poses (not part of kinematics)
            if renderer is not None:
                renderer.update_scene(d, camera=scene.head_cam)
                img = renderer.render().copy()
            else:
                img = _top_down(scene, m, d, width, height)
            prim = [(_PRIMITIVES[p] if 0 <= p < len(_PRIMITIVES) else "-") for p in prims_tb[t, e]]
            lines = [f"env {e}  tick {ticks0 + t}", f"L: {prim[0]}  R: {prim[1]}",
                     f"arm-arm {_arm_distance(scene, m, d) * 100:.1f} cm"]
            for i, text in enumerate(lines):
                cv2.putText(img, text, (6, 16 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                            cv2.LINE_AA)
            tiles.append(img)
        yield cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_RGB2BGR)


def run(args: argparse.Namespace) -> int:
    import copy
    import dataclasses

    os.environ.setdefault("MUJOCO_GL", "egl")  # read when mujoco's GL context module first loads
    import cv2
    import jax
    import numpy as np

    from arms_jax.plumbing import compile_cache
    from arms_jax.plumbing.errors import ConfigError
    from arms_jax.plumbing.mesh import data_sharding, make_mesh, replicated
    from arms_jax.plumbing.metrics_log import JsonlWriter
    from arms_jax.plumbing.progress import bar
    from sim_mjx import rollout as ro
    from sim_mjx.config import PRESETS
    from sim_mjx.env import DualArmEnv

    compile_cache.enable()
    mesh = make_mesh()
    ro.check_envs(args.envs, mesh, "--envs")
    for name, v, lo, hi in (("--width", args.width, 16, 640), ("--height", args.height, 16, 480)):
        if not lo <= v <= hi:
            raise ConfigError(f"{name}: expected an int in [{lo}, {hi}] (offscreen buffer), got {v}")
    if args.ticks < 1:
        raise ConfigError(f"--ticks: expected a positive number of ticks, got {args.ticks}")
    base = args.cfg.sim if getattr(args, "cfg", None) is not None else PRESETS["tiny"]
    cfg = dataclasses.replace(base, num_envs=args.envs)
    if args.slots is not None:
        cfg = dataclasses.replace(cfg, num_slots=args.slots)
    env = DualArmEnv(cfg)
    policy = ro.make_policy(args.policy, env)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    rng = jax.random.PRNGKey(args.seed)
    states, pstates = ro.init_batch(env, policy, rng, args.envs)
    states, pstates = jax.device_put((states, pstates), data_sharding(mesh))
    rng = jax.device_put(rng, replicated(mesh))
    chunk = max(1, min(args.chunk, args.ticks))
    run_chunk = ro.chunk_fn(env, policy, chunk, mesh)
    n_video = max(0, min(args.video_envs, args.envs))
    draw_model = copy.deepcopy(env.scene.model)
    renderer = _renderer(draw_model, args.width, args.height) if n_video else None
    writer = None
    if n_video:
        writer = cv2.VideoWriter(str(out / "rollout.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                 round(1 / cfg.ctrl_dt), (args.width * n_video, args.height))
    n_chunks = -(-args.ticks // chunk)
    compile_s, step_s, nan_ticks = 0.0, 0.0, 0
    with bar(total=n_chunks * chunk, desc=f"rollout {args.policy}", unit="tick") as pb:
        for c in range(n_chunks):
            t0 = time.perf_counter()
            states, pstates, rng, tr = run_chunk(states, pstates, rng)
            jax.block_until_ready(tr)
            dt = time.perf_counter() - t0
            if c == 0:
                compile_s = dt
            else:
                step_s += dt
            nan_ticks += int(np.asarray(tr.nan_reset).sum())
            if writer is not None:
                keep = min(chunk, args.ticks - c * chunk)
                q = np.asarray(tr.qpos[:keep, :n_video], np.float64)
                prims = np.asarray(tr.primitive[:keep, :n_video])
                classes = np.asarray(tr.slot_class[:keep, :n_video])
                for frame in _frames(env.scene, draw_model, q, classes, c * chunk, prims, args.width, args.height, renderer):
                    writer.write(frame)
            pb.update(chunk)
    if writer is not None:
        writer.release()
    timed_ticks = (n_chunks - 1) * chunk
    summary = {
        "policy": args.policy, "envs": args.envs, "ticks": n_chunks * chunk, "chunk": chunk,
        "devices": int(mesh.devices.size), "slots": env.scene.num_slots, "impl": cfg.impl,
        "first_chunk_s": compile_s,
        "ticks_per_s": (timed_ticks / step_s) if step_s > 0 else None,
        "env_steps_per_s": (timed_ticks * args.envs / step_s) if step_s > 0 else None,
        "nan_resets": int(np.asarray(states.metrics["nan_resets"]).sum()), "nan_reset_ticks": nan_ticks,
        "video": str(out / "rollout.mp4") if n_video else None,
        "renderer": "mujoco" if renderer is not None else ("top_down" if n_video else None),
    }
    with JsonlWriter(out / "summary.jsonl") as w:
        w.write(summary)
    print(" ".join(f"{k}={v}" for k, v in summary.items()))
    return 0
