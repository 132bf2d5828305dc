"""Parameter counts and shapes of a config, via jax.eval_shape (nothing is allocated)."""
from __future__ import annotations

import math

import jax

from models import arms_model
from models.config import ModelConfig

# Subtrees that exist in openpi's pi0.5 (the rest are the ARMS context heads).
OPENPI_SUBTREES = ("vit", "llm", "embed", "action_in", "action_out", "time_mlp")


def param_shapes(cfg: ModelConfig):
    """The params pytree of `cfg` with jax.ShapeDtypeStruct leaves."""
    return jax.eval_shape(lambda k: arms_model.init(k, cfg), jax.random.key(0))


def _size(tree) -> int:
    return sum(math.prod(x.shape) for x in jax.tree.leaves(tree))


def count_params(cfg: ModelConfig) -> dict[str, int]:
    """Parameters per top-level subtree (arms_model.SUBTREES) plus "total"."""
    shapes = param_shapes(cfg)
    out = {name: _size(shapes[name]) for name in arms_model.SUBTREES}
    out["total"] = sum(out.values())
    return out
