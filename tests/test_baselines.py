"""Table 2 rows as PolicyConfig variants, memory claims read from a real memory, the naive controller."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax import memory as memory_lib
from arms_jax.plumbing.errors import ConfigError
from arms_jax.policy_config import PRESETS, PolicyConfig
from eval import baselines as B
from eval.metrics import hist_episode
from eval.rollout_log import MemoryClaim
from rollout_scenes import BIN, BOX, LEFT, RIGHT, Scene

BASE = PRESETS["small"]


def _diff(a: PolicyConfig, b: PolicyConfig) -> set[str]:
    return {f.name for f in dataclasses.fields(a) if getattr(a, f.name) != getattr(b, f.name)}


def test_table2_has_the_papers_eleven_rows():
    assert len(B.TABLE2_ROWS) == 11 and B.TABLE2_ROWS[-1] == B.ORACLE and B.ARMS in B.TABLE2_ROWS
    assert len(set(B.TABLE2_ROWS)) == 11


@pytest.mark.parametrize("row,fields", [
    ("w/o memory module", {"memory_mode"}), ("w/o agent-causal tags", {"memory_mode"}),
    ("memory w/o temporal order", {"memory_mode"}), ("w/o embodied-state head", {"embodied_state"}),
    ("hard interrupt (no async concurrency)", {"hard_interrupt"}), (B.ARMS, set())])
def test_each_ablation_changes_one_field(row, fields):
    assert _diff(B.row_config(row, BASE), BASE) == fields


def test_baselines_share_everything_but_their_control_scheme():
    fixed = B.row_config("Fixed-rate VLA (sliding window)", BASE)
    assert fixed.backbone_stride == B.FIXED_RATE_STRIDE and fixed.memory_mode == "none" and not fixed.embodied_state
    mem = B.row_config("MemoryVLA", BASE)
    assert (mem.memory_mode, mem.memory_capacity, mem.hard_interrupt) == ("no_agent_tags", 16, True)
    sw = B.row_config("SwitchVLA", BASE)
    assert sw.memory_mode == "none" and sw.hard_interrupt
    for row in B.TABLE2_ROWS[:-1]:   # nothing the checkpoint's shapes depend on changes
        cfg = B.row_config(row, BASE)
        assert (cfg.instr_len, cfg.executor, cfg.state_sentence_len) == (BASE.instr_len, BASE.executor,
                                                                         BASE.state_sentence_len)


def test_unknown_row_is_named():
    with pytest.raises(ConfigError, match="did you mean"):
        B.row_config("ARMZ", BASE)


def _written(mode: str, capacity: int, events):
    mem = memory_lib.init(capacity, 3, 16, mode)
    for verb, arm, obj, cls, t in events:
        mem = memory_lib.write(mem, verb, arm, obj, cls, t)
    return mem


EVENTS = [(0, LEFT, 3, 5, 100), (0, RIGHT, 4, 5, 200), (1, LEFT, 1, 7, 300)]


def test_claims_of_a_full_memory_reproduce_the_history():
    claims = B.memory_claims(_written("full", 8, EVENTS))
    assert claims == (MemoryClaim(LEFT, "stow", 3, 0), MemoryClaim(RIGHT, "stow", 4, 1),
                      MemoryClaim(LEFT, "stow", 1, 2))
    # scored by Hist against the same actions executed physically: a perfect record
    sc = Scene(600).stow(LEFT, 3, 50, 95, BIN, 100).stow(RIGHT, 4, 150, 195, BIN, 200).stow(LEFT, 1, 250, 295, BOX, 300)
    assert hist_episode(sc.log(claims=claims)) == 1.0


def test_claims_without_agent_tags_never_match_an_arm():
    claims = B.memory_claims(_written("no_agent_tags", 8, EVENTS))
    assert [c.arm for c in claims] == [-1, -1, -1] and [c.obj_id for c in claims] == [3, 4, 1]


def test_claims_after_consolidation_keep_the_count():
    ev = [(0, LEFT, k, 5, 10 * k) for k in range(6)]
    mem = _written("full", 3, ev)
    claims = B.memory_claims(mem)
    assert len(claims) == 6                                    # raw + summary == accepted writes
    assert [c.order for c in claims] == list(range(6))
    assert claims[-1].obj_id == 5                              # the newest keeps its identity
    assert all(c.arm == LEFT for c in claims)


def test_no_memory_claims_nothing():
    assert B.memory_claims(_written("none", 8, EVENTS)) == ()


def test_naive_controller_begins_on_the_newest_unhandled_object():
    from arms_jax import observation as obs_lib
    from sim_mjx import streams
    ctrl = B.NaiveController(num_slots=4)
    st = ctrl.init()._replace(fired=jnp.asarray(True))
    q = memory_lib.query(verb=jnp.zeros(3, jnp.int32), active=jnp.zeros(3, bool))
    obs = obs_lib.synthetic_obs(jnp.int32(10), (8, 8), 4, jnp.zeros((3, 8), jnp.int32), jnp.zeros((3, 8), bool),
                                jnp.array([True, True, False]), jnp.zeros(3, bool), q,
                                slot_uid=jnp.array([2, -1, 5, 0]))
    prog = streams.StreamProgram(*[jnp.zeros((3,), jnp.int32) for _ in streams.StreamProgram._fields])
    prog = prog._replace(in_tick=jnp.array([0, 4, -1]), in_dest=jnp.array([1, 2, 0]))
    st2, t = ctrl.decide(None, st, obs, prog)
    assert np.asarray(t.mode).tolist() == [1, 1] and np.asarray(t.slot).tolist() == [2, 2]
    assert np.asarray(t.dest).tolist() == [2, 2]               # the newest spoken instruction's destination
    assert np.asarray(st2.handled).tolist() == [False, False, True, False]
    _, t3 = ctrl.decide(None, st2._replace(fired=jnp.asarray(False)), obs, prog)
    assert np.asarray(t3.mode).tolist() == [0, 0]              # nothing fired, nothing new: continue


@pytest.mark.slow
def test_policy_agent_runs_closed_loop_and_reports_claims():
    """Physical smoke: a freshly initialised tiny ARMS policy through the Online runner."""
    import jax

    from arms_jax.config import preset
    from arms_jax.policy import Policy
    from eval import online
    from eval.config import EvalConfig
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    rc = preset("tiny")
    env = DualArmEnv(SimConfig(num_slots=8, camera=True))
    pol = Policy(rc.policy, rc.model, env.scene.num_slots, env.scene)
    agent = B.policy_agent("ARMS", pol, pol.init_params(jax.random.PRNGKey(0)))
    logs, stats = online.evaluate(env, agent, online.composer_for(env, 1300), EvalConfig(episodes_per_family=1),
                                  ticks=4, batch=1, families=("B",))
    assert logs[0].T == 4 and logs[0].claims == () and stats["nan_resets"] == 0


@pytest.mark.slow
def test_oracle_decisions_through_the_policy_follow_the_oracle():
    """With every module forced by the shadow oracle, the policy's arms take the same tasks on the
    same ticks as the Oracle row itself (family A: the foreground begins a tick after the
    instruction, on the echo wake, and the guard a tick after its object appears)."""
    import dataclasses

    import jax

    from arms_jax.config import preset
    from arms_jax.policy import Policy
    from eval import online
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    rc = preset("tiny")
    env = DualArmEnv(SimConfig(num_slots=8, camera=True))
    comp = online.composer_for(env, 1300)
    pol = Policy(rc.policy, rc.model, env.scene.num_slots, env.scene)
    agent = B.make_agent(B.ORACLE_DECISIONS, Policy, rc.policy, rc.model, pol.init_params(jax.random.PRNGKey(0)),
                         env.scene)
    agent = dataclasses.replace(agent, record=("arm_slot", "backbone_called"))
    fam = online.FAMILY_INDEX["A"]
    programs, keys = online.compose_episodes(comp, 0, [fam], [0])
    T = 120
    run = online.rollout(env, agent, programs, keys, T)
    ref = online.rollout(env, online.oracle_agent(), programs, keys, T)
    got, want = run.records["arm_slot"][0], ref.records["arm_slot"][0]
    assert (want >= 0).any(axis=0).all()                        # both arms took a task within T ticks
    np.testing.assert_array_equal(got, want)
    assert int(run.records["backbone_called"][0].sum()) < T // 4   # on events, not every tick


def test_rows_that_differ_in_switches_share_one_agent_program():
    """make_agent builds switchable rows from the canonical config: one set of init/tick functions, so
    eval.online's compiled rollout (cached per tick function) is shared; the switches and the forcing
    flags ride in params (Recognition→Controller's alone force its naive decisions). A MemoryVLA of
    another capacity and the diagnostic rows keep their own (one for all of those)."""
    import jax

    from arms_jax.config import preset
    from arms_jax.policy import Policy, Switches
    from eval import online
    from sim_mjx.config import SimConfig
    from sim_mjx.scene import build_scene
    rc = preset("tiny")
    scene = build_scene(SimConfig(num_slots=8))
    params = {"w": jnp.zeros(3)}
    rows = (B.ARMS, *B.ABLATIONS, "Fixed-rate VLA (sliding window)", "SwitchVLA", B.RECOGNITION_CONTROLLER)
    agents = {r: B.make_agent(r, Policy, rc.policy, rc.model, params, scene) for r in rows}
    first = agents[B.ARMS]
    env = type("Env", (), {"scene": scene})()        # what the runner's cache keys on, no physics
    for r, a in agents.items():
        assert a.name == r and a.init is first.init and a.tick is first.tick, r
        assert jax.tree.structure(a.params) == jax.tree.structure(first.params)
        assert online._runner(env, a, 10) is online._runner(env, first, 10)
        want = Switches.of(B.row_config(r, rc.policy))
        assert jax.tree.map(lambda x, y: bool(x == y), a.params["switches"], want) == \
            jax.tree.map(lambda _: True, want), r
        want_force = B.NAIVE_FORCING if r == B.RECOGNITION_CONTROLLER else B.NO_FORCING
        assert tuple(np.asarray(a.params["force"]).tolist()) == want_force, r
    assert rc.policy.memory_capacity != B.MEMORYVLA_CAPACITY
    for own in (B.ORACLE_DECISIONS, "MemoryVLA"):
        assert B.make_agent(own, Policy, rc.policy, rc.model, params, scene).tick is not first.tick
    # the diagnostic rows: one program (the shadow oracle's), each forcing its own outputs only
    diag = {r: B.make_agent(r, Policy, rc.policy, rc.model, params, scene) for r in B.DIAGNOSTIC_ROWS}
    d0 = diag[B.ORACLE_DECISIONS]
    for r, a in diag.items():
        assert a.tick is d0.tick and online.same_program(a, d0), r
        assert tuple(np.asarray(a.params["force"]).tolist()) == B.FORCED[r], r
    assert sorted(map(sum, B.FORCED.values())) == [1, 1, 1, 1, 4]    # each module alone, and all
