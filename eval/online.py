"""The Online protocol: closed-loop batched rollouts of any policy over families A–D -> rollout logs.

A policy under evaluation is an `Agent`: pure single-env functions that the
runner vmaps over envs and scans over ticks,

    init(env, params, key, state, extra) -> astate                      (one env; vmapped)
    tick(env, params, states, astates, programs, extras) -> (states, astates, Facts, info)

`tick` is batch-level (leading axis B on everything but `params`), so a policy
can skip work for the whole batch with one `lax.cond` (arms_jax.policy's
`batch_step`); `params` is a jit argument shared by all envs, except the keys
of a dict `params` that `Agent.per_env` names (eval.baselines' "switches", "force"):
`init` sees one env's value of those, `tick` the batch's [B, ...]. `tick` stages the person's appearances, decides, steps the env and returns
this tick's world `Facts` (read off the physics after the step, never the
policy's claims) plus an `info` dict of readouts (`Agent.record` names which
are kept per tick). `extra` is a per-episode pytree made on the host once
(e.g. the tokenized instructions of the split). `claims(astate)` reads the
policy's memory at the end (Hist); None = not recorded.

Episodes are seeded per (family, index) with `jax.random.fold_in`, so every
policy sees the same streams whatever the batch size, and a run is
deterministic on CPU. `evaluate` runs `EvalConfig.episodes_per_family`
episodes of each family and returns their `RolloutLog`s; the logs' specs come
from `eval.episode_spec` (the stream program and the run's own history).
`evaluate_rows` runs several agents that share one program (`same_functions`:
the same functions, differing in their per-env params, e.g. Table 2's
switchable rows, and possibly in their shared params, e.g. rows with weights
of their own, which then run as model blocks) as ONE rollout over (row,
family, episode) triples, each env with its row's params; an episode's seed
depends only on (family, index), so each row's logs equal its own `evaluate`
at the same batch size (its block's size, for model blocks).
"""
from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.errors import ConfigError, require
from arms_jax.plumbing.progress import bar
from eval import episode_spec as spec_lib
from eval.config import EvalConfig
from eval.metrics import ticks as to_ticks
from eval.rollout_log import MemoryClaim, RolloutLog, derive_served_actions, from_arrays
from sim_mjx import contacts, facts, objects, oracle, streams

FAMILY_INDEX = {f: i for i, f in enumerate(streams.FAMILIES)}


class Facts(NamedTuple):
    """World facts of one tick (one env): what the rollout log records."""
    slot_obj: jax.Array      # i32[S] object id per slot, -1 empty
    containment: jax.Array   # i32[S] receptacle index, -1 none
    held_by: jax.Array       # i32[S] arm holding the slot's object, -1 none
    arm_speed: jax.Array     # f32[2] pinch-point speed (m/s)
    min_dist: jax.Array      # f32 arm–arm signed distance (m)
    primitive: jax.Array     # i32[2] executed primitive per arm


UNKNOWN_PINCH = np.full((2, 3), np.nan, np.float32)   # before the first step: speed unknown (0)


def world_facts(env, state, prev_pinch: jax.Array, primitive: jax.Array) -> tuple[Facts, jax.Array]:
    """Facts of `state` (after the step) and its pinch points [2,3] for the next tick's speed
    (`prev_pinch` = UNKNOWN_PINCH on the first tick, as sim_mjx.oracle does)."""
    scene, data, info = env.scene, state.pipeline_state, state.info
    present = info["slot_present"]
    rest_h = objects.rest_heights(info["slot_class"])
    proprio = state.obs["proprio"]
    f = Facts(slot_obj=jnp.where(present, info["slot_uid"], -1),
              containment=facts.containment(scene, data, present, rest_h),
              held_by=facts.held_by(scene, data, present, rest_h, jnp.stack([proprio[6], proprio[13]])),
              arm_speed=facts.arm_speed(scene, data, prev_pinch),
              min_dist=contacts.arm_distance(scene, env.model_for(info), data),
              primitive=jnp.asarray(primitive, jnp.int32))
    return f, facts.pinch_points(scene, data)


@dataclasses.dataclass(frozen=True, eq=False)
class Agent:
    """A policy under evaluation (see the module docstring). Hashed by identity; the compiled rollout is
    cached per (init, tick, record, per_env), so agents that share those functions (rows that differ only
    in `params`, e.g. eval.baselines' switches) share one program.

    per_env: keys of `params` (a dict) that are per-env settings: `init` gets one env's value, `tick`
    the batch's (leading axis B); agents that differ only there run in one batch (`evaluate_rows`)."""
    name: str
    init: Callable[..., Any]
    tick: Callable[..., tuple]
    params: Any = None
    record: tuple[str, ...] = ()
    claims: Optional[Callable[[Any], tuple[MemoryClaim, ...]]] = None
    host_extra: Optional[Callable[[Any, str], Any]] = None    # (programs [B] host, split) -> extra [B, ...]
    per_env: tuple[str, ...] = ()


# ---------------------------------------------------------------- the oracle as an Agent

ORACLE_RECORD = ("trigger", "recall_target", "collision", "paused", "arm_mode", "arm_slot", "arm_dest")


def oracle_agent(cfg: oracle.OracleConfig = oracle.OracleConfig()) -> Agent:
    """The scripted oracle (sim_mjx.oracle): the ceiling row; its info carries every module's label."""
    def init(env, params, key, state, extra):
        return oracle.init(env.scene)

    def one(env, state, os, program):
        state, os, rec = oracle.tick(env, cfg, state, os, program)
        f = Facts(rec.slot_obj, rec.containment, rec.held_by, rec.arm_speed, rec.min_dist, rec.primitive)
        return state, os, f, {k: getattr(rec, k) for k in ORACLE_RECORD}

    def tick(env, params, states, oss, programs, extras):
        return jax.vmap(lambda s, o, p: one(env, s, o, p))(states, oss, programs)

    def claims(os) -> tuple[MemoryClaim, ...]:
        n = int(os.hist_n)
        return tuple(MemoryClaim(int(os.hist_arm[k]), "stow" if int(os.hist_dest[k]) >= 0 else "move",
                                 int(os.hist_uid[k]), k) for k in range(n))
    return Agent("Oracle", init, tick, record=ORACLE_RECORD, claims=claims)


# ---------------------------------------------------------------- batched rollouts

def episode_keys(seed: int, families: Sequence[int], indices: Sequence[int]) -> jax.Array:
    """[B, 2] keys of episodes (family, index): independent of how episodes are batched."""
    base = jax.random.PRNGKey(seed)
    return jnp.stack([jax.random.fold_in(jax.random.fold_in(base, int(f)), int(i))
                      for f, i in zip(families, indices)])


@functools.lru_cache(maxsize=8)
def _composer_fn(comp: streams.Composer):
    def one(key, family):
        k_prog, k_env = jax.random.split(key)
        return streams.compose(k_prog, family, comp), k_env
    return jax.jit(jax.vmap(one))


def compose_episodes(comp: streams.Composer, seed: int, families: Sequence[int], indices: Sequence[int]):
    """(programs [B], env reset keys [B]) of the given episodes."""
    return _composer_fn(comp)(episode_keys(seed, families, indices), jnp.asarray(families, jnp.int32))


def _runner(env, agent: Agent, chunk: int, blocks: int = 1):
    """(start, run) jitted for `agent`: cached per its functions, not the Agent, so `params` may differ;
    blocks > 1: the batch is that many equal blocks of envs, each on its own shared params."""
    return _compiled(env, agent.init, agent.tick, agent.record, tuple(agent.per_env), chunk, blocks)


def _shared_params(agent: Agent):
    if not agent.per_env:
        return agent.params
    return {k: v for k, v in agent.params.items() if k not in agent.per_env}


def same_program(a: Agent, b: Agent) -> bool:
    """Whether `a` and `b` can run in one batch on one set of shared params: the same functions (init,
    tick, claims, host_extra, per_env), the same shared params (the very same arrays), per-env
    params of one structure."""
    if not same_functions(a, b):
        return False
    la, lb = jax.tree.leaves(_shared_params(a)), jax.tree.leaves(_shared_params(b))
    return all(x is y for x, y in zip(la, lb))


def same_functions(a: Agent, b: Agent) -> bool:
    """Whether `a` and `b` can run in one batch, each block of envs on its own shared params (model
    blocks, `evaluate_rows`): the same functions and per-env keys, shared params of one structure,
    shapes and dtypes (so they stack), per-env params of one structure."""
    if not all(getattr(a, k) is getattr(b, k) for k in ("init", "tick", "claims", "host_extra")):
        return False
    if a.record != b.record or tuple(a.per_env) != tuple(b.per_env):
        return False
    la, ta = jax.tree.flatten(_shared_params(a))
    lb, tb = jax.tree.flatten(_shared_params(b))
    if ta != tb or len(la) != len(lb) or not all(
            np.shape(x) == np.shape(y) and jnp.result_type(x) == jnp.result_type(y) for x, y in zip(la, lb)):
        return False
    return all(jax.tree.structure(a.params[k]) == jax.tree.structure(b.params[k]) for k in a.per_env)


def group_agents(agents: Sequence[Agent]) -> list[list[int]]:
    """Indices of `agents` grouped by `same_functions` (first-seen order): each group can be one rollout
    (rows on other shared params, e.g. their own trained weights, as model blocks)."""
    groups: list[list[int]] = []
    for i, a in enumerate(agents):
        for g in groups:
            if same_functions(agents[g[0]], a):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def model_index(agents: Sequence[Agent]) -> list[int]:
    """Per agent, the index of its shared params among the distinct ones (first-seen order)."""
    seen: list[int] = []
    out = []
    for i, a in enumerate(agents):
        m = next((j for j, k in enumerate(seen) if same_program(agents[k], a)), None)
        if m is None:
            seen.append(i)
            m = len(seen) - 1
        out.append(m)
    return out


def batch_params(agents: Sequence[Agent], rows: Sequence[int], blocks: Optional[Sequence[int]] = None):
    """The params of a batch whose env b runs agents[rows[b]] (agents of one program): the shared ones
    of agents[0], each per-env key stacked to [B, ...] (B = len(rows)).

    blocks: agent indices, one per model block (`evaluate_rows`): the batch is len(blocks) equal blocks
    of envs, block m running agents[blocks[m]]'s shared params, which are stacked to [M, ...]."""
    a0 = agents[0]
    rows = [int(r) for r in rows]
    shared = _shared_params(a0)
    if blocks is not None and len(blocks) > 1:
        per = len(rows) // len(blocks)
        require(per * len(blocks) == len(rows), "batch_params rows", f"{len(blocks)} equal blocks",
                len(rows), ConfigError)
        shared = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
                              *[_shared_params(agents[m]) for m in blocks])
    if not a0.per_env:
        return shared
    require(isinstance(a0.params, dict), f"{a0.name} params", "a dict when Agent.per_env is set",
            type(a0.params).__name__, ConfigError)
    out = dict(shared)
    for k in a0.per_env:
        out[k] = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(xs[r]) for r in rows]),
                              *[a.params[k] for a in agents])
    return out


def _blocked(tree, m: int):
    """[B, ...] -> [m, B / m, ...] on every leaf."""
    return jax.tree.map(lambda x: x.reshape((m, x.shape[0] // m) + x.shape[1:]), tree)


def _unblocked(tree):
    """[m, B / m, ...] -> [B, ...] on every leaf."""
    return jax.tree.map(lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:]), tree)


@functools.lru_cache(maxsize=16)
def _compiled(env, init, tick_fn, record: tuple, per_env: tuple, chunk: int, blocks: int = 1):
    # sim_mjx.expert caches per-scene constants on first use; building them inside a trace would
    # cache tracers that a later trace (another chunk length, the video run) then leaks. Build them
    # eagerly here first.
    from sim_mjx import expert
    expert._constants(env.scene)

    def blocked_params(params):
        # model blocks: shared params are [M, ...] already, per-env ones [B, ...] -> [M, B / M, ...]
        if not per_env:
            return params
        return {k: (_blocked(v, blocks) if k in per_env else v) for k, v in params.items()}

    def step_batch(params, s, a, programs, extra):
        if blocks == 1:
            return tick_fn(env, params, s, a, programs, extra)
        # one program for every block, each on its own shared params (vmapped over the block axis)
        fn = lambda p, s_, a_, pr, x: tick_fn(env, p, s_, a_, pr, x)  # noqa: E731
        return _unblocked(jax.vmap(fn)(blocked_params(params), *(_blocked(t, blocks) for t in (s, a, programs,
                                                                                                extra))))

    def run(params, states, astates, programs, extra):
        def tick(carry, _):
            s, a = carry
            s, a, f, info = step_batch(params, s, a, programs, extra)
            rec = {k: info[k] for k in record}
            rec["nan_reset"] = s.info["nan_reset"]
            rec["contact_full"] = s.info["contact_full"]
            return (s, a), (f, rec)
        (s, a), out = jax.lax.scan(tick, (states, astates), None, length=chunk)
        return s, a, out

    def start(params, keys, extra):
        def one(p, k, x):
            k_env, k_pol = jax.random.split(k)
            s = env.reset(k_env)
            return s, init(env, p, k_pol, s, x)
        axes = {k: (0 if k in per_env else None) for k in params} if per_env else None
        envs = lambda p, ks, xs: jax.vmap(one, in_axes=(axes, 0, 0))(p, ks, xs)  # noqa: E731
        if blocks == 1:
            return envs(params, keys, extra)
        return _unblocked(jax.vmap(envs)(blocked_params(params), _blocked(keys, blocks), _blocked(extra, blocks)))
    return jax.jit(start), jax.jit(run, donate_argnums=(1, 2))


def _chunk_length(ticks: int, chunk: int) -> int:
    """The largest divisor of `ticks` that is <= chunk (one compiled length), unless that is
    under a quarter of `chunk`, then `chunk` itself (the tail compiles a second length)."""
    chunk = max(1, min(chunk, ticks))
    d = max(k for k in range(1, chunk + 1) if ticks % k == 0)
    return d if d >= max(1, chunk // 4) else chunk


class Run(NamedTuple):
    """Host arrays of one batched rollout: facts [B, T, ...], records [B, T, ...], final agent states."""
    facts: Facts
    records: dict
    final: Any
    programs: Any
    seconds: float


def _rollout_setup(env, agent: Agent, programs, ticks: int, chunk: int, split: str, params, blocks: int):
    """What `rollout` runs with: (chunk, host programs, params, extra, start, run)."""
    require(ticks >= 1, "stream.ticks", "an int >= 1", ticks, ConfigError)
    chunk = _chunk_length(ticks, chunk)
    host_programs = jax.tree.map(np.asarray, programs)
    B = int(host_programs.family.shape[0])
    if params is None:
        params = batch_params([agent], [0] * B)
    extra = agent.host_extra(host_programs, split) if agent.host_extra is not None else jnp.zeros((B,))
    require(B % blocks == 0, "rollout batch", f"a multiple of its {blocks} model blocks", B, ConfigError)
    start, run = _runner(env, agent, chunk, blocks)
    return chunk, host_programs, params, extra, start, run


def rollout(env, agent: Agent, programs, keys: jax.Array, ticks: int, chunk: int = 50, split: str = "heldout",
            desc: str = "", params=None, blocks: int = 1) -> Run:
    """Run `agent` on a batch of B programs (keys [B, 2]) for `ticks` ticks from reset (chunks of
    `chunk` ticks). params: the batch's params (`batch_params`: per-env keys [B, ...]); default
    `agent.params` with its per-env keys broadcast to every env. blocks: M > 1 when the batch is M
    equal blocks of envs whose shared params are stacked [M, ...] (`batch_params(..., blocks=)`)."""
    chunk, host_programs, params, extra, start, run = _rollout_setup(env, agent, programs, ticks, chunk, split,
                                                                     params, blocks)
    t0 = time.perf_counter()
    states, astates = start(params, keys, extra)
    outs = []
    done = 0
    with bar(total=ticks, desc=desc or agent.name, unit="tick") as pb:
        while done < ticks:
            n = min(chunk, ticks - done)
            if n != chunk:   # the tail: a second compiled length (only when ticks % chunk != 0)
                _, run_tail = _runner(env, agent, n, blocks)
                states, astates, out = run_tail(params, states, astates, programs, extra)
            else:
                states, astates, out = run(params, states, astates, programs, extra)
            outs.append(jax.tree.map(np.asarray, out))
            done += n
            pb.update(n)
    f = jax.tree.map(lambda *xs: np.concatenate(xs, 0).swapaxes(0, 1), *[o[0] for o in outs])
    rec = {k: np.concatenate([o[1][k] for o in outs], 0).swapaxes(0, 1) for k in outs[0][1]}
    final = jax.tree.map(np.asarray, astates)
    return Run(facts=f, records=rec, final=final, programs=host_programs, seconds=time.perf_counter() - t0)


def compile_rollout(env, agent: Agent, programs, keys: jax.Array, ticks: int, chunk: int = 50,
                    split: str = "heldout", params=None, blocks: int = 1) -> int:
    """Compile, without running it, what `rollout` with the same arguments runs: its reset, its
    chunk of ticks and (when `ticks` is no multiple of the chunk) its tail. The reset runs once, for
    the states the chunk is compiled against; nothing else executes. A later `rollout` call with
    these shapes reuses the executables (jit's own cache), so a caller can compile one rollout on a
    host thread while the device runs another. Returns the number of tick programs compiled."""
    chunk, _, params, extra, start, run = _rollout_setup(env, agent, programs, ticks, chunk, split, params, blocks)
    states, astates = start(params, keys, extra)
    run.lower(params, states, astates, programs, extra).compile()
    if ticks % chunk:
        _, run_tail = _runner(env, agent, ticks % chunk, blocks)
        run_tail.lower(params, states, astates, programs, extra).compile()
    return 1 + bool(ticks % chunk)


def _one(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def logs_from_run(run: Run, agent: Agent, cfg: EvalConfig, ctrl_dt: float, episodes: Sequence[int],
                  receptacle_xy: Optional[np.ndarray] = None) -> list[RolloutLog]:
    """One `RolloutLog` per env of `run`: facts -> served actions -> spec (history-resolved recalls)."""
    settle = to_ticks(cfg.settle_s, ctrl_dt)
    f = run.facts
    logs = []
    for i, ep in enumerate(episodes):
        so, co, hb = f.slot_obj[i], f.containment[i], f.held_by[i]
        served = derive_served_actions(so, co, hb, settle)
        spec = spec_lib.episode_spec(_one(run.programs, i), ep, window_s=cfg.timeliness_window_s,
                                     ctrl_dt=ctrl_dt, served=served, receptacle_xy=receptacle_xy)
        claims = agent.claims(_one(run.final, i)) if agent.claims is not None else None
        logs.append(from_arrays(spec, arm_distance=f.min_dist[i], arm_speed=f.arm_speed[i],
                                primitive=np.clip(f.primitive[i], 0, None), slot_obj=so, containment=co,
                                held_by=hb, ctrl_dt=ctrl_dt, settle_ticks=settle, claims=claims))
    return logs


def episode_plan(cfg: EvalConfig, families: Sequence[str] = streams.FAMILIES,
                 episodes: Optional[int] = None, first: int = 0) -> list[tuple[int, int]]:
    """(family index, episode index) of every episode, family-major; indices first .. first + n - 1
    (a later `first` continues or shards an evaluation: episodes are seeded by index)."""
    n = cfg.episodes_per_family if episodes is None else episodes
    require(n >= 1, "eval.episodes_per_family", "an int >= 1", n, ConfigError)
    bad = [f for f in families if f not in FAMILY_INDEX]
    require(not bad, "eval.families", f"letters from {streams.FAMILIES}", bad, ConfigError)
    require(first >= 0, "eval first episode", "an int >= 0", first, ConfigError)
    return [(FAMILY_INDEX[f], i) for f in families for i in range(first, first + n)]


def evaluate(env, agent: Agent, comp: streams.Composer, cfg: EvalConfig, *, ticks: int, batch: int,
             families: Sequence[str] = streams.FAMILIES, episodes: Optional[int] = None, chunk: int = 50,
             keep_runs: bool = False, first: int = 0) -> tuple[list[RolloutLog], dict]:
    """Every episode of the plan in batches of `batch` envs. Returns (logs [E], stats).

    stats: {"episodes", "ticks", "seconds", "episodes_per_s", "nan_resets", "contact_full_ticks"
    (ticks whose contacts filled the MJX contact budget, sim.max_contact_points), "rollout_rows" (1),
    "records" (per-tick readouts [E, T, ...] when keep_runs), "programs" (host programs [E] when
    keep_runs)}. The one-row case of `evaluate_rows` (same batches, same program).
    """
    logs, stats = evaluate_rows(env, [agent], comp, cfg, ticks=ticks, batch=batch, families=families,
                                episodes=episodes, chunk=chunk, keep_runs=keep_runs, first=first)
    return logs[0], stats[0]


def evaluate_rows(env, agents: Sequence[Agent], comp: streams.Composer, cfg: EvalConfig, *, ticks: int,
                  batch: int, families: Sequence[str] = streams.FAMILIES, episodes: Optional[int] = None,
                  chunk: int = 50, keep_runs: bool = False, first: int = 0,
                  skip: Optional[Sequence[set]] = None,
                  on_batch: Optional[Callable[[list[tuple[int, RolloutLog]]], None]] = None,
                  model_blocks: Optional[bool] = None) -> tuple[list[list[RolloutLog]], list[dict]]:
    """The plan's episodes of every agent (R agents of one program, `same_functions`) as ONE rollout:
    the R x E (row, family, episode) triples, episode-major with the rows interleaved, in batches
    of `batch` envs, env b running its row's per-env params (`batch_params`). Episodes are seeded
    by (family, index) alone, so row r's logs equal `evaluate(env, agents[r], ...)` at this batch.
    Agents on different shared params (rows with their own trained weights) run as model blocks
    (`plan_batches`): each batch is R equal blocks of batch // R envs, one per row, the tick vmapped
    over the blocks with each block's params, so every row of the group still runs in one program.
    model_blocks: False runs each model's rows as a rollout of their own instead; None (default)
    picks blocks on an accelerator only: under the block vmap the policy's batch-level `lax.cond`
    (skip the backbone when no env wakes) becomes a select, which a latency-bound GPU hides and a
    compute-bound CPU pays for (docs/BENCHMARKS.md, "Rows on their own weights").

    skip: per row, (family letter, episode index) pairs it already has (a resumed evaluation): they
    leave the plan. on_batch: called after every batch with its (row index, log) pairs, so a caller
    can keep them before the next batch runs (an interrupted evaluation loses one batch at most).

    Returns (logs [R][E], stats [R]): per row {"episodes" (its E), "ticks", "seconds" and
    "episodes_per_s" (of the whole shared rollout: R x E episodes), "nan_resets" and
    "contact_full_ticks" (its own),
    "rollout_rows" (R), "rollout_agents" (indices of the agents in its rollout), "model_blocks",
    "records" [E, T, ...] and "programs" [E] (its own, when keep_runs)}.
    """
    models, model_blocks = _check_rows(agents, comp, model_blocks)
    a0 = agents[0]
    if len(set(models)) > 1 and not model_blocks:    # one rollout per model, its rows together
        out_logs: list = [None] * len(agents)
        out_stats: list = [None] * len(agents)
        for m in sorted(set(models)):
            ids = [i for i, k in enumerate(models) if k == m]
            lg, stt = evaluate_rows(env, [agents[i] for i in ids], comp, cfg, ticks=ticks, batch=batch,
                                    families=families, episodes=episodes, chunk=chunk, keep_runs=keep_runs,
                                    first=first, skip=None if skip is None else [skip[i] for i in ids],
                                    on_batch=None if on_batch is None else
                                    (lambda done, ids=ids: on_batch([(ids[r], g) for r, g in done])))
            for i, a, b in zip(ids, lg, stt):
                out_logs[i], out_stats[i] = a, dict(b, rollout_agents=ids)
        return out_logs, out_stats
    R = len(agents)
    plan = _rows_plan(R, cfg, families, episodes, first, skip)
    # rows on different shared params (their own weights) run as model blocks: one block per row
    blocked = len(set(models)) > 1
    rxy = spec_lib.receptacle_xy(env.scene)
    logs: list[list[RolloutLog]] = [[] for _ in range(R)]
    seconds, nan_resets, full_ticks, kept, kept_rows = 0.0, [0] * R, [0] * R, [], []
    name = a0.name if R == 1 else f"{a0.name} +{R - 1} rows"
    done_n = 0
    for part, real in plan_batches(plan, R, batch, blocked):
        rows_p, idx_p = [p[0] for p in part], [p[2] for p in part]
        programs, keys, params = _batch_inputs(agents, comp, cfg, part, blocked)
        done_n += int(sum(real))
        run = rollout(env, a0, programs, keys, ticks, chunk=chunk, split=cfg.split,
                      desc=f"{name} {done_n}/{len(plan)}", params=params, blocks=R if blocked else 1)
        sel = np.flatnonzero(real)
        if len(sel) < len(part):              # padding envs (one compiled batch size): dropped
            run = Run(*(jax.tree.map(lambda x: np.asarray(x)[sel], v) if k != "seconds" else v
                        for k, v in run._asdict().items()))
        rows, idx = [rows_p[j] for j in sel], [idx_p[j] for j in sel]
        seconds += run.seconds
        nan = run.records["nan_reset"].reshape(len(sel), -1).sum(1)
        full = run.records["contact_full"].reshape(len(sel), -1).sum(1)
        done = []
        for r, lg, n, c in zip(rows, logs_from_run(run, a0, cfg, env.cfg.ctrl_dt, idx, rxy), nan, full):
            logs[r].append(lg)
            done.append((r, lg))
            nan_resets[r] += int(n)
            full_ticks[r] += int(c)
        if on_batch is not None:
            on_batch(done)
        if keep_runs:
            kept.append(run)
            kept_rows += rows
    if keep_runs:   # every batch's records and programs, once; each row takes its envs
        all_records = {k: np.concatenate([k_.records[k] for k_ in kept]) for k in kept[0].records}
        all_programs = jax.tree.map(lambda *xs: np.concatenate(xs), *[k_.programs for k_ in kept])
    stats = []
    for r in range(R):
        st = {"episodes": len(logs[r]), "ticks": ticks, "seconds": seconds,
              "episodes_per_s": len(plan) / seconds if seconds > 0 else None, "nan_resets": nan_resets[r],
              "contact_full_ticks": full_ticks[r],
              "rollout_rows": R, "rollout_agents": list(range(R)), "model_blocks": blocked}
        if keep_runs:
            sel = np.asarray(kept_rows) == r
            st["records"] = {k: v[sel] for k, v in all_records.items()}
            st["programs"] = jax.tree.map(lambda x: x[sel], all_programs)
        stats.append(st)
    return logs, stats


def _check_rows(agents: Sequence[Agent], comp: streams.Composer, model_blocks: Optional[bool]):
    """(model index per agent, model_blocks resolved) of an `evaluate_rows` group, checked."""
    comp.check()
    require(len(agents) >= 1, "evaluate_rows agents", "at least one Agent", len(agents), ConfigError)
    odd = [a.name for a in agents[1:] if not same_functions(agents[0], a)]
    require(not odd, "evaluate_rows agents", f"agents sharing {agents[0].name}'s program (same_functions)", odd,
            ConfigError)
    return model_index(agents), (jax.default_backend() != "cpu") if model_blocks is None else model_blocks


def _rows_plan(R: int, cfg: EvalConfig, families: Sequence[str], episodes: Optional[int], first: int,
               skip: Optional[Sequence[set]]) -> list[tuple[int, int, int]]:
    """The (row, family index, episode) triples R rows run, episode-major, less each row's `skip`."""
    skip = [set()] * R if skip is None else [set(x) for x in skip]
    require(len(skip) == R, "evaluate_rows skip", f"one set per agent ({R})", len(skip), ConfigError)
    return [(r, f, i) for f, i in episode_plan(cfg, families, episodes, first) for r in range(R)
            if (streams.FAMILIES[f], i) not in skip[r]]


def _batch_inputs(agents: Sequence[Agent], comp: streams.Composer, cfg: EvalConfig, part: Sequence[tuple],
                  blocked: bool):
    """(programs, keys, params) of one `plan_batches` batch."""
    programs, keys = compose_episodes(comp, cfg.seed, [p[1] for p in part], [p[2] for p in part])
    params = batch_params(agents, [p[0] for p in part], blocks=list(range(len(agents))) if blocked else None)
    return programs, keys, params


def compile_rows(env, agents: Sequence[Agent], comp: streams.Composer, cfg: EvalConfig, *, ticks: int,
                 batch: int, families: Sequence[str] = streams.FAMILIES, episodes: Optional[int] = None,
                 chunk: int = 50, first: int = 0, skip: Optional[Sequence[set]] = None,
                 model_blocks: Optional[bool] = None) -> int:
    """Compile, without running them, the programs `evaluate_rows` with the same arguments runs (its
    first batch's reset, chunk and tail: every batch of a group runs the same programs), so a caller
    can compile one group on a host thread while the device runs another (`compile_rollout`).
    Returns the number of tick programs compiled (0: nothing is planned)."""
    models, model_blocks = _check_rows(agents, comp, model_blocks)
    blocked = len(set(models)) > 1
    if blocked and not model_blocks:    # one rollout per model, all one program: the first model's
        ids = [i for i, k in enumerate(models) if k == models[0]]
        agents, skip = [agents[i] for i in ids], None if skip is None else [skip[i] for i in ids]
        blocked = False
    plan = _rows_plan(len(agents), cfg, families, episodes, first, skip)
    if not plan:
        return 0
    part, _ = plan_batches(plan, len(agents), batch, blocked)[0]
    programs, keys, params = _batch_inputs(agents, comp, cfg, part, blocked)
    return compile_rollout(env, agents[0], programs, keys, ticks, chunk=chunk, split=cfg.split, params=params,
                           blocks=len(agents) if blocked else 1)


def plan_batches(plan: Sequence[tuple], rows: int, batch: int, blocked: bool) -> list[tuple[list, list[bool]]]:
    """The batches of an `evaluate_rows` plan ((row, family, episode) triples): (entries [B], real [B]),
    padded to one batch size with repeats of a real entry (real False; their results are dropped).

    Not blocked: consecutive runs of `batch` entries. Blocked (rows on their own params): every batch
    is `rows` equal blocks of batch // rows envs, block r holding row r's next entries in plan order."""
    if not blocked:
        out = []
        for b0 in range(0, len(plan), batch):
            part = list(plan[b0:b0 + batch])
            pad = batch - len(part)
            out.append((part + part[:1] * pad, [True] * len(part) + [False] * pad))
        return out
    per = batch // rows
    require(per >= 1, "--batch", f"at least one env per row of the rollout ({rows} rows)", batch, ConfigError)
    queues = [[p for p in plan if p[0] == r] for r in range(rows)]
    n = max(-(-len(q) // per) for q in queues)
    out = []
    for k in range(n):
        part, real = [], []
        for r, q in enumerate(queues):
            take = q[k * per:(k + 1) * per]
            fill = take[:1] or q[-1:] or [(r, 0, 0)]    # a row with nothing left repeats an entry of its own
            part += take + fill * (per - len(take))
            real += [True] * len(take) + [False] * (per - len(take))
        out.append((part, real))
    return out


def composer_for(env, ticks: int, split: str = "heldout", path: Optional[str] = None,
                 skill_ticks: int = streams.Composer.skill_ticks) -> streams.Composer:
    """The stream composer of `env`'s slot layout, `ticks` long, drawing paraphrases of `split`
    (`skill_ticks` spaces its events, as `stream.skill_ticks`); checked to fit every family."""
    n_para = max(streams.language.num_paraphrases(k, split, path) for k in range(len(streams.language.KINDS)))
    comp = streams.Composer(slot_kind=tuple(env.scene.slot_kind), length=ticks, paraphrases=n_para,
                            skill_ticks=skill_ticks)
    comp.check()
    return comp
