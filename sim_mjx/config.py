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
