"""Hand-built rollout logs for the metric tests: write what happened tick by tick."""
from __future__ import annotations

import numpy as np

from eval.rollout_log import EpisodeSpec, ObjectInfo, from_arrays

BIN, BOX, TRAY = 0, 1, 2
LEFT, RIGHT = 0, 1

# obj_id -> class; slot i holds OBJECTS[i] for the whole episode
OBJECTS = (ObjectInfo(1, "cup"), ObjectInfo(2, "cup"), ObjectInfo(3, "banana"),
           ObjectInfo(4, "banana"), ObjectInfo(5, "carrot"))
SLOT = {o.obj_id: i for i, o in enumerate(OBJECTS)}


class Scene:
    """Per-tick arrays with quiet defaults (arms far apart and still, nothing held or stowed)."""

    def __init__(self, T: int = 1000):
        S = len(OBJECTS)
        self.T = T
        self.arm_distance = np.full(T, 0.5, np.float32)
        self.arm_speed = np.zeros((T, 2), np.float32)
        self.primitive = np.zeros((T, 2), np.int8)
        self.containment = np.full((T, S), -1, np.int8)
        self.held_by = np.full((T, S), -1, np.int8)

    def stow(self, arm: int, obj: int, start: int, release: int, dest: int, lands: int,
             until: int | None = None) -> "Scene":
        """Hold `obj` in `arm` over [start, release), then it is in `dest` from `lands` to `until`."""
        s = SLOT[obj]
        self.held_by[start:release, s] = arm
        self.containment[start:lands, s] = -1        # lifted out of wherever it was, falling until it lands
        if dest >= 0:
            self.containment[lands:until, s] = dest
        return self

    def move_arm(self, arm: int, a: int, b: int, speed: float = 0.2) -> "Scene":
        """Arm moves over ticks [a, b)."""
        self.arm_speed[a:b, arm] = speed
        return self

    def log(self, family: str = "A", *, foreground=None, guards=(), recalls=(), claims=None,
            memory_tick=None, settle_ticks: int = 25, episode: int = 0):
        spec = EpisodeSpec(family=family, episode=episode, objects=OBJECTS, foreground=foreground,
                           guards=tuple(guards), recalls=tuple(recalls))
        return from_arrays(spec, arm_distance=self.arm_distance, arm_speed=self.arm_speed,
                           primitive=self.primitive, slot_obj=np.array([o.obj_id for o in OBJECTS]),
                           containment=self.containment, held_by=self.held_by,
                           settle_ticks=settle_ticks, claims=claims, memory_tick=memory_tick)
