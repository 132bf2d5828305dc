"""The ARMS policy: two-rate backbone calls, per-arm dispatch, hard interrupt, ablations, vmap = single runs.

Fast tests run the flow executor on scripted observations (no physics), tiny
model; every scan shares one compiled function per policy config (module
scope). The skill executor in MJX streams is in the slow test at the end.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax import context as ctx_lib, memory as M, observation as O, synthetic_stream as SS
from arms_jax.plumbing.errors import ConfigError
from arms_jax.policy import BEGIN, CONTINUE, WITHHOLD, Policy, Switches, canonical_config
from arms_jax.policy_config import PRESETS as POLICY_PRESETS
from eval import baselines as B
from models import tokenizer as tok
from models.config import PRESETS as MODEL_PRESETS
from sim_mjx import streams

T, H, S, N = 20, 8, 4, streams.MAX_INSTR
MC = dataclasses.replace(MODEL_PRESETS["tiny"], action_horizon=H)
# event-only wakes here (the echo and idle re-asks have their own tests)
PC = dataclasses.replace(POLICY_PRESETS["tiny"], executor="flow", echo_wake=False, withhold_ticks=0)
SPEC = SS.StreamSpec(num_slots=S, instr_len=PC.instr_len)
IDS, MASK = SS.instruction_arrays(SPEC)
FG, GUARD, RECALL = range(3)   # rows of SS.TEXTS


@functools.partial(jax.jit, static_argnums=0)
def scan_run(policy, params, ps, seq):
    def body(s, o):
        a, s, info = policy.step(params, s, o)
        return s, (a, info)
    return jax.lax.scan(body, ps, seq)


@functools.partial(jax.jit, static_argnums=0)
def scan_batch(policy, params, ps, seq):
    """seq with axes [T, B]; the batch-level skip of Policy.batch_step."""
    def body(s, o):
        a, s, info = policy.batch_step(params, s, o)
        return s, (a, info)
    return jax.lax.scan(body, ps, seq)


def sequence(spoken=None, new=None, done_valid=None, done_uid=None, trigger=None, mode=None, slot=None,
             dest=None, collision=None, slot_uid=None):
    """Per-tick PolicyObs [T] (every input [T, ...]; None = default) with a Teacher whose use flags follow
    which of trigger / mode / collision are given."""
    spoken = np.zeros((T, N), bool) if spoken is None else np.asarray(spoken)
    new = np.zeros((T, N), bool) if new is None else np.asarray(new)
    q = M.query(verb=jnp.full((T, N), streams.BIN), k=jnp.tile(jnp.array([-1, -1, 1]), (T, 1)),
                active=jnp.asarray(spoken) & (jnp.arange(N) == RECALL))
    tt = O.Teacher(
        use_gate=jnp.full((T,), trigger is not None), trigger=jnp.zeros((T, N), bool) if trigger is None
        else jnp.asarray(trigger),
        use_state=jnp.full((T,), collision is not None), primitive=jnp.zeros((T, 2), jnp.int32),
        collision=jnp.zeros((T,), bool) if collision is None else jnp.asarray(collision),
        use_decision=jnp.full((T,), mode is not None),
        mode=jnp.zeros((T, 2), jnp.int32) if mode is None else jnp.asarray(mode, jnp.int32),
        slot=jnp.full((T, 2), -1, jnp.int32) if slot is None else jnp.asarray(slot, jnp.int32),
        dest=jnp.zeros((T, 2), jnp.int32) if dest is None else jnp.asarray(dest, jnp.int32),
        use_target=jnp.full((T,), mode is not None))
    dv = np.zeros((T, 2), bool) if done_valid is None else np.asarray(done_valid)
    du = np.full((T, 2), -1) if done_uid is None else np.asarray(done_uid)
    su = np.tile(np.arange(S), (T, 1)) if slot_uid is None else np.asarray(slot_uid)
    return jax.vmap(lambda t, sp, nw, qq, v, u, suid, te: O.synthetic_obs(
        t, SPEC.image_hw, S, IDS, MASK, sp, nw, qq, done_valid=v, done_uid=u,
        done_class=jnp.where(v, 2, -1), done_dest=jnp.where(v, streams.BIN, -1), slot_uid=suid, teacher_out=te))(
        jnp.arange(T), jnp.asarray(spoken), jnp.asarray(new), q, jnp.asarray(dv), jnp.asarray(du),
        jnp.asarray(su), tt)


def per_tick(mode_at: dict, default=(CONTINUE, CONTINUE)) -> np.ndarray:
    out = np.tile(np.array(default), (T, 1))
    for t, m in mode_at.items():
        out[t] = m
    return out


@pytest.fixture(scope="module")
def policy():
    return Policy(PC, MC, S)


@pytest.fixture(scope="module")
def params(policy):
    return policy.init_params(jax.random.PRNGKey(0))


def gate_bias(params, bias: float):
    """Hand-set gate: logit = bias for every guard and image."""
    p = jax.tree.map(lambda x: x, params)
    logit = p["model"]["gate"]["logit"]
    p["model"]["gate"]["logit"] = {"w": jnp.zeros_like(logit["w"]), "b": jnp.full_like(logit["b"], bias)}
    return p


def spoken_from(tick_of_row: dict) -> tuple[np.ndarray, np.ndarray]:
    spoken, new = np.zeros((T, N), bool), np.zeros((T, N), bool)
    for row, t in tick_of_row.items():
        spoken[t:, row] = True
        new[t, row] = True
    return spoken, new


# ----------------------------------------------------------------------------- two rates

def test_backbone_silent_while_gate_silent_and_queues_busy(policy, params):
    """A new instruction wakes the backbone once; with the (hand-set) gate silent and both queues busy the
    call count stays put; it rises again exactly when a queue runs out (H ticks later)."""
    spoken, new = spoken_from({FG: 0, GUARD: 0})
    seq = sequence(spoken, new, mode=per_tick({0: (BEGIN, BEGIN)}))
    ps0 = policy.init_state(jax.random.PRNGKey(1), np.zeros(14))
    ps, (actions, info) = scan_run(policy, gate_bias(params, -30.0), ps0, seq)
    calls = np.asarray(info["backbone_calls"])
    assert not np.asarray(info["gate_on"]).any()
    np.testing.assert_array_equal(calls[:H], 1)                # tick 0 only: the instruction
    assert np.asarray(info["backbone_called"])[1:H].sum() == 0
    assert bool(info["wake_queue"][H]) and calls[H] == 2       # the chunks ran out after H ticks
    # the queues played their chunks: H distinct targets, then the next chunk
    assert np.unique(np.asarray(actions[:H, 0])).size == H
    assert int(ps.backbone_calls) == calls[-1]


def test_events_are_asked_again_next_tick_and_idle_arms_every_withhold_ticks(params):
    """An instruction wakes the backbone on its tick and the next (echo); an arm the backbone left
    without a task re-asks after `withhold_ticks` ticks (its "chunk" of holding ran out) while an
    instruction is spoken; with nothing spoken, or both off, neither happens."""
    pol = Policy(dataclasses.replace(PC, withhold_ticks=6, echo_wake=True), MC, S)
    ps0 = pol.init_state(jax.random.PRNGKey(1), np.zeros(14))
    withhold = np.full((T, 2), WITHHOLD)
    _, (_, info) = scan_run(pol, params, ps0, sequence(*spoken_from({FG: 0}), mode=withhold))
    assert np.flatnonzero(np.asarray(info["backbone_called"])).tolist() == [0, 1, 7, 13, 19]
    assert np.flatnonzero(np.asarray(info["wake_echo"])).tolist() == [1]    # the instruction, once more
    assert np.flatnonzero(np.asarray(info["wake_idle"])).tolist() == [7, 13, 19]
    _, (_, info) = scan_run(pol, params, ps0, sequence(mode=withhold))
    assert not np.asarray(info["backbone_called"]).any()
    # re-asks are bounded: after withhold_retries of them only an event wakes the backbone again
    few = Policy(dataclasses.replace(PC, withhold_ticks=3, withhold_retries=2, echo_wake=True), MC, S)
    _, (_, info) = scan_run(few, params, few.init_state(jax.random.PRNGKey(1), np.zeros(14)),
                            sequence(*spoken_from({FG: 0}), mode=withhold))
    assert np.flatnonzero(np.asarray(info["backbone_called"])).tolist() == [0, 1, 4, 7]
    off = Policy(PC, MC, S)
    _, (_, info) = scan_run(off, params, ps0, sequence(*spoken_from({FG: 0}), mode=withhold))
    assert np.flatnonzero(np.asarray(info["backbone_called"])).tolist() == [0]


def test_gate_rising_edge_wakes_once(policy, params):
    """A gate that turns on wakes the backbone on that tick only (while it stays on: no more calls)."""
    spoken, new = spoken_from({FG: 0, GUARD: 0})
    trig = np.zeros((T, N), bool)
    trig[5:, GUARD] = True
    seq = sequence(spoken, new, trigger=trig, mode=per_tick({0: (BEGIN, WITHHOLD)}))
    _, (_, info) = scan_run(policy, params, policy.init_state(jax.random.PRNGKey(1), np.zeros(14)), seq)
    called = np.asarray(info["backbone_called"])
    assert np.flatnonzero(called[:H]).tolist() == [0, 5]
    assert np.flatnonzero(np.asarray(info["wake_gate"])).tolist() == [5]
    # a guard that is not spoken never fires, whatever the gate says
    seq2 = sequence(*spoken_from({FG: 0}), trigger=trig, mode=per_tick({0: (BEGIN, WITHHOLD)}))
    _, (_, info2) = scan_run(policy, gate_bias(params, 30.0),
                             policy.init_state(jax.random.PRNGKey(1), np.zeros(14)), seq2)
    assert not np.asarray(info2["gate_on"]).any()


# ----------------------------------------------------------------------------- per-arm dispatch

def _dispatch_run(policy, params, switches=None):
    """Left begins the foreground at tick 0; a guard fires at 3 and the decision gives it to the free right
    arm; the right arm completes at tick 6. switches: the state's (default: the policy config's)."""
    spoken, new = spoken_from({FG: 0, GUARD: 0})
    trig = np.zeros((T, N), bool)
    trig[3:, GUARD] = True
    mode = per_tick({0: (BEGIN, WITHHOLD), 3: (CONTINUE, BEGIN)})
    slot = np.tile([0, 1], (T, 1))
    done_valid = np.zeros((T, 2), bool)
    done_valid[6, 1] = True
    seq = sequence(spoken, new, trigger=trig, mode=mode, slot=slot, done_valid=done_valid,
                   done_uid=np.where(done_valid, 1, -1))
    return scan_run(policy, params, policy.init_state(jax.random.PRNGKey(2), np.zeros(14), switches), seq)


def test_guard_goes_to_free_arm_while_foreground_continues(policy, params):
    ps, (actions, info) = _dispatch_run(policy, params)
    open_, paused, idx = (np.asarray(info[k]) for k in ("arm_open", "paused", "queue_idx"))
    assert not paused.any()
    assert open_[0:6, 0].all() and not open_[0:3, 1].any() and open_[3:6, 1].all()
    np.testing.assert_array_equal(idx[:H, 0], np.arange(1, H + 1))     # left never stopped
    assert np.asarray(info["arm_uid"])[3, 1] == 1                      # right latched the guard's object
    assert not open_[6:, 1].any()                                      # its completion closed it ...
    assert int(ps.memory.n_writes) == 1                                # ... and went to memory
    assert np.asarray(info["backbone_called"])[[0, 3, 6]].all()       # instruction, gate, completion


def test_hard_interrupt_stops_the_other_arm_until_done(params):
    policy = Policy(dataclasses.replace(PC, hard_interrupt=True), MC, S)
    _, (actions, info) = _dispatch_run(policy, params)
    paused, idx = np.asarray(info["paused"]), np.asarray(info["queue_idx"])
    assert paused[3:7, 0].all() and not paused[:3].any() and not paused[7:, 0].any()
    np.testing.assert_array_equal(idx[3:7, 0], 3)                     # frozen while the guard runs
    np.testing.assert_allclose(np.asarray(actions[3:7, :7]), np.tile(np.asarray(actions[2, :7]), (4, 1)))
    assert idx[7, 0] == 4                                             # resumes once the right arm is done


def test_hard_interrupt_one_new_task_at_a_time(params):
    """Two arms told to begin at once: in hard-interrupt mode only one does."""
    spoken, new = spoken_from({FG: 0})
    seq = sequence(spoken, new, mode=per_tick({0: (BEGIN, BEGIN)}), slot=np.tile([0, 1], (T, 1)))
    for hard, n_open in ((False, 2), (True, 1)):
        policy = Policy(dataclasses.replace(PC, hard_interrupt=hard), MC, S)
        _, (_, info) = scan_run(policy, params, policy.init_state(jax.random.PRNGKey(2), np.zeros(14)), seq)
        assert np.asarray(info["arm_open"])[0].sum() == n_open


# ----------------------------------------------------------------------------- embodied state, memory

def _one_obs(seq, t):
    return jax.tree.map(lambda x: x[t], seq)


def test_collision_sentence_reaches_context_and_wakes(policy, params):
    """A predicted collision while an arm works wakes the backbone and its context says so; without the
    embodied-state head neither happens."""
    spoken, new = spoken_from({FG: 0})
    coll = np.zeros((T,), bool)
    coll[4:] = True
    seq = sequence(spoken, new, collision=coll, mode=per_tick({0: (BEGIN, WITHHOLD)}))
    _, (_, info) = scan_run(policy, params, policy.init_state(jax.random.PRNGKey(3), np.zeros(14)), seq)
    assert np.flatnonzero(np.asarray(info["wake_collision"])).tolist() == [4]
    for off, n_state in ((policy, None), (Policy(dataclasses.replace(PC, embodied_state=False), MC, S), 0)):
        ps = off.init_state(jax.random.PRNGKey(3), np.zeros(14))     # the switches travel in the state
        ps1, p = off.perceive(params, ps, _one_obs(seq, 4))
        ctx, _ = off.context(params, ps1, _one_obs(seq, 4), p)
        state = np.asarray(ctx.segment_ids) == ctx_lib.SEG_STATE
        text = tok.decode(np.asarray(ctx.tokens)[state & np.asarray(ctx.mask)])
        if n_state is None:
            assert "collision ahead" in text
        else:
            assert text == "" and not bool(p["wake_reasons"]["collision"])


def _recall_obs(mode: str):
    """Memory holds two stows (left uid 10, then right uid 11); 'the second one you stowed' is new."""
    spoken, new = spoken_from({FG: 0, RECALL: 0})
    seq = sequence(spoken, new, slot_uid=np.tile([11, 12, 10, -1], (T, 1)))
    policy = Policy(dataclasses.replace(PC, memory_mode=mode), MC, S)
    ps = policy.init_state(jax.random.PRNGKey(4), np.zeros(14))
    mem = M.write(M.write(ps.memory, streams.BIN, M.LEFT, 10, 2, 5), streams.BIN, M.RIGHT, 11, 3, 9)
    return policy, dataclasses.replace(ps, memory=mem), _one_obs(seq, 0)


@pytest.mark.parametrize("mode,uid", [("full", 11), ("none", -1), ("no_temporal_order", None)])
def test_recall_pointer_follows_memory(params, mode, uid):
    policy, ps, obs = _recall_obs(mode)
    ps1, p = policy.perceive(params, ps, obs)
    got = int(ps1.recall_uid)
    if uid is None:   # order dropped: still points at a stowed object, but which is a guess
        assert got in (10, 11) and not bool(p["recall"].found)
    else:
        assert got == uid
    _, _, pointer = O_pointer(policy, params, ps1, obs, p)
    np.testing.assert_array_equal(pointer, np.asarray(obs.slot_uid) == got if got >= 0 else False)
    ctx, _ = policy.context(params, ps1, obs, p)
    mem_text = tok.decode(np.asarray(ctx.tokens)[(np.asarray(ctx.segment_ids) == ctx_lib.SEG_MEMORY)
                                                 & np.asarray(ctx.mask)])
    assert (mem_text == "") == (mode == "none")


def O_pointer(policy, params, ps, obs, p):
    from arms_jax import decision
    return decision.object_tokens(params["decision"], p["vis"][:MC.num_patches], p["seg"], obs.slot_uid,
                                  ps.recall_uid, policy.grid)


def test_probe_reads_every_module_without_acting(policy, params):
    spoken, new = spoken_from({FG: 0, GUARD: 0, RECALL: 0})
    seq = sequence(spoken, new)
    ps = policy.init_state(jax.random.PRNGKey(5), np.zeros(14))
    out = jax.jit(policy.probe)(params, ps, _one_obs(seq, 0))
    for k in ("gate_prob", "primitive_logits", "collision_logit", "memory_scores", "recall_uid", "mode_logits",
              "slot_logits", "dest_logits", "decided_mode", "decided_slot", "decided_dest"):
        assert k in out
    assert out["slot_logits"].shape == (2, S + 1) and out["memory_scores"].shape == (PC.memory_capacity,)
    _, (_, info) = scan_run(policy, params, ps, seq)                 # same state and key: the same decision
    np.testing.assert_allclose(np.asarray(out["mode_logits"]), np.asarray(info["mode_logits"][0]), rtol=1e-5,
                               atol=1e-6)


def test_teacher_forces_modes_and_targets_apart(policy, params):
    """use_decision forces the per-arm mode only, use_target the slot and destination only: each
    forced part is what the arms latch, the other part is the model's own choice."""
    spoken, new = spoken_from({FG: 0, GUARD: 0})
    obs = _one_obs(sequence(spoken, new), 0)
    ps = policy.init_state(jax.random.PRNGKey(5), np.zeros(14))
    probe = jax.jit(policy.probe)
    free = probe(params, ps, obs)                                   # nothing forced: the model's choices
    own_slot, own_dest = np.asarray(free["decided_slot"]), np.asarray(free["decided_dest"])
    slot = np.where(own_slot == 2, 3, 2).astype(np.int32)           # differ from the model's, arm by arm
    dest = np.where(own_dest == 1, 0, 1).astype(np.int32)
    begin = np.full((2,), BEGIN, np.int32)

    def forced(**kw):
        return probe(params, ps, obs._replace(teacher=O.teacher(**kw)))
    out = forced(mode=begin)                                        # modes only
    np.testing.assert_array_equal(np.asarray(out["arm_mode"]), begin)
    np.testing.assert_array_equal(np.asarray(out["arm_slot"]), own_slot)
    np.testing.assert_array_equal(np.asarray(out["arm_dest"]), own_dest)
    out = forced(mode=begin, slot=slot, dest=dest)                  # both
    np.testing.assert_array_equal(np.asarray(out["arm_slot"]), slot)
    np.testing.assert_array_equal(np.asarray(out["arm_dest"]), dest)
    out = forced(slot=slot, dest=dest)                              # targets only
    own_mode = np.asarray(free["decided_mode"])
    np.testing.assert_array_equal(np.asarray(out["arm_mode"]), own_mode)
    began = own_mode == BEGIN
    np.testing.assert_array_equal(np.asarray(out["arm_slot"])[began], slot[began])
    np.testing.assert_array_equal(np.asarray(out["arm_slot"])[~began], -1)


def test_teacher_forces_a_part_whole():
    """Half a target (slot without dest) or half an embodied state (collision without primitive) is a
    clear error naming both fields, not a silent default for the missing half."""
    with pytest.raises(ConfigError, match="slot and dest"):
        O.teacher(slot=np.zeros(2, np.int32))
    with pytest.raises(ConfigError, match="primitive and collision"):
        O.teacher(collision=True)
    t = O.teacher(primitive=np.ones(2, np.int32), collision=True)
    assert bool(t.use_state) and not bool(t.use_target) and not bool(t.use_gate)


# ----------------------------------------------------------------------------- batching

def test_vmap_over_8_equals_8_single_runs(policy, params):
    """Random-init params (the gate fires by chance), 8 envs with different instruction times and
    completions: vmap(step) == 8 single runs, and batch_step (batch-level skip) == vmap(step)."""
    rng = np.random.default_rng(0)
    seqs, states = [], []
    for b in range(8):
        spoken, new = spoken_from({FG: 0, GUARD: int(rng.integers(0, 6)), RECALL: int(rng.integers(4, 12))})
        dv = rng.random((T, 2)) < 0.1
        seqs.append(sequence(spoken, new, done_valid=dv, done_uid=np.where(dv, rng.integers(0, 4, (T, 2)), -1)))
        states.append(policy.init_state(jax.random.PRNGKey(10 + b), np.zeros(14)))
    singles = [scan_run(policy, params, s, q) for s, q in zip(states, seqs)]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    ps_b, seq_b = stack(states), stack(seqs)
    vmapped = jax.jit(jax.vmap(lambda s, q: scan_run(policy, params, s, q)))(ps_b, seq_b)
    batched = scan_batch(policy, params, ps_b, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), seq_b))
    for b, (ps, (a, info)) in enumerate(singles):
        np.testing.assert_allclose(np.asarray(vmapped[1][0][b]), np.asarray(a), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(vmapped[1][1]["backbone_calls"][b]),
                                      np.asarray(info["backbone_calls"]))
        np.testing.assert_array_equal(np.asarray(vmapped[0].memory.n_writes[b]), np.asarray(ps.memory.n_writes))
    np.testing.assert_allclose(np.asarray(batched[1][0]), np.swapaxes(np.asarray(vmapped[1][0]), 0, 1),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(batched[0].backbone_calls), np.asarray(vmapped[0].backbone_calls))
    calls = np.asarray(vmapped[0].backbone_calls)
    assert (calls >= 2).all() and (calls < T).all()                   # event-driven, not every tick
    # The woken envs decided 3 at a time (gathered, several chunks on busy ticks) == the whole batch.
    assert policy.policy_cfg.decide_chunk >= 8                        # `batched` ran the whole-batch path
    chunked = Policy(dataclasses.replace(policy.policy_cfg, decide_chunk=3), policy.model_cfg, policy.num_slots,
                     policy.scene)
    ref = batched
    got = scan_batch(chunked, params, ps_b, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), seq_b))
    woke = np.asarray(ref[1][1]["backbone_called"]).sum(1)            # [T] envs woken per tick
    np.testing.assert_allclose(np.asarray(got[1][0]), np.asarray(ref[1][0]), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(got[0].backbone_calls), np.asarray(ref[0].backbone_calls))
    for a, b in zip(jax.tree.leaves(got[0]), jax.tree.leaves(ref[0])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    assert woke.max() > 3                                             # some tick needed more than one chunk


# ----------------------------------------------------------------------------- switches as data

# Table 2 rows that differ from ARMS only in Switches (MemoryVLA too, where the memory capacity matches).
SWITCHABLE = (B.ARMS, *B.ABLATIONS, "Fixed-rate VLA (sliding window)", "SwitchVLA", "MemoryVLA")


def _switches(**fields) -> Switches:
    return Switches.of(dataclasses.replace(PC, **fields))


def test_switchable_rows_lower_to_one_program(params):
    """Every switchable row's batched tick, from the canonical config with the row's switches in the state,
    lowers to the same program text: one compile serves them all."""
    base = dataclasses.replace(PC, memory_capacity=B.MEMORYVLA_CAPACITY)
    obs = jax.tree.map(lambda x: x[:2], sequence(*spoken_from({FG: 0})))       # ticks 0, 1 as a batch of 2
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    texts, policies = {}, set()
    for row in SWITCHABLE:
        cfg = B.row_config(row, base)
        policy = Policy(canonical_config(cfg), MC, S)
        ps = jax.vmap(lambda k: policy.init_state(k, jnp.zeros(14), Switches.of(cfg)))(keys)
        texts[row] = jax.jit(policy.batch_step).lower(params, ps, obs).as_text()
        policies.add(policy)
    assert len(policies) == 1 and len(set(texts.values())) == 1
    settings = {tuple(np.asarray(jax.tree.leaves(Switches.of(B.row_config(r, base)))).tolist()) for r in SWITCHABLE}
    assert len(settings) == len(SWITCHABLE)                              # ... for 9 different settings
    # the memory's mode is data too: every mode has one treedef
    assert len({jax.tree.structure(M.init(4, 3, 5, m)) for m in M.MODES}) == 1


def test_switches_in_the_state_drive_one_compiled_policy(policy, params):
    """Each ablation as data through one compiled scan of the canonical policy: the hard interrupt stops the
    other arm until the interrupting task ends; w/o embodied state the head's outputs are zero and a
    collision never wakes the backbone; a stride wakes it every n ticks; memory modes store what they say."""
    assert canonical_config(PC) == PC
    n_compiled = scan_run._cache_size()
    _, (actions, info) = _dispatch_run(policy, params, _switches(hard_interrupt=True))
    paused, idx = np.asarray(info["paused"]), np.asarray(info["queue_idx"])
    assert paused[3:7, 0].all() and not paused[:3].any() and not paused[7:, 0].any()
    np.testing.assert_array_equal(idx[3:7, 0], 3)
    assert not _dispatch_run(policy, params, _switches())[1][1]["paused"].any()

    spoken, new = spoken_from({FG: 0})
    coll = np.zeros((T,), bool)
    coll[4:] = True
    seq = sequence(spoken, new, collision=coll, mode=per_tick({0: (BEGIN, WITHHOLD)}))
    for on in (True, False):
        ps0 = policy.init_state(jax.random.PRNGKey(3), np.zeros(14), _switches(embodied_state=on))
        _, (_, info) = scan_run(policy, params, ps0, seq)
        assert np.flatnonzero(np.asarray(info["wake_collision"])).tolist() == ([4] if on else [])
        assert np.asarray(info["collision"]).any() == on
        if not on:
            for k in ("primitive_logits", "collision_logit", "primitive"):
                assert not np.asarray(info[k]).any(), k

    for stride, woke in ((5, [0, 5, 10, 15]), (0, [])):
        ps0 = policy.init_state(jax.random.PRNGKey(3), np.zeros(14), _switches(backbone_stride=stride))
        _, (_, info) = scan_run(policy, params, ps0, sequence())
        assert np.flatnonzero(np.asarray(info["wake_stride"])).tolist() == woke
        assert np.flatnonzero(np.asarray(info["backbone_called"])).tolist() == woke

    for mode, arm in (("full", 1), ("no_agent_tags", -1), ("none", None)):
        ps, _ = _dispatch_run(policy, params, _switches(memory_mode=mode))
        assert int(ps.memory.mode) == M.MODES.index(mode)
        assert int(ps.memory.n_writes) == (arm is not None)
        if arm is not None:
            assert int(ps.memory.arm[np.argmax(np.asarray(ps.memory.valid))]) == arm
    assert scan_run._cache_size() - n_compiled <= 1                    # at most this test's one compile


def test_per_env_switches_in_one_batch_equal_single_runs(policy, params):
    """A batch whose 8 envs run 8 rows' switches (batch_step, one program) equals each env run alone."""
    rows = [r for r in SWITCHABLE if B.row_config(r, PC).memory_capacity == PC.memory_capacity]
    assert len(rows) == 8
    spoken, new = spoken_from({FG: 0, GUARD: 0, RECALL: 2})
    trig = np.zeros((T, N), bool)
    trig[3:, GUARD] = True
    coll = np.zeros((T,), bool)
    coll[5:9] = True
    dv = np.zeros((T, 2), bool)
    dv[6, 1] = dv[10, 0] = True
    seq = sequence(spoken, new, trigger=trig, collision=coll, done_valid=dv, done_uid=np.where(dv, [[1, 0]], -1),
                   mode=per_tick({0: (BEGIN, WITHHOLD), 3: (CONTINUE, BEGIN), 8: (BEGIN, BEGIN)}),
                   slot=np.tile([0, 1], (T, 1)))
    states = [policy.init_state(jax.random.PRNGKey(20 + b), np.zeros(14), Switches.of(B.row_config(r, PC)))
              for b, r in enumerate(rows)]
    singles = [scan_run(policy, params, s, seq) for s in states]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    seq_b = jax.tree.map(lambda x: jnp.broadcast_to(x[:, None], (T, 8) + x.shape[1:]), seq)
    ps_b, (a_b, info_b) = scan_batch(policy, params, stack(states), seq_b)
    for b, (ps, (a, info)) in enumerate(singles):
        np.testing.assert_allclose(np.asarray(a_b[:, b]), np.asarray(a), rtol=1e-5, atol=1e-5)
        for k in ("backbone_called", "paused", "arm_open", "wake_collision", "wake_stride", "memory_writes"):
            np.testing.assert_array_equal(np.asarray(info_b[k][:, b]), np.asarray(info[k]), err_msg=rows[b] + k)
    calls = np.asarray(ps_b.backbone_calls)
    assert len(set(calls.tolist())) > 1                               # the rows do behave differently


# ----------------------------------------------------------------------------- observation, config

def test_observation_instructions_and_queries():
    from sim_mjx.scene import build_scene
    from sim_mjx.config import SimConfig
    comp = streams.Composer(slot_kind=build_scene(SimConfig(num_slots=8)).slot_kind)
    prog = jax.jit(lambda k: streams.compose(k, 1, comp))(jax.random.PRNGKey(3))  # family B: guard + recall
    ids, mask = O.instruction_table(prog, 64)
    kinds = np.asarray(prog.in_kind)
    for n in np.flatnonzero(np.asarray(prog.in_valid)):
        tag = {streams.GUARD: tok.GUARD}.get(int(kinds[n]), tok.RECALL if kinds[n] >= streams.RECALL_ORD
                                             else tok.INSTR)
        assert ids[n, 0] == tok.BOS and ids[n, O.TAG_POS] == tag and mask[n].sum() > 5
    q = O.parse_queries(prog)
    n = int(np.flatnonzero(kinds >= streams.RECALL_ORD)[0])
    assert bool(q.active[n]) and not bool(q.active[0])
    if kinds[n] == streams.RECALL_ARM:
        assert int(q.arm[n]) == int(prog.in_arm[n]) and int(q.k[n]) == -1
    else:
        last = int(prog.in_ordinal[n]) == 2
        assert bool(q.from_last[n]) == last and int(q.k[n]) == (0 if last else int(prog.in_ordinal[n]))
        assert int(q.verb[n]) == streams.BIN


def test_bad_config_is_named():
    with pytest.raises(ConfigError, match="policy.executor"):
        Policy(dataclasses.replace(PC, executor="skill"), MC, S)       # skill needs the scene
    with pytest.raises(ConfigError, match="policy.executor"):
        Policy(dataclasses.replace(PC, executor="teleport"), MC, S)
    with pytest.raises(ConfigError, match="sim.num_slots"):
        Policy(PC, MC, 0)


# ----------------------------------------------------------------------------- MJX streams (slow)

@pytest.mark.slow
def test_skill_executor_in_staged_stream():
    """Random-init policy with the skill executor through a family-A stream: shapes, bounded counters,
    finite actions; event-driven calls far below one per tick."""
    from arms_jax.policy_rollout import run_policy_episode
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    env = DualArmEnv(SimConfig(num_slots=8, camera=True, camera_width=32, camera_height=32))
    pc = POLICY_PRESETS["tiny"]
    policy = Policy(pc, MC, env.scene.num_slots, env.scene)
    params = policy.init_params(jax.random.PRNGKey(0))
    comp = streams.Composer(slot_kind=env.scene.slot_kind)
    prog = jax.jit(lambda k: streams.compose(k, 0, comp))(jax.random.PRNGKey(1))
    ticks = 60
    _, ps, recs = run_policy_episode(env, pc, MC, params, prog, jax.random.PRNGKey(2), ticks, policy=policy)
    assert recs.action.shape == (ticks, 14) and np.isfinite(np.asarray(recs.action)).all()
    assert recs.slot_obj.shape == (ticks, env.scene.num_slots)
    assert 1 <= int(ps.backbone_calls) < ticks // 2
    assert int(np.asarray(recs.info["backbone_called"]).sum()) == int(ps.backbone_calls)
