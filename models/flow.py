"""Flow matching on action chunks (pi0 convention: t = 1 is noise, t = 0 is data).

    x_t = t * noise + (1 - t) * a,    u = d x_t / dt = noise - a,
    t ~ Beta(1.5, 1) * 0.999 + 0.001  (more weight near the noisy end).

Sampling integrates dx/dt = v(x, t) from t = 1 to t = 0 with N Euler steps
(dt = -1/N). These functions are model-agnostic: `models.arms_model` supplies
the velocity network.
"""
from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp


def sample_time(key: jax.Array, shape: tuple[int, ...] = (), dtype=jnp.float32) -> jax.Array:
    """t ~ Beta(1.5, 1) * 0.999 + 0.001 of `shape`."""
    return jax.random.beta(key, 1.5, 1.0, shape, dtype) * 0.999 + 0.001


def interpolate(actions: jax.Array, noise: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(x_t, u): the noisy point and the target velocity for data `actions` (same shape as noise)."""
    return t * noise + (1.0 - t) * actions, noise - actions


def pad_actions(actions: jax.Array, pad_dim: int) -> jax.Array:
    """[H, d] -> [H, pad_dim], zero-padded on the last axis."""
    d = actions.shape[-1]
    if d > pad_dim:
        raise ValueError(f"actions: expected at most {pad_dim} dims (model.action_pad_dim), got {d}")
    return jnp.pad(actions, [(0, 0)] * (actions.ndim - 1) + [(0, pad_dim - d)])


def masked_mse(pred: jax.Array, target: jax.Array, weight: jax.Array) -> jax.Array:
    """Mean of (pred - target)^2 over entries with weight > 0 (weight broadcasts to pred)."""
    acc = jnp.promote_types(pred.dtype, jnp.float32)
    w = jnp.broadcast_to(weight, pred.shape).astype(acc)
    err = jnp.square(pred.astype(acc) - target.astype(acc))
    return (err * w).sum() / jnp.maximum(w.sum(), 1.0)


def loss_weight(horizon: int, action_dim: int, pad_dim: int, action_valid: Optional[jax.Array] = None
                ) -> jax.Array:
    """[H, pad_dim] weights: 1 on real action dims of valid steps, 0 on padding.

    action_valid: None (all valid), [H] per step, or [H, action_dim] per entry
    (e.g. an arm whose targets are unknown).
    """
    w = jnp.ones((horizon, action_dim), jnp.float32)
    if action_valid is not None:
        av = action_valid.astype(jnp.float32)
        w = w * (av[:, None] if av.ndim == 1 else av)
    return pad_actions(w, pad_dim)


def euler_sample(velocity: Callable[[jax.Array, jax.Array], jax.Array], noise: jax.Array,
                 num_steps: int) -> jax.Array:
    """Integrate x from t = 1 (x = noise) to t = 0 with `num_steps` Euler steps of dt = -1/num_steps.

    velocity(x, t) -> dx/dt with t a scalar of x's dtype. Returns x at t = 0.
    """
    dt = -1.0 / num_steps

    def step(i, x):
        t = (1.0 + i * dt).astype(x.dtype)
        return x + dt * velocity(x, t).astype(x.dtype)
    return jax.lax.fori_loop(0, num_steps, step, noise)
