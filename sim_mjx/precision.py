"""Full float32 matmul precision for the world's math (physics, contact queries, IK, camera).

On Ampere and later GPUs (A100, H100, H200) JAX computes float32 dot products in
TF32 by default (a 10-bit mantissa). MJX's constraint solve, the forward
kinematics behind the contact queries and the expert's damped-least-squares IK
are float32 code that relies on float32 accuracy (MuJoCo Playground sets the
same precision globally). `physics` scopes it to the decorated function, so the
networks keep the precision their own config asks for. On CPU float32 dots are
exact already: nothing changes there.
"""
from __future__ import annotations

import functools

import jax


def physics(fn):
    """Decorator: trace `fn` with `jax.default_matmul_precision("highest")` (float32 dots stay float32)."""
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)
    return wrapped
