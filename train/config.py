"""DataConfig (the `data` section) and TrainConfig (the `train` section), with presets.

Owned by `train`; extend fields here, keep `PRESETS` complete.
"""
from __future__ import annotations

import dataclasses

from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The ARMS dataset on disk and its loader."""
    streams: int = ranged(16, lo=1)
    val_fraction: float = ranged(0.1, lo=0.0, hi=1.0, hi_open=True)
    jpeg_quality: int = ranged(90, lo=1, hi=100)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and the run loop."""
    steps: int = ranged(1000, lo=0)
    batch_size: int = ranged(32, lo=1)
    lr: float = ranged(2.5e-5, lo=0.0, lo_open=True)
    seed: int = 0
    schedule: str = one_of("warmup_cosine", ("warmup_cosine", "linear", "constant"))


PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(steps=200, batch_size=8, lr=1e-3),
    "small": TrainConfig(steps=5000, batch_size=64, lr=3e-4),
    "base": TrainConfig(steps=20000, batch_size=128, lr=1e-4),
    "pi05": TrainConfig(steps=30000, batch_size=32, lr=2.5e-5),
}

DATA_PRESETS: dict[str, DataConfig] = {
    "tiny": DataConfig(streams=8),
    "small": DataConfig(streams=200),
    "base": DataConfig(streams=1000),
    "pi05": DataConfig(streams=1000),
}
