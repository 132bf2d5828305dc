"""Synthetic `StreamRecord`s with the documented shapes, for tests and the loader benchmark.

The frames are smooth scenes (gradient background, moving coloured discs) so that
JPEG sizes and decode times resemble rendered camera frames rather than noise.
"""
from __future__ import annotations

import numpy as np

from train.mcap_io import NUM_JOINTS, StreamRecord

FAMILIES = ("A", "B", "C", "D")
VERBS = ("stow", "place", "pick")


def synthetic_record(stream_id: str, *, seed: int = 0, ticks: int = 50, height: int = 32, width: int = 32,
                     guards: int = 3, depth: bool = False, seg: bool = False,
                     family: str | None = None) -> StreamRecord:
    """A plausible stream of `ticks` ticks: rgb u8[T,H,W,3], proprio/action f32[T,14], labels
    trigger bool[T,G], primitive i32[T,2], collision bool[T], min_dist f32[T],
    recall_target i32[T], priority i32[T,G]; a few instructions and events."""
    rng = np.random.default_rng(seed)
    T, H, W = ticks, height, width
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    base = np.stack([xx / W * 120 + 60, yy / H * 100 + 80, np.full_like(xx, 140)], -1)
    rgb = np.empty((T, H, W, 3), np.uint8)
    centers = rng.uniform(0.2, 0.8, (3, 2)) * (H, W)
    vel = rng.normal(0, 0.01, (3, 2)) * (H, W)
    colors = rng.uniform(0, 255, (3, 3))
    for t in range(T):
        img = base.copy()
        for c, v, col in zip(centers, vel, colors):
            cy, cx = c + v * t
            img[(yy - cy) ** 2 + (xx - cx) ** 2 < (0.12 * min(H, W)) ** 2] = col
        rgb[t] = np.clip(img, 0, 255).astype(np.uint8)
    proprio = np.cumsum(rng.normal(0, 0.02, (T, NUM_JOINTS)), 0).astype(np.float32)
    action = (proprio + rng.normal(0, 0.01, (T, NUM_JOINTS))).astype(np.float32)
    G = guards
    trigger = np.zeros((T, G), bool)
    fire = rng.integers(0, T, G)
    for g in range(G):
        trigger[fire[g]:min(T, fire[g] + 5), g] = True
    labels = {
        "trigger": trigger,
        "primitive": rng.integers(0, 8, (T, 2)).astype(np.int32),
        "collision": rng.random(T) < 0.1,
        "min_dist": rng.uniform(0.0, 0.5, T).astype(np.float32),
        "recall_target": np.where(rng.random(T) < 0.2, rng.integers(0, 10, T), -1).astype(np.int32),
        "priority": np.tile(rng.permutation(G).astype(np.int32), (T, 1)),
    }
    instructions = [{"tick": 0, "kind": "foreground", "text": "clear the cups into the box"}]
    for g in range(G):
        instructions.append({"tick": int(rng.integers(0, max(1, T // 2))), "kind": "guard",
                             "text": f"whenever a fruit of kind {g} appears, stow it in the bin",
                             "guard_id": g, "priority": int(labels["priority"][0, g])})
    instructions.append({"tick": int(T * 3 // 4), "kind": "recall", "text": "put the second one you stowed in the box"})
    instructions.sort(key=lambda d: d["tick"])
    events = [{"verb": VERBS[i % len(VERBS)], "arm": int(i % 2), "obj_id": int(10 + i),
               "obj_class": ("banana", "cup", "carrot")[i % 3], "tick": int(t)}
              for i, t in enumerate(sorted(rng.integers(0, T, 4)))]
    fam = family or FAMILIES[seed % len(FAMILIES)]
    meta = {"stream_id": stream_id, "family": fam, "seed": int(seed),
            "config": {"ticks": T, "height": H, "width": W, "guards": G}, "code_version": "test"}
    dep = rng.uniform(0.3, 2.0, (T, H, W)).astype(np.float16) if depth else None
    sg = rng.integers(-6, 8, (T, H, W)).astype(np.int16) if seg else None
    return StreamRecord(rgb=rgb, proprio=proprio, action=action, instructions=instructions, labels=labels,
                        events=events, meta=meta, depth=dep, seg=sg)
