"""The real-time runtime: the gate at camera rate and the backbone at its own rate, in two workers.

    parts = arms_two_rate(policy)                    # or any TwoRate(fast, slow, apply)
    rt = Runtime(parts, params, pstate, source, rate_hz=50.0)
    result = rt.run(ticks=500)                       # RunResult: per-tick log + latency / jitter stats

Two threads share one `ContextBuffer`:

* the **tick worker** (the caller's thread) runs every 1/rate_hz s: apply the
  decision waiting in the mailbox (if any), `source.observe()`, the fast path
  (gate + embodied-state head + per-arm queue pop -> action), wait for the
  device, `source.actuate(action)`, then publish the tick's context snapshot
  and, when the fast path says the backbone is needed (`events["wake"]`), a
  wake request stamped with the tick;
* the **decision worker** (a daemon thread) sleeps until a wake request is
  pending, takes the newest snapshot, runs the slow path (backbone ->
  decision), waits for the device and posts the decision to the mailbox.

Neither waits for the other: the tick worker only takes a lock for a few
dictionary updates, and the decision worker computes on a snapshot. JAX
releases the GIL while a computation runs, so the two overlap on the device
or on other CPU cores. One decision is in flight at a time; the next one is
computed from a snapshot taken after the previous one was applied, so two
decisions never act on the same stale state. Wake requests that arrive while
the backbone is busy are served together by the next decision.

Latency of a wake at tick k (wall clock, device work synchronised):
`decision_ms` = start of tick k -> decision ready (the backbone's output is on
the host side of `block_until_ready`); `applied_ms` = start of tick k ->
start of the tick that applies it (quantised by the tick period: the decision
acts from that tick's action on). Jitter = tick start minus its schedule.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any, Callable, Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.errors import ConfigError


class Source(Protocol):
    """What the runtime drives: a camera + proprio stream and the arms' actuators."""

    def observe(self) -> Any:
        """The observation of the current tick (e.g. arms_jax.observation.PolicyObs)."""

    def actuate(self, action: np.ndarray) -> None:
        """Send the tick's action f32[14] (ALOHA order) and advance to the next tick."""


@dataclasses.dataclass(frozen=True)
class TwoRate:
    """A policy split into its two rates (each callable may be jitted; all are pure).

    fast(params, pstate, obs) -> (action f32[14], pstate, events): every tick. events holds
      "wake" bool[] (the backbone is needed), "fire" bool[] (a gate turned on this tick) and
      "snapshot" (the context the slow path reads).
    slow(params, snapshot) -> decision: the backbone, only on wake.
    apply(pstate, decision) -> pstate: fold a decision into the state of a later tick.
    """
    fast: Callable[[Any, Any, Any], tuple[Any, Any, dict]]
    slow: Callable[[Any, Any], Any]
    apply: Callable[[Any, Any], Any]


def rebase(current: Any, base: Any, decided: Any) -> Any:
    """The edits the slow path made (`base` -> `decided`) replayed onto `current`, element by element.

    The backbone decided on the snapshot `base`; meanwhile ticks moved the state on to
    `current`. Wherever the decision changed a value it wins; everywhere else the newer
    tick's value stays (an arm that finished meanwhile stays finished).
    """
    return jax.tree.map(lambda c, b, d: jnp.where(d != b, d, c), current, base, decided)


def arms_two_rate(policy) -> TwoRate:
    """The ARMS policy (arms_jax.policy.Policy) as jitted fast / slow / apply paths.

    fast = perceive (gate, state head, memory write + recall) and act (queue pop);
    slow = decide (context -> backbone -> per-arm modes, targets, flow chunk) on the
    snapshot (state after perceive, obs without the world handle, the percept);
    apply = `rebase` of the decision onto the current state. Ticks where a decision is
    applied match `policy.step` with the backbone run one or more ticks late.
    """
    def fast(params, ps, obs):
        ps, p = policy.perceive(params, ps, obs)
        snapshot = {"state": ps, "obs": obs._replace(world=None), "percept": p}
        action, ps, _ = policy.act(ps, obs, p)
        events = {"wake": p["wake"], "fire": p["fire"].any(), "snapshot": snapshot}
        return action, ps, events

    def slow(params, snap):
        return {"base": snap["state"], "decided": policy.decide(params, snap["state"], snap["obs"],
                                                                snap["percept"])}

    def apply(ps, dec):
        return rebase(ps, dec["base"], dec["decided"])
    return TwoRate(fast=jax.jit(fast), slow=jax.jit(slow), apply=jax.jit(apply))


# ----------------------------------------------------------------------------- clock

class WallClock:
    """perf_counter time; `sleep_until` sleeps the calling thread."""
    paced = True

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        dt = t - time.perf_counter()
        if dt > 0:
            time.sleep(dt)


class FreeRunClock(WallClock):
    """Wall-clock time without pacing: each tick starts as soon as the previous one ends (jitter reads 0)."""
    paced = False

    def sleep_until(self, t: float) -> None:
        return None


# ----------------------------------------------------------------------------- shared buffer

@dataclasses.dataclass
class _Wake:
    tick: int
    start: float
    fire: bool


@dataclasses.dataclass
class _Decision:
    value: Any
    snapshot_tick: int
    served: list          # [_Wake] this decision answers
    ready: float          # clock time when the device finished
    compute_s: float


class ContextBuffer:
    """State shared by the two workers, behind one condition variable.

    latest: (tick, snapshot) published by the tick worker; pending: wake requests not yet
    taken; mailbox: the decision waiting to be applied; applied_tick: the tick that applied
    the last decision (the next decision must read a snapshot from that tick or later).
    """

    def __init__(self):
        self.cv = threading.Condition()
        self.latest: Optional[tuple[int, Any]] = None
        self.pending: list[_Wake] = []
        self.mailbox: Optional[_Decision] = None
        self.in_flight = False      # a decision is being computed or waits in the mailbox
        self.applied_tick = -1
        self.stop = False
        self.error: Optional[BaseException] = None

    def _can_take(self) -> bool:
        return (bool(self.pending) and not self.in_flight and self.latest is not None
                and self.latest[0] >= self.applied_tick)


# ----------------------------------------------------------------------------- results

def _pct(x: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(x, float), q)) if len(x) else float("nan")


@dataclasses.dataclass
class RunResult:
    """What one run measured (times in seconds, from the runtime's clock).

    Per tick [T]: start, scheduled, end, wake, fire, applied (the decision's id applied at
    the start of that tick, -1 none). Per decision [D]: snapshot_tick, applied_tick,
    compute_s, ready. Per wake [W] (served): tick, fire, decision (id), decision_s, applied_s.
    slow_calls: backbone evaluations; fast_calls: ticks run.
    """
    dt: float
    start: np.ndarray
    scheduled: np.ndarray
    end: np.ndarray
    wake: np.ndarray
    fire: np.ndarray
    applied: np.ndarray
    decisions: list[dict]
    wakes: list[dict]
    slow_calls: int
    fast_calls: int
    final_state: Any = None

    def summary(self, what: str = "fire") -> dict[str, float]:
        """Latency (ms) over gate firings (`what="fire"`) or every wake (`"wake"`), tick time and jitter."""
        ws = [w for w in self.wakes if w["fire"]] if what == "fire" else self.wakes
        dec = [1e3 * w["decision_s"] for w in ws]
        app = [1e3 * w["applied_s"] for w in ws]
        lag = [w["applied_tick"] - w["tick"] for w in ws]
        tick_ms = 1e3 * (self.end - self.start)
        jitter_ms = 1e3 * (self.start - self.scheduled)
        period_ms = 1e3 * np.diff(self.start)
        return {
            "triggers": len(ws), "decision_ms_p50": _pct(dec, 50), "decision_ms_p95": _pct(dec, 95),
            "applied_ms_p50": _pct(app, 50), "applied_ms_p95": _pct(app, 95),
            "lag_ticks_max": float(max(lag)) if lag else float("nan"),
            "backbone_ms_p50": _pct([1e3 * d["compute_s"] for d in self.decisions], 50),
            "tick_ms_p50": _pct(tick_ms, 50), "tick_ms_p95": _pct(tick_ms, 95),
            "jitter_ms_p50": _pct(np.abs(jitter_ms), 50), "jitter_ms_p95": _pct(np.abs(jitter_ms), 95),
            "period_ms_p95": _pct(period_ms, 95), "overruns": int((tick_ms > 1e3 * self.dt).sum()),
            "ticks": self.fast_calls, "backbone_calls": self.slow_calls,
            "achieved_hz": float((len(self.start) - 1) / (self.start[-1] - self.start[0]))
            if len(self.start) > 1 else float("nan")}


# ----------------------------------------------------------------------------- the runtime

class Runtime:
    """Runs a `TwoRate` policy on a `Source` in real time (see the module docstring).

    rate_hz: tick rate of the fast path (camera rate, 50 Hz). clock: WallClock (paced) or
    FreeRunClock (ticks back to back: tests, throughput). A tick that starts more than one
    period late restarts the schedule from now instead of bursting to catch up.
    """

    def __init__(self, parts: TwoRate, params: Any, pstate: Any, source: Source, *, rate_hz: float = 50.0,
                 clock: Optional[WallClock] = None):
        if not (isinstance(rate_hz, (int, float)) and rate_hz > 0):
            raise ConfigError(f"runtime.rate_hz: expected a number > 0, got {rate_hz!r}")
        self.parts, self.params, self.pstate, self.source = parts, params, pstate, source
        self.dt = 1.0 / float(rate_hz)
        self.clock = clock or WallClock()
        self.buf = ContextBuffer()
        self.slow_calls = 0     # backbone evaluations of the current / last run

    # ---- decision worker -----------------------------------------------------------------------
    def _decision_worker(self, buf: ContextBuffer) -> None:
        try:
            while True:
                with buf.cv:
                    buf.cv.wait_for(lambda: buf.stop or buf._can_take())
                    if buf.stop:
                        return
                    snap_tick, snapshot = buf.latest
                    served = [w for w in buf.pending if w.tick <= snap_tick]
                    buf.pending = [w for w in buf.pending if w.tick > snap_tick]
                    buf.in_flight = True
                t0 = self.clock.now()
                value = jax.block_until_ready(self.parts.slow(self.params, snapshot))
                t1 = self.clock.now()
                self.slow_calls += 1
                with buf.cv:
                    buf.mailbox = _Decision(value, snap_tick, served, t1, t1 - t0)
        except BaseException as e:  # surfaced by run(); the tick worker keeps its own pace meanwhile
            with buf.cv:
                buf.error = e
                buf.stop = True

    # ---- tick worker -----------------------------------------------------------------------------
    def run(self, ticks: int, *, drain: bool = True) -> RunResult:
        """Run `ticks` ticks; with `drain`, keep ticking (up to 10 s more) until every wake is served."""
        if not isinstance(ticks, int) or ticks < 1:
            raise ConfigError(f"runtime.ticks: expected an int >= 1, got {ticks!r}")
        self.buf = buf = ContextBuffer()   # each run starts with no snapshot, wake or decision
        self.slow_calls = 0
        worker = threading.Thread(target=self._decision_worker, args=(buf,), name="arms-decision", daemon=True)
        worker.start()
        log = {k: [] for k in ("start", "scheduled", "end", "wake", "fire", "applied")}
        decisions: list[dict] = []
        wakes: list[dict] = []
        ps = self.pstate
        t0 = self.clock.now()
        k, base_k = 0, 0
        try:
            while True:
                with buf.cv:
                    # a decision still waiting in the mailbox is work too: apply it before stopping
                    idle = not buf.pending and not buf.in_flight and buf.mailbox is None
                    if buf.error is not None:
                        raise buf.error
                if k >= ticks and (not drain or idle or k >= ticks + int(10.0 / self.dt)):
                    break
                sched = t0 + (k - base_k) * self.dt
                self.clock.sleep_until(sched)
                start = self.clock.now()
                if not self.clock.paced:
                    sched = start
                elif start > sched + self.dt:       # overran by a whole period: restart the schedule
                    t0, base_k, sched = start, k, start
                with buf.cv:
                    dec, buf.mailbox = buf.mailbox, None
                applied = -1
                if dec is not None:
                    ps = self.parts.apply(ps, dec.value)
                    applied = len(decisions)
                    decisions.append({"snapshot_tick": dec.snapshot_tick, "applied_tick": k,
                                      "compute_s": dec.compute_s, "ready": dec.ready})
                    for w in dec.served:
                        wakes.append({"tick": w.tick, "fire": w.fire, "decision": applied, "applied_tick": k,
                                      "decision_s": dec.ready - w.start, "applied_s": start - w.start})
                obs = self.source.observe()
                action, ps, events = self.parts.fast(self.params, ps, obs)
                action = np.asarray(jax.block_until_ready(action))
                wake, fire = bool(events["wake"]), bool(events["fire"])
                self.source.actuate(action)
                end = self.clock.now()
                with buf.cv:
                    buf.latest = (k, events["snapshot"])
                    if dec is not None:
                        buf.applied_tick, buf.in_flight = k, False
                    if wake:
                        buf.pending.append(_Wake(k, start, fire))
                    buf.cv.notify_all()
                for name, v in (("start", start), ("scheduled", sched), ("end", end), ("wake", wake),
                                ("fire", fire), ("applied", applied)):
                    log[name].append(v)
                k += 1
        finally:
            with buf.cv:
                buf.stop = True
                buf.cv.notify_all()
            worker.join(timeout=60.0)
        self.pstate = ps
        arr = {n: np.asarray(v) for n, v in log.items()}
        return RunResult(dt=self.dt, start=arr["start"], scheduled=arr["scheduled"], end=arr["end"],
                         wake=arr["wake"].astype(bool), fire=arr["fire"].astype(bool),
                         applied=arr["applied"].astype(int), decisions=decisions, wakes=wakes,
                         slow_calls=self.slow_calls, fast_calls=k, final_state=ps)
