"""SimConfig (the `sim` section) and StreamConfig (the `stream` section), with presets.

Owned by `sim_mjx`; extend fields here, keep `PRESETS` complete.
"""
from __future__ import annotations

import dataclasses

from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """The batched dual-arm world: envs, physics backend, control rate, camera."""
    num_envs: int = ranged(8, lo=1)
    impl: str = one_of("jax", ("jax", "warp"))
    ctrl_dt: float = ranged(0.02, lo=0.0, lo_open=True)
    # Head camera (sim_mjx/camera.py): image size in pixels and vertical field of view in degrees.
    camera_width: int = ranged(64, lo=1, hi=1024)
    camera_height: int = ranged(64, lo=1, hi=1024)
    camera_fov: float = ranged(60.0, lo=0.0, hi=180.0, lo_open=True, hi_open=True)
    # Arm-arm contact queries (sim_mjx/contacts.py): collision label when the
    # signed distance is below contact_margin (metres); look-ahead ticks of the plan.
    contact_margin: float = ranged(0.01, lo=0.0)
    contact_horizon: int = ranged(10, lo=1)


@dataclasses.dataclass(frozen=True)
class StreamConfig:
    """The staged never-reset stream: length and event program."""
    ticks: int = ranged(1500, lo=1)


PRESETS: dict[str, SimConfig] = {
    "tiny": SimConfig(num_envs=4),
    "small": SimConfig(num_envs=256),
    "base": SimConfig(num_envs=1024),
    "pi05": SimConfig(num_envs=1024),
}

STREAM_PRESETS: dict[str, StreamConfig] = {
    "tiny": StreamConfig(ticks=600),
    "small": StreamConfig(),
    "base": StreamConfig(),
    "pi05": StreamConfig(),
}
