"""Batched rollouts: a vmapped env scanned over ticks, in chunks so the host can show progress.

A *policy* here is a pair of pure single-env functions
  init(rng, state) -> pstate
  act(pstate, state, rng) -> (pstate, state, action f32[14], aux dict of arrays)
built by `make_policy(name, env)`. `act` may also play the person at the table
(place / remove objects in `state`) before the env steps; `aux` always carries
"primitive" i32[2] per arm (-1: no skill labels), which the video overlay prints. `chunk_fn` returns one jitted function that
advances the whole batch by `chunk` ticks and returns the per-tick trace.
"""
from __future__ import annotations

import importlib.util
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.errors import ConfigError, did_you_mean
from arms_jax.plumbing.mesh import check_batch
from sim_mjx.env import DualArmEnv, State

POLICIES = ("hold", "random", "expert")


class Policy(NamedTuple):
    init: Callable[[jax.Array, State], Any]
    act: Callable[[Any, State, jax.Array], tuple[Any, State, jax.Array, dict]]


_NO_PRIMITIVE = -1


def hold_policy(env: DualArmEnv) -> Policy:
    """Keep the home pose forever."""
    home = jnp.asarray(env.scene.home_qpos14, jnp.float32)
    return Policy(init=lambda rng, s: jnp.zeros(()),
                  act=lambda p, s, rng: (p, s, home, {"primitive": jnp.full((2,), _NO_PRIMITIVE, jnp.int32)}))


def random_policy(env: DualArmEnv, step_rad: float = 0.05, hold_ticks: int = 25) -> Policy:
    """A random walk of joint targets around home: every `hold_ticks` a new target within +-0.6 rad
    (grippers uniform 0..1) is drawn, and the command moves toward it by at most `step_rad` per tick."""
    low, high = jnp.asarray(env.scene.ctrl_low), jnp.asarray(env.scene.ctrl_high)
    home = jnp.asarray(env.scene.home_qpos14, jnp.float32)
    grip = np.zeros(14, bool)
    grip[[6, 13]] = True
    grip = jnp.asarray(grip)

    def draw(rng):
        k1, k2 = jax.random.split(rng)
        joints = home + jax.random.uniform(k1, (14,), minval=-0.6, maxval=0.6)
        return jnp.clip(jnp.where(grip, jax.random.uniform(k2, (14,)), joints), low, high)

    def init(rng, s):
        return {"cmd": home, "goal": draw(rng)}

    def act(p, s, rng):
        goal = jnp.where(s.info["t"] % hold_ticks == 0, draw(rng), p["goal"])
        cmd = p["cmd"] + jnp.clip(goal - p["cmd"], -step_rad, step_rad)
        return {"cmd": cmd, "goal": goal}, s, cmd, {"primitive": jnp.full((2,), _NO_PRIMITIVE, jnp.int32)}

    return Policy(init, act)


def make_policy(name: str, env: DualArmEnv) -> Policy:
    """The named policy for `env` ('hold', 'random', or 'expert' when sim_mjx.expert exists)."""
    if name not in POLICIES:
        raise ConfigError(f"policy: expected one of {', '.join(POLICIES)}, got {name!r}" + did_you_mean(name, POLICIES))
    if name == "hold":
        return hold_policy(env)
    if name == "random":
        return random_policy(env)
    if importlib.util.find_spec("sim_mjx.expert") is None:
        raise ConfigError("policy: expected 'hold' or 'random' (sim_mjx.expert is not available), got 'expert'")
    return expert_policy(env)


# Each arm works its own pair of slots and receptacles, alternating: an endless stream of
# single pick-and-places where a finished object is taken away and a new one appears.
_ARM_SLOTS = ((0, 2), (1, 3))
_ARM_TARGETS = (("box", "bin"), ("tray", "bin"))
_PATCH_DX, _PATCH_Y = 0.08, (0.18, 0.30)


def expert_policy(env: DualArmEnv) -> Policy:
    """The scripted expert (sim_mjx.expert) plus a person who keeps each arm supplied.

    Whenever an arm is idle, the object of its previous job is removed, a random
    class of the next slot's kind is placed in a patch in front of that arm, and
    the arm is told to put it into its next receptacle. Needs >= 4 object slots.
    """
    from sim_mjx import expert as ex
    from sim_mjx import objects
    sc = env.scene
    if sc.num_slots < 4:
        raise ConfigError(f"sim.num_slots: expected >= 4 for the expert rollout policy, got {sc.num_slots}")
    tab = objects.class_table()
    rest_quat, rest_h = jnp.asarray(tab["rest_quat"]), jnp.asarray(tab["rest_half_height"])
    choices = [[sc.slot_classes(s) for s in pair] for pair in _ARM_SLOTS]
    width = max(len(c) for pair in choices for c in pair)
    # [2 arms, 2 jobs, width] class ids (padded by repetition) and their counts
    cls = jnp.asarray([[np.resize(c, width) for c in pair] for pair in choices], jnp.int32)
    n_cls = jnp.asarray([[len(c) for c in pair] for pair in choices], jnp.int32)
    slots = jnp.asarray(_ARM_SLOTS, jnp.int32)
    targets = jnp.asarray([[ex.receptacle_target(sc, r) for r in pair] for pair in _ARM_TARGETS], jnp.float32)
    arm_x = jnp.asarray([sc.model.body_pos[sc.model.body(f"{a}/base_link").id][0] for a in ("left", "right")])

    def init(rng, s):
        return {"expert": ex.expert_init(sc), "job": jnp.zeros((2,), jnp.int32),
                "cmd_id": jnp.full((2,), -1, jnp.int32)}

    def supply(s, p, arm, key):
        """If `arm` is idle and its last command was taken: swap in a new object and a new command."""
        st = p["expert"].arms
        need = ~st.busy[arm] & (st.last_id[arm] == p["cmd_id"][arm])
        job = jnp.where(need, p["job"][arm] + 1, p["job"][arm]) % 2
        old_slot, slot = slots[arm, p["job"][arm] % 2], slots[arm, job]
        k1, k2, k3 = jax.random.split(key, 3)
        cid = cls[arm, job, jax.random.randint(k1, (), 0, n_cls[arm, job])]
        xy = jax.random.uniform(k2, (2,), minval=jnp.array([arm_x[arm] - _PATCH_DX, _PATCH_Y[0]]),
                                maxval=jnp.array([arm_x[arm] + _PATCH_DX, _PATCH_Y[1]]))
        yaw = jax.random.uniform(k3, (), maxval=2 * jnp.pi)
        qz = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        pos = jnp.concatenate([xy, rest_h[cid][None] + 0.002])
        swapped = env.place_object(env.remove_object(s, old_slot), slot, cid, pos, _quat_mul(qz, rest_quat[cid]))
        s = jax.tree_util.tree_map(lambda a, b: jnp.where(need, a, b), swapped, s)
        p = {**p, "job": p["job"].at[arm].set(job),
             "cmd_id": p["cmd_id"].at[arm].set(jnp.where(need, p["cmd_id"][arm] + 1, p["cmd_id"][arm]))}
        return s, p

    def act(p, s, rng):
        k0, k1 = jax.random.split(rng)
        s, p = supply(s, p, 0, k0)
        s, p = supply(s, p, 1, k1)
        arms = jnp.arange(2)
        cmds = ex.Command(active=jnp.ones((2,), bool), cmd_id=p["cmd_id"], slot=slots[arms, p["job"]],
                          target=targets[arms, p["job"]], verb=jnp.zeros((2,), jnp.int32))
        action, es, info = ex.expert_step(sc, env.model_for(s.info), s.pipeline_state, p["expert"], cmds)
        return {**p, "expert": es}, s, action, {"primitive": info["primitive"]}

    return Policy(init, act)


def _quat_mul(a, b):
    """Hamilton product of (w,x,y,z) quaternions."""
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def check_envs(num_envs: int, mesh=None, field: str = "--envs") -> None:
    """Raise ConfigError unless `num_envs` is positive and divides across the mesh's devices."""
    if num_envs < 1:
        raise ConfigError(f"{field}: expected a positive number of envs, got {num_envs}")
    if mesh is not None:
        check_batch(num_envs, mesh, field)


def init_batch(env: DualArmEnv, policy: Policy, rng: jax.Array, num_envs: int):
    """(states, pstates) for `num_envs` envs, batch axis first."""
    keys = jax.random.split(rng, 2 * num_envs).reshape(2, num_envs, -1)

    def one(k_env, k_pol):
        s = env.reset(k_env)
        return s, policy.init(k_pol, s)
    return jax.jit(jax.vmap(one))(keys[0], keys[1])


class Trace(NamedTuple):
    """Per-tick record of a chunk, [T, B, ...]: proprio, action, primitive (-1 when unknown), nan_reset,
    the qpos of every env and its slot classes (for drawing)."""
    proprio: jax.Array
    action: jax.Array
    primitive: jax.Array
    nan_reset: jax.Array
    qpos: jax.Array
    slot_class: jax.Array


def chunk_fn(env: DualArmEnv, policy: Policy, chunk: int, mesh=None):
    """A jitted `(states, pstates, rng) -> (states, pstates, rng, Trace)` advancing `chunk` ticks.

    states / pstates are donated. With `mesh`, the batch axis is sharded over its devices and
    the output shardings are pinned to the input ones, so every chunk reuses one compilation.
    """

    def tick(carry, _):
        s, p, rng = carry
        rng, k = jax.random.split(rng)
        keys = jax.random.split(k, s.obs["t"].shape[0])
        p, s, action, aux = jax.vmap(policy.act)(p, s, keys)
        s = jax.vmap(env.step)(s, action)
        tr = Trace(s.obs["proprio"], action, aux["primitive"].astype(jnp.int32), s.info["nan_reset"],
                   s.pipeline_state.qpos, s.info["slot_class"])
        return (s, p, rng), tr

    def run(states, pstates, rng):
        (s, p, rng), tr = jax.lax.scan(tick, (states, pstates, rng), None, length=chunk)
        return s, p, rng, tr

    if mesh is None:
        return jax.jit(run, donate_argnums=(0, 1))
    from jax.sharding import NamedSharding, PartitionSpec as P
    from arms_jax.plumbing.mesh import data_sharding, replicated
    batch, rep = data_sharding(mesh), replicated(mesh)
    over_time = NamedSharding(mesh, P(None, ("data", "fsdp")))
    return jax.jit(run, donate_argnums=(0, 1), in_shardings=(batch, batch, rep),
                   out_shardings=(batch, batch, rep, over_time))
