"""Shared world for the scene/env/fidelity tests: one env and one jitted chunk function per session.

Every test that steps physics goes through `run_chunk` (batch 4, 5 ticks per
call) so the session compiles the MJX step once.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

BATCH, CHUNK = 4, 5


@functools.lru_cache(maxsize=1)
def env():
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    return DualArmEnv(SimConfig(num_slots=4))


@functools.lru_cache(maxsize=1)
def _jitted():
    e = env()

    def run(states, actions):  # actions [CHUNK, B, 14]
        def tick(s, a):
            s = jax.vmap(e.step)(s, a)
            return s, s.pipeline_state.qpos
        return jax.lax.scan(tick, states, actions)

    reset = jax.jit(jax.vmap(e.reset))
    place = jax.jit(jax.vmap(e.place_object, in_axes=(0, None, None, 0, 0)))
    remove = jax.jit(jax.vmap(e.remove_object, in_axes=(0, None)))
    return jax.jit(run), reset, place, remove


def run_chunk(states, actions):
    """(states, qpos [CHUNK, B, nq]) after CHUNK ticks of `actions` [CHUNK, B, 14]."""
    assert actions.shape[:2] == (CHUNK, BATCH)
    return _jitted()[0](states, jnp.asarray(actions, jnp.float32))


def reset(seed: int = 0):
    return _jitted()[1](jax.random.split(jax.random.PRNGKey(seed), BATCH))


def place(states, slot: int, class_id: int, pos, quat):
    """Place class `class_id` in `slot` of every env; pos [B,3], quat [B,4]."""
    return _jitted()[2](states, slot, class_id, jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32))


def remove(states, slot: int):
    return _jitted()[3](states, slot)


def home_actions(n: int = CHUNK) -> np.ndarray:
    return np.tile(env().scene.home_qpos14.astype(np.float32), (n, BATCH, 1))


def warp_model_or_skip(model):
    """The MJX-Warp model of `model`; skips the test only where warp is absent or has no device to run on."""
    import pytest
    pytest.importorskip("warp")
    from mujoco import mjx
    try:
        return mjx.put_model(model, impl="warp")
    except RuntimeError as e:  # warp present but no device it can run on
        pytest.skip(f"warp impl unavailable here: {e}")
