"""ModelConfig: the `model` section (networks' shapes) and its presets.

Owned by `models`; extend fields here, keep `PRESETS` complete.
"""
from __future__ import annotations

import dataclasses

from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Shapes of the vision head, backbone, action expert and context-module heads."""
    name: str = "tiny"
    width: int = ranged(64, lo=1)
    depth: int = ranged(2, lo=1)
    dtype: str = one_of("float32", ("float32", "bfloat16"))


PRESETS: dict[str, ModelConfig] = {
    "tiny": ModelConfig(name="tiny"),
    "small": ModelConfig(name="small", width=256, depth=6),
    "base": ModelConfig(name="base", width=768, depth=12),
    "pi05": ModelConfig(name="pi05", width=2048, depth=18),
}
