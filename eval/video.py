"""MP4s of chosen evaluation episodes with overlays: gate, embodied-state sentence, memory, arm–arm distance.

An episode is re-run (it is deterministic by its (family, index) seed) with the
joint state recorded, then drawn with the head camera (sim_mjx.camera, the
same ray caster the policy sees) at `VIDEO_FPS`, upscaled, with text:

* gate: which instruction's trigger is on (the policy's gate, or the oracle's label);
* state: each arm's executed primitive and the collision flag;
* memory: the robot's completed actions so far (what its memory is written with);
* arm–arm: the minimum signed distance between the arms (cm).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from eval import online
from eval.rollout_log import PRIMITIVES, RECEPTACLES, derive_served_actions
from eval.metrics import ticks as to_ticks
from sim_mjx import camera, streams
from mujoco import mjx  # after sim_mjx, which imports it without the Warp notice

VIDEO_FPS = 10
FRAME_W, FRAME_H, SCALE = 160, 120, 4


def _with_pose(agent: online.Agent) -> online.Agent:
    """The agent, additionally recording qpos and slot classes each tick."""
    def tick(env, params, states, astates, programs, extra):
        s, a, f, info = agent.tick(env, params, states, astates, programs, extra)
        return s, a, f, {**info, "qpos": s.pipeline_state.qpos, "slot_class": s.info["slot_class"]}
    return dataclasses.replace(agent, tick=tick, record=agent.record + ("qpos", "slot_class"))


def _frames(env, qpos: np.ndarray, slot_class: np.ndarray) -> np.ndarray:
    """rgb u8[T, H, W, 3] head-camera frames of one episode's poses."""
    cfg = dataclasses.replace(env.cfg, camera_width=FRAME_W, camera_height=FRAME_H, impl="jax")
    base = env.reset(jax.random.PRNGKey(0)).pipeline_state

    @jax.jit
    def draw(q, cls):
        model = env.model_for({"slot_class": cls})
        d = mjx.kinematics(model, base.replace(qpos=q))
        return camera.render(env.scene, model, d, cfg)[0]
    return np.stack([np.asarray(draw(jnp.asarray(q), jnp.asarray(c))) for q, c in zip(qpos, slot_class)])


def _text_lines(t: int, rec: dict, served, names: dict, gate_key: str) -> list[str]:
    gate = np.flatnonzero(rec[gate_key][t]) + 1
    prim = [PRIMITIVES[int(p)] if 0 <= int(p) < len(PRIMITIVES) else "-" for p in rec["primitive"][t]]
    coll = bool(rec["collision"][t]) if "collision" in rec else False
    done = [a for a in served if a.end <= t and a.destination >= 0]
    mem = "; ".join(f"{'LR'[a.arm]} {names.get(a.obj_id, a.obj_id)}->{RECEPTACLES[a.destination]}"
                    for a in done[-3:]) or "(empty)"
    return [f"t={t / 50:.1f}s  gate on: {', '.join(map(str, gate)) or 'none'}",
            f"state: L {prim[0]}, R {prim[1]}, {'COLLISION RISK' if coll else 'path clear'}",
            f"memory: {mem}", f"arm-arm {rec['min_dist'][t] * 100:.1f} cm"]


def _overlaid(img: np.ndarray, text: Sequence[str]) -> np.ndarray:
    """One RGB frame [H, W, 3] upscaled by SCALE with its overlay lines, as BGR (OpenCV's order)."""
    import cv2
    h, w = img.shape[0] * SCALE, img.shape[1] * SCALE
    big = cv2.cvtColor(cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST), cv2.COLOR_RGB2BGR)
    for i, s in enumerate(text):
        cv2.putText(big, s, (8, 20 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return big


def write_mp4(path: Path, frames: np.ndarray, lines: Sequence[Sequence[str]]) -> Path:
    """Write frames [T, H, W, 3] (RGB) upscaled with one overlay block per frame."""
    import cv2
    h, w = frames.shape[1] * SCALE, frames.shape[2] * SCALE
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), VIDEO_FPS, (w, h))
    for img, text in zip(frames, lines):
        vw.write(_overlaid(img, text))
    vw.release()
    return path


def write_frame_grid(path: Path, frames: np.ndarray, lines: Sequence[Sequence[str]], n: int = 8,
                     cols: int = 4) -> Path:
    """A PNG of n frames evenly spaced over frames [T, H, W, 3], with their overlays, `cols` per row
    (the video at a glance, for a README or a report)."""
    import cv2

    from arms_jax.plumbing.rundir import atomic_write_bytes
    pick = np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int))
    tiles = [_overlaid(frames[i], lines[i]) for i in pick]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % cols)
    grid = np.concatenate([np.concatenate(tiles[r:r + cols], axis=1) for r in range(0, len(tiles), cols)], axis=0)
    ok, png = cv2.imencode(".png", grid)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    return atomic_write_bytes(path, png.tobytes())


def family_videos(out_dir, env, comp, cfg, *, agent: online.Agent, results_row: str, ticks: int,
                  families: Sequence[str] = streams.FAMILIES) -> list[str]:
    """One MP4 per family (episode 0 of each) of `agent`, and beside each a PNG grid of 8 of its
    frames (`write_frame_grid`); returns the MP4 paths."""
    plan = [(online.FAMILY_INDEX[f], 0) for f in families]
    programs, keys = online.compose_episodes(comp, cfg.seed, [p[0] for p in plan], [p[1] for p in plan])
    run = online.rollout(env, _with_pose(agent), programs, keys, ticks, split=cfg.split, desc="video")
    stride = max(1, int(round(1.0 / (VIDEO_FPS * env.cfg.ctrl_dt))))
    settle = to_ticks(cfg.settle_s, env.cfg.ctrl_dt)
    gate_key = "gate_on" if "gate_on" in run.records else "trigger"
    paths = []
    for i, fam in enumerate(families):
        f = jax.tree.map(lambda x: x[i], run.facts)
        served = derive_served_actions(f.slot_obj, f.containment, f.held_by, settle)
        p = jax.tree.map(lambda x: x[i], run.programs)
        names = {int(p.ev_obj[e]): f"#{int(p.ev_obj[e])}" for e in np.flatnonzero(p.ev_valid)}
        rec = {k: v[i] for k, v in run.records.items()}
        rec["min_dist"], rec["primitive"] = f.min_dist, f.primitive
        ts = range(0, ticks, stride)
        frames = _frames(env, rec["qpos"][::stride], rec["slot_class"][::stride])
        lines = [_text_lines(t, rec, served, names, gate_key) for t in ts]
        name = f"{results_row.split(' ')[0].lower()}_family_{fam}.mp4".replace("/", "_")
        paths.append(str(write_mp4(Path(out_dir) / name, frames, lines)))
        write_frame_grid((Path(out_dir) / name).with_suffix(".png"), frames, lines)
    return paths
