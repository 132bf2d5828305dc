"""Run the ARMS policy in staged MJX streams: per-tick world facts (as sim_mjx.oracle.TickRecord) + module readouts.

    state, pstate, recs = run_policy_episode(env, policy_cfg, model_cfg, params, program, key, ticks)

One tick mirrors `oracle.tick`: stage the person's appearances, observe (head
camera, tracked slots, instructions, the robot's completions), `Policy.step`,
`env.step`, then record what physically happened. `run_policy_batch` does the
same for a batch of programs with `Policy.batch_step` (one batch-level skip of
the backbone). Instruction text is rendered on the host once per episode.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import observation
from arms_jax.plumbing.errors import ConfigError
from arms_jax.policy import Policy
from arms_jax.policy_config import PolicyConfig
from models.config import ModelConfig
from sim_mjx import contacts, facts, objects, streams


class PolicyRecord(NamedTuple):
    """One tick: the world-fact fields of oracle.TickRecord, plus the policy's readouts in `info`.

    action f32[14]; proprio f32[14] (after the step); primitive i32[2] executed (skill executor:
    the skill's segment, 0 while paused; flow: the embodied-state head's estimate); collision bool
    (skill: predicted along the skill's plan, as the oracle labels it; flow: current pose);
    min_dist f32; event_valid bool[2], event_uid / event_class / event_dest i32[2] (completions,
    from world facts); slot_obj, containment, held_by i32[S]; arm_speed f32[2]; paused bool[2];
    info: Policy.step's info dict.
    """
    action: jax.Array
    proprio: jax.Array
    primitive: jax.Array
    collision: jax.Array
    min_dist: jax.Array
    event_valid: jax.Array
    event_uid: jax.Array
    event_class: jax.Array
    event_dest: jax.Array
    slot_obj: jax.Array
    containment: jax.Array
    held_by: jax.Array
    arm_speed: jax.Array
    paused: jax.Array
    info: dict


def make_policy(env, policy_cfg: PolicyConfig, model_cfg: ModelConfig) -> Policy:
    """The Policy for this env (its slot count; its scene for the skill executor)."""
    if not env.cfg.camera:
        raise ConfigError("sim.camera: expected True (the policy watches the head camera), got False")
    return Policy(policy_cfg, model_cfg, env.scene.num_slots, env.scene)


def _tick_fn(env, policy: Policy, program, instr_ids, instr_mask, batched: bool):
    """(carry, _) -> (carry, PolicyRecord) for one env, or a batch when `batched`."""
    scene = env.scene
    skill = policy.policy_cfg.executor == "skill"

    def pre(state, tracker, prog, ids, mask):
        state = streams.stage(env, state, prog)
        tracker, done = observation.track_completions(env, state, tracker)
        obs = observation.observe(env, state, prog, ids, mask, done, with_world=skill)
        return state, tracker, obs, done

    def post(state, action, executed_plan, paused, primitive, done, prev_pinch):
        state = env.step(state, action)
        d1, info = state.pipeline_state, state.info
        model = env.model_for(info)
        present = info["slot_present"]
        rest_h = objects.rest_heights(info["slot_class"])
        proprio = state.obs["proprio"]
        min_dist = contacts.arm_distance(scene, model, d1)
        collide = (contacts.plan_distance(scene, model, d1, executed_plan, scene.cfg)[1] if skill
                   else min_dist < scene.cfg.contact_margin)
        rec = dict(action=action, proprio=proprio, primitive=primitive, collision=collide, min_dist=min_dist,
                   event_valid=done["valid"], event_uid=done["uid"], event_class=done["class"],
                   event_dest=done["dest"], slot_obj=jnp.where(present, info["slot_uid"], -1),
                   containment=facts.containment(scene, d1, present, rest_h),
                   held_by=facts.held_by(scene, d1, present, rest_h, jnp.stack([proprio[6], proprio[13]])),
                   arm_speed=facts.arm_speed(scene, d1, prev_pinch), paused=paused)
        return state, rec, facts.pinch_points(scene, d1)

    def body(carry, _):
        state, tracker, ps, pinch, params = carry
        if batched:
            state, tracker, obs, done = jax.vmap(pre)(state, tracker, program, instr_ids, instr_mask)
            action, ps, info = policy.batch_step(params, ps, obs)
            info.pop("intended_plan")                 # the collision fact is the executed plan's
            state, rec, pinch = jax.vmap(post)(state, action, info.pop("plan"), info["paused"],
                                               info["executed_primitive"], done, pinch)
        else:
            state, tracker, obs, done = pre(state, tracker, program, instr_ids, instr_mask)
            action, ps, info = policy.step(params, ps, obs)
            info.pop("intended_plan")
            state, rec, pinch = post(state, action, info.pop("plan"), info["paused"],
                                     info["executed_primitive"], done, pinch)
        return (state, tracker, ps, pinch, params), PolicyRecord(**rec, info=info)
    return body


def _check_ticks(ticks: int) -> int:
    if not isinstance(ticks, int) or ticks < 1:
        raise ConfigError(f"stream.ticks: expected an int >= 1, got {ticks!r}")
    return ticks


def run_policy_episode(env, policy_cfg: PolicyConfig, model_cfg: ModelConfig, params: dict,
                       program: streams.StreamProgram, key: jax.Array, ticks: int, split: str = "train",
                       policy: Optional[Policy] = None):
    """One staged episode from reset: (final env State, final PolicyState, PolicyRecord [T])."""
    _check_ticks(ticks)
    policy = policy or make_policy(env, policy_cfg, model_cfg)
    ids, mask = observation.instruction_table(program, policy_cfg.instr_len, split)
    k_env, k_pol = jax.random.split(key)

    @jax.jit
    def run(params, program, ids, mask, k_env, k_pol):
        state = env.reset(k_env)
        ps = policy.init_state(k_pol, env.scene.home_qpos14)
        carry = (state, observation.tracker_init(env.scene.num_slots), ps,
                 facts.pinch_points(env.scene, state.pipeline_state), params)
        body = _tick_fn(env, policy, program, ids, mask, batched=False)
        (state, _, ps, _, _), recs = jax.lax.scan(body, carry, None, length=ticks)
        return state, ps, recs
    return run(params, program, jnp.asarray(ids), jnp.asarray(mask), k_env, k_pol)


def run_policy_batch(env, policy_cfg: PolicyConfig, model_cfg: ModelConfig, params: dict,
                     programs: streams.StreamProgram, key: jax.Array, ticks: int, split: str = "train",
                     policy: Optional[Policy] = None):
    """A batch of staged episodes (programs with leading axis B): States, PolicyStates, PolicyRecord [T, B]."""
    _check_ticks(ticks)
    policy = policy or make_policy(env, policy_cfg, model_cfg)
    ids, mask = observation.instruction_tables(programs, policy_cfg.instr_len, split)
    b = ids.shape[0]
    k_env, k_pol = jax.random.split(key)

    @jax.jit
    def run(params, programs, ids, mask, k_env, k_pol):
        state = jax.vmap(env.reset)(jax.random.split(k_env, b))
        ps = jax.vmap(lambda k: policy.init_state(k, env.scene.home_qpos14))(jax.random.split(k_pol, b))
        tracker = jax.vmap(lambda _: observation.tracker_init(env.scene.num_slots))(jnp.arange(b))
        pinch = jax.vmap(lambda d: facts.pinch_points(env.scene, d))(state.pipeline_state)
        body = _tick_fn(env, policy, programs, ids, mask, batched=True)
        (state, _, ps, _, _), recs = jax.lax.scan(body, (state, tracker, ps, pinch, params), None, length=ticks)
        return state, ps, recs
    return run(params, programs, jnp.asarray(ids), jnp.asarray(mask), k_env, k_pol)


def records_to_numpy(recs: PolicyRecord) -> dict[str, np.ndarray]:
    """Flatten a PolicyRecord into {name: array} (info keys prefixed "info.") for logs and plots."""
    out = {k: np.asarray(v) for k, v in recs._asdict().items() if k != "info"}
    out.update({f"info.{k}": np.asarray(v) for k, v in recs.info.items()})
    return out
