"""The MJX contact budget (sim.max_contact_points / sim.max_geom_pairs): it is written into the
MJCF, it leaves the physics unchanged while the contacts fit in it, and a full budget is flagged."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import arms_world as w
from arms_jax import config
from arms_jax.plumbing.errors import ConfigError
from sim_mjx import objects
from sim_mjx.config import SimConfig
from sim_mjx.env import DualArmEnv
from sim_mjx.scene import build_scene, generate_mjcf

TICKS = 15
# one object of each kind dropped from 6 cm: three on the table, the box-kind one into the bin
DROPS = {"sphere": (-0.15, 0.30), "capsule": (-0.05, 0.30), "box": (0.0, 0.52), "hull": (0.12, 0.30)}


def test_budget_in_the_mjcf():
    cfg = SimConfig(num_slots=4)
    m = build_scene(cfg).model
    names = [m.numeric(i).name for i in range(m.nnumeric)]
    got = dict(zip(names, m.numeric_data.tolist()))
    assert got == {"max_contact_points": cfg.max_contact_points, "max_geom_pairs": cfg.max_geom_pairs}
    assert "<custom>" not in generate_mjcf(dataclasses.replace(cfg, max_contact_points=0, max_geom_pairs=0))
    one = generate_mjcf(dataclasses.replace(cfg, max_geom_pairs=0))
    assert "max_contact_points" in one and "max_geom_pairs" not in one
    with pytest.raises(ConfigError, match="sim.max_contact_points: expected a int >= 0"):
        config.override(config.preset("tiny"), {"sim.max_contact_points": -1})


_DROPPED: dict = {}


def _dropped(env):
    """[TICKS, nq] qpos, active-contact count per tick, final state: the DROPS objects falling and
    settling (computed once per env config in the session)."""
    if env.cfg not in _DROPPED:
        _DROPPED[env.cfg] = _drop(env)
    return _DROPPED[env.cfg]


def _drop(env):
    sc = env.scene

    def run(key):
        s = env.reset(key)
        for slot, kind in enumerate(sc.slot_kind):
            x, y = DROPS[kind]
            s = env.place_object(s, slot, objects.class_ids_of_kind(kind)[0], jnp.array([x, y, 0.06]))

        def tick(s, _):
            s = env.step(s, jnp.asarray(sc.home_qpos14, jnp.float32))
            return s, (s.pipeline_state.qpos, jnp.sum(s.pipeline_state._impl.contact.dist < 0))
        return jax.lax.scan(tick, s, None, length=TICKS)
    s, (qpos, active) = jax.jit(run)(jax.random.PRNGKey(0))
    return np.asarray(qpos), np.asarray(active), s


def test_budget_keeps_the_physics():
    """With every active contact inside the budget, the budgeted step equals the unbudgeted one
    (same contacts, other row order: float32 rounding only)."""
    budget = w.env()
    assert sorted(budget.scene.slot_kind) == sorted(DROPS)
    free = DualArmEnv(dataclasses.replace(budget.cfg, max_contact_points=0, max_geom_pairs=0))
    q_b, n_b, s_b = _dropped(budget)
    q_f, n_f, _ = _dropped(free)
    assert free.mjx_model.nnumeric == 0 and budget.mjx_model.nnumeric == 2
    # the drop is a real contact scene: the objects land and rest, inside the budget (32)
    assert n_f.max() >= 8 and n_f.max() < budget.cfg.max_contact_points, n_f
    np.testing.assert_array_equal(n_b, n_f)
    np.testing.assert_allclose(q_b, q_f, atol=1e-5)
    assert not bool(s_b.info["contact_full"]) and int(s_b.metrics["contact_full"]) == 0


def test_full_budget_is_flagged():
    """A budget smaller than the active contacts reports itself full (the detector on the same data)."""
    budget = w.env()
    _, n, s = _dropped(budget)
    tiny = DualArmEnv(dataclasses.replace(budget.cfg, max_contact_points=int(n[-1]) - 1))
    assert bool(tiny._contact_full(s.pipeline_state))
    assert not bool(budget._contact_full(s.pipeline_state))
    off = DualArmEnv(dataclasses.replace(budget.cfg, max_contact_points=0, max_geom_pairs=0))
    assert not bool(off._contact_full(s.pipeline_state))
