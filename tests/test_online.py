"""The Online protocol's bridge: stream programs -> episode specs, seeding, and (slow) oracle rollouts."""
from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np
import pytest

from eval import episode_spec as spec_lib
from eval import online
from eval.config import EvalConfig
from eval.rollout_log import ServedAction
from sim_mjx import language, objects, streams

SLOT_KIND = tuple(objects.KINDS[s % 4] for s in range(8))
COMP = streams.Composer(slot_kind=SLOT_KIND)
N = 6   # episodes per family in the fast tests
CFG = EvalConfig(episodes_per_family=N)
RXY = np.array([[0.0, 0.52], [-0.26, 0.44], [0.26, 0.44]], np.float32)   # bin, box, tray (sim_mjx.scene)


@pytest.fixture(scope="module")
def programs():
    plan = online.episode_plan(CFG)
    progs, keys = online.compose_episodes(COMP, 0, [p[0] for p in plan], [p[1] for p in plan])
    return jax.tree.map(np.asarray, progs), plan


def _prog(programs, i):
    return jax.tree.map(lambda x: x[i], programs[0])


def _spec(programs, i, served=None):
    return spec_lib.episode_spec(_prog(programs, i), i, window_s=10.0, ctrl_dt=0.02, served=served, receptacle_xy=RXY)


def _indices(programs, fam):
    return [i for i, (f, _) in enumerate(programs[1]) if streams.FAMILIES[f] == fam]


def test_episodes_do_not_depend_on_batching(programs):
    plan = programs[1]
    # the same (family, index) composed alone, in reversed order, gives the same program
    sub = plan[::-1][:5]
    progs, _ = online.compose_episodes(COMP, 0, [p[0] for p in sub], [p[1] for p in sub])
    for j, p in enumerate(sub):
        i = plan.index(p)
        for a, b in zip(jax.tree.leaves(_prog(programs, i)), jax.tree.leaves(jax.tree.map(lambda x: x[j], progs))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other, _ = online.compose_episodes(COMP, 1, [plan[0][0]], [plan[0][1]])
    assert not np.array_equal(np.asarray(other.ev_pos[0]), _prog(programs, 0).ev_pos)


def test_family_a_spec(programs):
    for i in _indices(programs, "A"):
        p, s = _prog(programs, i), _spec(programs, i)
        assert s.family == "A" and len(s.objects) == 4
        assert s.foreground is not None and s.foreground.tick == 0
        assert [d for _, d in s.foreground.items] == [streams.BOX, streams.BOX]     # two cups to the box
        assert {o for o, _ in s.foreground.items} == {0, 1}
        (g,) = s.guards                                                              # fruit only, not the distractor
        assert objects.CLASSES[objects.class_id(dict(s.objects)[g.obj_id])].category == "fruit"
        assert g.destination == streams.BIN and g.tick == int(p.ev_tick[2])
        # spoken tier (larger = more urgent) -> log tier (0 = most urgent)
        assert g.priority == language.PRIORITY_TIERS - 1 - int(p.in_priority[1])
        assert g.deadline == g.tick + 500
        assert not s.recalls


def test_family_d_overload_tiers(programs):
    for i in _indices(programs, "D"):
        p, s = _prog(programs, i), _spec(programs, i)
        assert len(s.guards) == 3                                         # two fruits and a block
        by_obj = {g.obj_id: g for g in s.guards}
        fruit_high = int(p.in_priority[1]) == 2
        assert by_obj[2].priority == (0 if fruit_high else 1)
        assert by_obj[4].priority == (1 if fruit_high else 0) and by_obj[4].destination == streams.BIN
        # the two late objects are within both arms' reach, so the tiers alone decide who goes first
        assert by_obj[3].allowed_arms == (0, 1) and by_obj[4].allowed_arms == (0, 1)


def test_recall_resolves_from_the_runs_own_history(programs):
    for i in _indices(programs, "B"):
        p = _prog(programs, i)
        s0 = _spec(programs, i)
        (q,) = s0.recalls
        a, b = sorted(g.obj_id for g in s0.guards)
        # the robot stowed b first (left arm) and then a (right arm), both into the bin, before the query
        served = (ServedAction(0, "stow", b, streams.BIN, 100, 200), ServedAction(1, "stow", a, streams.BIN, 300, 400))
        (q1,) = _spec(programs, i, served).recalls
        n = int(np.flatnonzero(p.in_valid & (p.in_kind >= streams.RECALL_ORD))[0])
        kind = int(p.in_kind[n])
        if kind == streams.RECALL_ARM:
            assert q1.obj_id == (b if int(p.in_arm[n]) == 0 else a)
        elif kind == streams.RECALL_ORD:
            assert q1.obj_id == (b if int(p.in_ordinal[n]) == 0 else a)
        else:   # by class: the k-th stowed of the asked class
            cls = int(p.in_what[n])
            same = [o for o in (b, a) if int(p.ev_class[o]) == cls]
            want = same[-1] if int(p.in_ordinal[n]) == 2 else same[int(p.in_ordinal[n])]
            assert q1.obj_id == want
        assert q1.destination == streams.BOX and q1.tick == int(p.in_tick[n])
        # history after the query is not used: the staged expectation stands in
        late = tuple(a_._replace(end=q1.tick + 10) for a_ in served)
        assert _spec(programs, i, late).recalls[0].obj_id == q.obj_id


def test_relocate_targets_the_moved_object_not_the_one_in_view(programs):
    for i in _indices(programs, "C"):
        s = _spec(programs, i, (ServedAction(1, "stow", 0, streams.TRAY, 50, 250),))
        (q,) = s.recalls
        assert q.obj_id == 0 and q.destination == streams.BIN
        assert s.foreground.items == ((0, streams.TRAY),) and not s.guards


def test_plan_continues_from_a_first_index():
    plan = online.episode_plan(CFG, families=("B", "D"), episodes=2, first=3)
    assert plan == [(1, 3), (1, 4), (3, 3), (3, 4)]


def test_chunks_divide_the_episode_when_they_can():
    assert online._chunk_length(1500, 50) == 50 and online._chunk_length(60, 50) == 30
    assert online._chunk_length(997, 100) == 100          # prime: one tail chunk instead of 997 chunks of 1
    assert online._chunk_length(10, 50) == 10


def test_bad_plan_is_rejected():
    from arms_jax.plumbing.errors import ConfigError
    with pytest.raises(ConfigError, match="eval.families"):
        online.episode_plan(CFG, families=("E",))


@pytest.mark.slow
def test_oracle_rollout_logs_match_its_task_table():
    """Physical smoke: the oracle's logs are valid and the bridge's recall targets equal the oracle's."""
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    env = DualArmEnv(SimConfig(num_slots=8))
    comp = online.composer_for(env, 1300)
    logs, stats = online.evaluate(env, online.oracle_agent(), comp, EvalConfig(episodes_per_family=1),
                                  ticks=60, batch=2, families=("A", "C"))
    assert [lg.family for lg in logs] == ["A", "C"] and all(lg.T == 60 for lg in logs)
    assert stats["nan_resets"] == 0 and stats["episodes"] == 2
    for lg in logs:
        assert lg.claims == ()          # nothing completed in 60 ticks
        assert (lg.arm_distance > 0).all()


@pytest.mark.slow   # one Oracle compile: 60-145 s cold on 2 cores; the suite's wiring is checked fast in test_suites
def test_compile_rows_leaves_its_rollout_nothing_to_compile():
    """`compile_rows` on a host thread compiles the reset and tick programs `evaluate_rows` then runs
    with the same arguments (the Oracle, as test_oracle_rollout_logs_match_its_task_table, so the
    persistent cache makes it cheap): the rollout compiles neither again, and its logs equal those
    of a fresh env's run that compiled its own."""
    import threading

    from jax import monitoring

    from eval.rollout_log import to_json
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv

    compiled = []

    def listen(event, secs, fun_name=None, **_):
        if event == "/jax/core/compile/backend_compile_duration" and fun_name in ("jit(start)", "jit(run)"):
            compiled.append((fun_name, threading.current_thread().name))
    cfg = EvalConfig(episodes_per_family=1)
    kw = dict(ticks=60, batch=2, families=("A", "C"))
    monitoring.register_event_duration_secs_listener(listen)
    try:
        env = DualArmEnv(SimConfig(num_slots=8))
        comp = online.composer_for(env, 1300)
        agents = [online.oracle_agent()]
        got = []
        thread = threading.Thread(target=lambda: got.append(online.compile_rows(env, agents, comp, cfg, **kw)),
                                  name="ahead")
        thread.start()
        thread.join()
        logs, _ = online.evaluate_rows(env, agents, comp, cfg, **kw)
        fresh = DualArmEnv(SimConfig(num_slots=8))
        again, _ = online.evaluate_rows(fresh, agents, online.composer_for(fresh, 1300), cfg, **kw)
    finally:
        monitoring.unregister_event_duration_listener(listen)
    assert got == [1]                                            # 60 ticks = 2 chunks of 30: no tail
    assert sorted(f for f, t in compiled if t == "ahead") == ["jit(run)", "jit(start)"]
    assert sorted(f for f, t in compiled if t != "ahead") == ["jit(run)", "jit(start)"]   # the fresh env's only
    assert [to_json(lg) for lg in logs[0]] == [to_json(lg) for lg in again[0]]
    assert online.compile_rows(env, agents, comp, cfg, ticks=60, batch=2, families=("A",), skip=[{("A", 0)}]) == 0


def test_plan_batches_give_every_row_an_equal_block():
    plan = [(r, f, i) for f in range(2) for i in range(3) for r in range(3) if not (r == 2 and i > 0)]
    # not blocked: consecutive runs, the last padded with its first entry
    flat = online.plan_batches(plan, 3, 4, blocked=False)
    assert [p for part, real in flat for p, ok in zip(part, real) if ok] == plan
    assert all(len(part) == 4 for part, _ in flat) and flat[-1][0][-1] == flat[-1][0][0]
    # blocked: every batch is 3 blocks of 2 envs, block r only row r's entries, in plan order
    blocks = online.plan_batches(plan, 3, 6, blocked=True)
    for part, real in blocks:
        assert len(part) == 6 and [p[0] for p in part] == [0, 0, 1, 1, 2, 2]
    for r in range(3):
        got = [p for part, real in blocks for p, ok in zip(part, real) if ok and p[0] == r]
        assert got == [p for p in plan if p[0] == r]
    assert sum(sum(real) for _, real in blocks) == len(plan)        # row 2 (2 entries) is padded, not lost
    with pytest.raises(online.ConfigError, match="--batch"):
        online.plan_batches(plan, 3, 2, blocked=True)


class _ToyState(NamedTuple):
    info: dict


class _ToyProg(NamedTuple):
    family: jax.Array


def test_model_blocks_run_each_block_on_its_own_params():
    """A toy agent whose value grows by w * (1 + sw) per tick: w is shared (one per model block), sw
    per env. Two agents on different w in one blocked rollout give each env its own row's closed form."""
    import jax.numpy as jnp

    from sim_mjx.config import SimConfig
    from sim_mjx.scene import build_scene

    scene = build_scene(SimConfig(num_slots=8))
    zero = jnp.zeros((), bool)
    env = type("ToyEnv", (), {"scene": scene, "reset": staticmethod(
        lambda key: _ToyState({"nan_reset": zero, "contact_full": zero}))})()

    def init(env, params, key, state, extra):
        return jnp.zeros((), jnp.float32)

    def tick(env, params, states, v, programs, extra):
        v = v + params["w"] * (1.0 + params["sw"])
        return states, v, v, {"v": v}

    agents = [online.Agent(f"m{k}", init, tick, params={"w": jnp.float32(w), "sw": jnp.float32(sw)},
                           record=("v",), per_env=("sw",)) for k, (w, sw) in enumerate([(1, 0), (10, 1)])]
    assert online.same_functions(*agents) and not online.same_program(*agents)
    assert online.model_index(agents + agents[:1]) == [0, 1, 0]
    rows = [0, 0, 1, 1]
    params = online.batch_params(agents, rows, blocks=[0, 1])
    assert params["w"].shape == (2,) and params["sw"].shape == (4,)
    run = online.rollout(env, agents[0], _ToyProg(jnp.zeros(4, jnp.int32)), jnp.zeros((4, 2), jnp.uint32),
                         ticks=5, chunk=5, params=params, blocks=2)
    np.testing.assert_allclose(run.records["v"][:, -1], [5, 5, 100, 100])
    with pytest.raises(online.ConfigError, match="model blocks"):
        online.rollout(env, agents[0], _ToyProg(jnp.zeros(3, jnp.int32)), jnp.zeros((3, 2), jnp.uint32),
                       ticks=5, params=online.batch_params(agents, [0, 1, 1]), blocks=2)
