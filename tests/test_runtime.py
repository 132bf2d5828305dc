"""The real-time runtime: two rates in two workers, wake accounting, latency bounds, sources, `arms bench runtime`.

Most tests drive `Runtime` with plain-Python fast/slow paths whose wake ticks
and backbone delay are scripted, so call counts are exact and timing bounds
generous (the host is small and shared). The ARMS tests run the tiny policy
(one compiled fast / slow / apply, module scope) on the scripted stream.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax import runtime, runtime_sources as rs, synthetic_stream as SS
from arms_jax.plumbing.errors import ConfigError, DataError


# ----------------------------------------------------------------------------- scripted parts

class TickSource:
    """observe() -> the tick number; actuate logs the action."""

    def __init__(self):
        self.t, self.actions = 0, []

    def observe(self):
        return self.t

    def actuate(self, action):
        self.actions.append(action)
        self.t += 1


def scripted(wake_ticks=(), fire_ticks=(), slow_s=0.0, fail=False):
    """TwoRate whose fast path wakes at `wake_ticks` (fires at `fire_ticks`), slow sleeps `slow_s`.

    The state is the list of decisions applied so far; a decision is the snapshot tick it read.
    """
    wake_ticks, fire_ticks = set(wake_ticks) | set(fire_ticks), set(fire_ticks)
    calls = []

    def fast(params, ps, t):
        return np.zeros(14, np.float32), ps, {"wake": t in wake_ticks, "fire": t in fire_ticks,
                                              "snapshot": (t, len(ps))}

    def slow(params, snap):
        calls.append(snap)
        if fail:
            raise RuntimeError("backbone failed")
        time.sleep(slow_s)
        return snap

    def apply(ps, dec):
        return ps + [dec]
    return runtime.TwoRate(fast, slow, apply), calls


def test_backbone_not_called_while_silent():
    parts, calls = scripted()
    res = runtime.Runtime(parts, None, [], TickSource(), clock=runtime.FreeRunClock()).run(200)
    assert calls == [] and res.slow_calls == 0 and res.fast_calls == 200
    assert not res.wake.any() and (res.applied == -1).all()


def test_each_backbone_call_answers_a_wake():
    wakes = [5, 40, 41, 120]
    parts, calls = scripted(wake_ticks=wakes, fire_ticks=[40], slow_s=0.01)
    src = TickSource()
    res = runtime.Runtime(parts, None, [], src, rate_hz=200.0).run(160)
    assert len(src.actions) == res.fast_calls >= 160
    # every call read a snapshot taken at or after a wake it serves, and no call happened without one
    assert res.slow_calls == len(calls) == len(res.decisions) == len(res.final_state)
    served = sorted(w["tick"] for w in res.wakes)
    assert served == wakes
    for d, (snap_tick, _) in zip(res.decisions, calls):
        assert snap_tick == d["snapshot_tick"]
        assert any(w["tick"] <= snap_tick for w in res.wakes)
        assert d["applied_tick"] > d["snapshot_tick"]
    # each call answers at least one wake (a wake arriving while the backbone is busy waits for the next)
    assert sorted({w["decision"] for w in res.wakes}) == list(range(res.slow_calls))
    assert 3 <= res.slow_calls <= 4
    assert res.applied[res.applied >= 0].tolist() == list(range(len(res.decisions)))


def test_decisions_never_read_stale_state():
    """Wakes while the backbone is busy are served together by a decision taken after the last one applied."""
    parts, calls = scripted(wake_ticks=range(10, 30), slow_s=0.03)
    res = runtime.Runtime(parts, None, [], TickSource(), rate_hz=100.0).run(60)
    assert sorted(w["tick"] for w in res.wakes) == list(range(10, 30))
    assert res.slow_calls < 20                       # batched, not one call per wake
    prev_applied = -1
    for d, (snap_tick, n_applied) in zip(res.decisions, calls):
        assert snap_tick >= prev_applied             # read a snapshot from the applying tick or later
        assert n_applied == len([x for x in res.decisions if x["applied_tick"] <= snap_tick])
        prev_applied = d["applied_tick"]


def test_fired_gate_gets_a_decision_within_bounded_ticks():
    dt, slow_s = 0.02, 0.03
    fires = [10, 35, 60]
    parts, _ = scripted(fire_ticks=fires, slow_s=slow_s)
    res = runtime.Runtime(parts, None, [], TickSource(), rate_hz=1 / dt).run(80)
    s = res.summary("fire")
    assert s["triggers"] == 3
    # ideal: ceil(slow / dt) + 1 = 3 ticks; a loaded host gets a generous margin
    assert s["lag_ticks_max"] <= 15
    for w in res.wakes:
        assert w["applied_s"] >= w["decision_s"] - 1e-9 >= slow_s - 1e-3
        assert w["applied_s"] >= (w["applied_tick"] - w["tick"]) * dt - 0.5 * dt


def test_tick_worker_never_waits_for_the_backbone():
    dt, slow_s = 0.01, 0.25
    parts, _ = scripted(wake_ticks=[2], slow_s=slow_s)
    res = runtime.Runtime(parts, None, [], TickSource(), rate_hz=1 / dt).run(60)
    d = res.decisions[0]
    assert d["applied_tick"] - d["snapshot_tick"] >= 5      # ticks went on while the backbone ran
    assert np.diff(res.start).max() < slow_s * 0.6          # no tick period stretched to the backbone's time
    assert res.summary()["achieved_hz"] > 0.4 / dt


def test_backbone_error_surfaces():
    parts, _ = scripted(wake_ticks=[3], fail=True)
    with pytest.raises(RuntimeError, match="backbone failed"):
        runtime.Runtime(parts, None, [], TickSource(), rate_hz=200.0).run(50)


def test_bad_arguments():
    parts, _ = scripted()
    with pytest.raises(ConfigError, match="runtime.rate_hz"):
        runtime.Runtime(parts, None, [], TickSource(), rate_hz=0)
    with pytest.raises(ConfigError, match="runtime.ticks"):
        runtime.Runtime(parts, None, [], TickSource()).run(0)
    with pytest.raises(ConfigError, match="trigger_every"):
        rs.SyntheticSource(SS.StreamSpec(), trigger_every=5, trigger_len=5)


def test_rebase_keeps_newer_ticks_where_the_decision_changed_nothing():
    rng = np.random.default_rng(0)
    base = {"a": rng.integers(0, 3, (50,)).astype(np.int32), "b": rng.normal(size=(4, 5)).astype(np.float32)}
    decided = {"a": np.where(rng.random(50) < 0.3, base["a"] + 1, base["a"]),
               "b": np.where(rng.random((4, 5)) < 0.5, np.float32(7.0), base["b"])}
    current = {"a": rng.integers(0, 3, (50,)).astype(np.int32), "b": rng.normal(size=(4, 5)).astype(np.float32)}
    out = runtime.rebase(current, base, decided)
    for k in base:
        want = np.array([d if d != b else c for c, b, d in zip(current[k].ravel(), base[k].ravel(),
                                                                 decided[k].ravel())]).reshape(base[k].shape)
        np.testing.assert_array_equal(np.asarray(out[k]), want)


# ----------------------------------------------------------------------------- the ARMS policy

@pytest.fixture(scope="module")
def arms():
    """The tiny ARMS policy (flow executor) split for the runtime, compiled once."""
    import dataclasses

    from arms_jax import config
    from arms_jax.policy import Policy
    cfg = config.preset("tiny")
    # event-only wakes: these tests are about the runtime's two rates, not the idle re-asks
    pc = dataclasses.replace(cfg.policy, executor="flow", withhold_ticks=0)
    policy = Policy(pc, cfg.model, 4)
    params = policy.init_params(jax.random.key(0))
    ps = policy.init_state(jax.random.key(1), jnp.zeros((14,)))
    spec = SS.StreamSpec(image_hw=(cfg.model.image_size,) * 2, num_slots=4, instr_len=pc.instr_len,
                         recall_every=10 ** 6, done_every=10 ** 6)
    parts = runtime.arms_two_rate(policy)
    src = rs.SyntheticSource(spec, trigger_every=1000, trigger_offset=25)
    _, ps1, ev = parts.fast(params, ps, src.observe())
    jax.block_until_ready(parts.apply(ps1, parts.slow(params, ev["snapshot"])))
    return {"policy": policy, "params": params, "ps": ps, "spec": spec, "parts": parts, "cfg": cfg}


def test_arms_backbone_runs_only_on_events(arms):
    src = rs.SyntheticSource(arms["spec"], trigger_every=1000, trigger_offset=25)
    res = runtime.Runtime(arms["parts"], arms["params"], arms["ps"], src).run(70)
    wake_ticks = np.flatnonzero(res.wake)
    assert 0 in wake_ticks and 25 in wake_ticks          # instructions spoken at 0; the gate fires at 25
    assert res.fire[25] and res.fire.sum() == 1
    # the backbone count: the runtime's and the policy's own counter agree, one per decision
    assert res.slow_calls == len(res.decisions) == int(res.final_state.backbone_calls)
    assert res.slow_calls <= len(wake_ticks)
    # between wakes (gate silent, no arm's queue ran out, no new instruction) no decision is taken
    woke = set(wake_ticks.tolist())
    for d in res.decisions:
        assert any(w <= d["snapshot_tick"] for w in woke)
    assert all(w["tick"] in woke for w in res.wakes)
    fire = [w for w in res.wakes if w["fire"]]
    assert len(fire) == 1 and fire[0]["applied_tick"] - 25 <= 25
    assert res.summary("fire")["decision_ms_p50"] > 0


def test_arms_silent_stream_never_calls_backbone(arms):
    """No instruction new, no guard firing, no work: a free run costs zero backbone calls (event-only
    wakes; the bounded idle re-asks are tests/test_policy.py's)."""
    import dataclasses
    spec = arms["spec"]
    src = rs.SyntheticSource(spec, trigger_every=10 ** 6, trigger_offset=10 ** 5)
    src.t = 1                                             # past the tick where instructions are new
    res = runtime.Runtime(arms["parts"], arms["params"], arms["ps"], src, clock=runtime.FreeRunClock()).run(150)
    assert res.slow_calls == 0 and int(res.final_state.backbone_calls) == 0 and not res.wake.any()
    assert dataclasses.is_dataclass(res.final_state) and int(res.final_state.ticks) == 150


# ----------------------------------------------------------------------------- replay source

def _record(ticks=40):
    from train.synthetic import synthetic_record
    rec = synthetic_record("r0", ticks=ticks, guards=1, seg=True)
    rec.events = [{"verb": "stowed", "arm": 1, "obj_id": 7, "obj_class": "banana", "tick": 12},
                  {"verb": "boxed", "arm": 0, "obj_id": 9, "obj_class": 2, "tick": 30}]
    return rec


def test_replay_source_plays_the_recording(tmp_path):
    from train import mcap_io
    rec0 = _record()
    mcap_io.write_stream(tmp_path / "r0.mcap", rec0)
    rec = mcap_io.read_stream(tmp_path / "r0.mcap")
    src = rs.ReplaySource(rec, instr_len=64, num_slots=4, teacher_gate=True)
    instr = sorted(rec.instructions, key=lambda d: d["tick"])
    guard_tick = next(d["tick"] for d in instr if d["kind"] == "guard")
    seen_new, dones, trig = [], [], []
    for t in range(rec.ticks):
        o = src.observe()
        assert int(o.t) == t
        np.testing.assert_array_equal(np.asarray(o.proprio), rec.proprio[t])
        np.testing.assert_array_equal(np.asarray(o.seg), rec.seg[t].astype(np.int32))
        assert int(o.instr_spoken.sum()) == sum(d["tick"] <= t for d in instr)
        seen_new += [t] * int(o.instr_new.sum())
        if bool(o.done_valid.any()):
            a = int(np.argmax(np.asarray(o.done_valid)))
            dones.append((t, a, int(o.done_uid[a]), int(o.done_dest[a]), int(o.done_class[a])))
        trig.append(bool(o.teacher.trigger.any()))
        src.actuate(np.full(14, t, np.float32))
    assert seen_new == sorted(d["tick"] for d in instr)
    from sim_mjx import objects
    assert dones == [(12, 1, 7, 0, objects.CLASS_NAMES.index("banana")), (30, 0, 9, 1, 2)]
    np.testing.assert_array_equal(trig, rec.labels["trigger"][:, 0])
    assert guard_tick >= 0 and [float(a[0]) for a in src.actions] == list(range(rec.ticks))
    with pytest.raises(DataError, match="40 ticks"):
        src.observe()


def test_replay_source_rejects_bad_events():
    rec = _record()
    rec.events = [{"verb": "juggled", "arm": 0, "obj_id": 1, "obj_class": "banana", "tick": 3}]
    with pytest.raises(DataError, match=r"events\[0\].verb"):
        rs.ReplaySource(rec, instr_len=64, num_slots=4)
    rec.events = [{"verb": "stowed", "arm": 0, "obj_id": 1, "obj_class": "unicorn", "tick": 3}]
    with pytest.raises(DataError, match="obj_class"):
        rs.ReplaySource(rec, instr_len=64, num_slots=4)


def test_replay_through_the_arms_runtime(arms):
    rec = _record()
    src = rs.ReplaySource(rec, instr_len=arms["policy"].policy_cfg.instr_len, num_slots=4, teacher_gate=True)
    res = runtime.Runtime(arms["parts"], arms["params"], arms["ps"], src,
                          clock=runtime.FreeRunClock()).run(rec.ticks - 5, drain=False)
    assert len(src.actions) == res.fast_calls == rec.ticks - 5
    # every applied decision is one backbone call; without draining, the run may stop with one
    # decision computed but not yet applied
    assert len(res.decisions) == int(res.final_state.backbone_calls) >= 1
    assert 0 <= res.slow_calls - len(res.decisions) <= 1
    # the memory saw the recorded completions that happened before the end
    assert int(res.final_state.memory.n_writes) == sum(e["tick"] < rec.ticks - 5 for e in rec.events)


# ----------------------------------------------------------------------------- CLI

def test_arms_bench_runtime_cli(tmp_path, arms):
    from arms_jax import cli
    rc = cli.main(["bench", "runtime", "--preset", "tiny", "--ticks", "40", "--warmup-ticks", "0",
                   "--num-slots", "4", "--trigger-every", "15", "--out", str(tmp_path)])
    assert rc == 0
    from arms_jax.plumbing.metrics_log import read_jsonl
    rows = list(read_jsonl(tmp_path / "runtime.jsonl"))
    assert len(rows) == 1 and rows[0]["preset"] == "tiny" and rows[0]["firings"] >= 2
    assert rows[0]["decision_ms_p50"] > 0 and rows[0]["backbone_calls"] >= rows[0]["firings"] / 2
    assert "Hardware" in (tmp_path / "runtime.md").read_text()


@pytest.mark.slow
def test_sim_source_drives_the_skill_policy():
    """The MJX world with its camera, a staged family-A program and the skill executor (slow: compiles MJX)."""
    import dataclasses

    from arms_jax import config
    from arms_jax.policy import Policy
    from sim_mjx import streams
    from sim_mjx.env import DualArmEnv
    cfg = config.preset("tiny")
    env = DualArmEnv(dataclasses.replace(cfg.sim, camera=True, num_slots=8, num_envs=1))
    comp = streams.Composer(slot_kind=tuple(env.scene.slot_kind), length=1300)
    program = streams.compose(jax.random.key(0), 0, comp)
    policy = Policy(cfg.policy, cfg.model, env.scene.num_slots, env.scene)
    params = policy.init_params(jax.random.key(1))
    ps = policy.init_state(jax.random.key(2), env.scene.home_qpos14)
    src = rs.SimSource(env, program, cfg.policy.instr_len, jax.random.key(3))
    res = runtime.Runtime(runtime.arms_two_rate(policy), params, ps, src, clock=runtime.FreeRunClock()).run(20)
    assert res.fast_calls >= 20 and int(src.state.info["t"]) == res.fast_calls
    assert res.wake[0] == bool(np.asarray(program.in_valid & (program.in_tick == 0)).any())
    assert res.slow_calls == int(res.final_state.backbone_calls)
