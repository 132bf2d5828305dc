"""3-vector algebra on component tuples, and reductions over short trailing axes.

A vector is a tuple (x, y, z) of same-shaped (broadcastable) arrays, a rotation a tuple of its
three rows. XLA lowers a sum, an einsum or a `jnp.stack` over a trailing axis of 3 to a small
reduce, dot or concatenate that does not fuse with its neighbours, so a [...,3] formulation
spends its time writing and re-reading small arrays; on component tuples every operation is
elementwise, and a whole geometric query fuses into a few loops. Same for the minimum over a
few candidates: a tree of elementwise minima instead of a reduce. On the CPU this (with the edge
selection) made the contact queries' box-box pairs 7.8x faster (docs/BENCHMARKS.md, "Contact
queries as elementwise code"). There is no dot product either, so no matmul precision (TF32 on a GPU) applies.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

Vec = tuple  # (x, y, z) arrays
Mat = tuple  # three rows, each a Vec


def split(x: jax.Array) -> Vec:
    """[...,3] -> (x, y, z) of [...]."""
    return x[..., 0], x[..., 1], x[..., 2]


def split_mat(m: jax.Array) -> Mat:
    """[...,3,3] -> its rows, each (x, y, z) of [...]."""
    return tuple(split(m[..., i, :]) for i in range(3))


def join(v: Vec) -> jax.Array:
    """(x, y, z) -> [...,3]."""
    return jnp.stack(jnp.broadcast_arrays(*v), -1)


def lift(v: Vec, f: Callable) -> Vec:
    """f applied to each component (e.g. to add an axis)."""
    return tuple(f(c) for c in v)


def add(u: Vec, v: Vec) -> Vec:
    return tuple(a + b for a, b in zip(u, v))


def sub(u: Vec, v: Vec) -> Vec:
    return tuple(a - b for a, b in zip(u, v))


def scale(u: Vec, s) -> Vec:
    """u * s for a scalar array s broadcasting against the components."""
    return tuple(a * s for a in u)


def dot(u: Vec, v: Vec) -> jax.Array:
    """u . v."""
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def norm(u: Vec) -> jax.Array:
    """|u|."""
    return jnp.sqrt(dot(u, u))


def rotate(m: Mat, v: Vec) -> Vec:
    """m @ v (a local vector into the world frame of rotation m)."""
    return tuple(dot(row, v) for row in m)


def unrotate(m: Mat, v: Vec) -> Vec:
    """m^T @ v (a world vector into the frame of rotation m)."""
    return tuple(m[0][i] * v[0] + m[1][i] * v[1] + m[2][i] * v[2] for i in range(3))


def _tree(op: Callable, x: jax.Array, n: int) -> jax.Array:
    """Reduce the last n axes of x with the binary `op` as a balanced tree over its entries (one
    slice each: ranges of the axis instead fuse worse and run several times slower on the CPU)."""
    x = x.reshape(x.shape[:x.ndim - n] + (-1,))
    parts = [x[..., i] for i in range(x.shape[-1])]
    while len(parts) > 1:
        parts = [op(parts[i], parts[i + 1]) if i + 1 < len(parts) else parts[i] for i in range(0, len(parts), 2)]
    return parts[0]


def min_last(x: jax.Array, n: int = 1) -> jax.Array:
    """Minimum over the last n (short) axes: [..., *k] -> [...]."""
    return _tree(jnp.minimum, x, n)


def max_last(x: jax.Array, n: int = 1) -> jax.Array:
    """Maximum over the last n (short) axes: [..., *k] -> [...]."""
    return _tree(jnp.maximum, x, n)
