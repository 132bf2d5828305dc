"""EvalConfig (the `eval` section) with presets.

Owned by `eval`; extend fields here, keep `PRESETS` complete.
"""
from __future__ import annotations

import dataclasses

from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The Online and Probe protocols."""
    episodes_per_family: int = ranged(150, lo=1)
    split: str = one_of("heldout", ("train", "heldout"))
    seed: int = 0


PRESETS: dict[str, EvalConfig] = {
    "tiny": EvalConfig(episodes_per_family=4),
    "small": EvalConfig(),
    "base": EvalConfig(),
    "pi05": EvalConfig(),
}
