"""Sources the runtime can drive (`arms_jax.runtime.Source`): scripted, the MJX sim, an MCAP replay.

    SyntheticSource(spec, trigger_every=100)       # no physics: arms_jax.synthetic_stream + forced gate firings
    SimSource(env, program, instr_len, key)        # sim_mjx DualArmEnv + streams.stage, one env
    ReplaySource(train.mcap_io.read_stream(path), ...)  # a recorded stream; actions are logged

Each `observe()` returns an arms_jax.observation.PolicyObs for the current tick;
`actuate(action)` consumes the tick's action f32[14] and moves to the next tick.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import memory as memory_lib, observation, synthetic_stream
from arms_jax.plumbing.errors import ConfigError, DataError
from models import tokenizer as tok
from sim_mjx import objects, oracle, streams

GUARD_ROW = 1   # synthetic_stream.TEXTS row of the guard


class SyntheticSource:
    """The scripted stream of `synthetic_stream` with the guard's gate forced on for `trigger_len`
    ticks every `trigger_every` ticks (a rising edge at t = trigger_every * n + trigger_offset).

    The gate network still runs every tick; only its on/off is replaced (observation.Teacher),
    so a random-init model fires on schedule. actions: every action received, in order.
    """

    def __init__(self, spec: synthetic_stream.StreamSpec, *, trigger_every: int = 100, trigger_len: int = 5,
                 trigger_offset: int = 10):
        if trigger_every < 2 or not 1 <= trigger_len < trigger_every:
            raise ConfigError(f"runtime.trigger_every / trigger_len: expected trigger_every >= 2 and "
                              f"1 <= trigger_len < trigger_every, got {trigger_every} / {trigger_len}")
        self.spec, self.t, self.actions = spec, 0, []
        self.every, self.length, self.offset = trigger_every, trigger_len, trigger_offset
        rows = jnp.arange(streams.MAX_INSTR) == GUARD_ROW

        @jax.jit
        def obs_at(t):
            on = ((t - trigger_offset) % trigger_every < trigger_len) & (t >= trigger_offset)
            return synthetic_stream.stream_obs(spec, t, observation.teacher(trigger=rows & on))
        self._obs_at = obs_at

    def fire_ticks(self, ticks: int) -> np.ndarray:
        """Ticks < `ticks` at which the forced gate turns on."""
        return np.arange(self.offset, ticks, self.every)

    def observe(self) -> observation.PolicyObs:
        return self._obs_at(self.t)

    def actuate(self, action: np.ndarray) -> None:
        self.actions.append(np.asarray(action))
        self.t += 1


class SimSource:
    """One MJX env playing a staged stream program: stage the person's appearances, observe, step.

    env: sim_mjx.env.DualArmEnv with the camera on; program: one unbatched StreamProgram;
    instr_len: tokens per instruction (PolicyConfig.instr_len); with_world: attach the MJX
    model/data (the skill executor needs them).
    """

    def __init__(self, env, program: streams.StreamProgram, instr_len: int, key: jax.Array, *,
                 split: str = "train", with_world: bool = True):
        if not env.cfg.camera:
            raise ConfigError("sim.camera: expected True (the policy watches the head camera), got False")
        ids, mask = observation.instruction_table(program, instr_len, split)
        ids, mask = jnp.asarray(ids), jnp.asarray(mask)

        @jax.jit
        def pre(state, tracker):
            state = streams.stage(env, state, program)
            tracker, done = observation.track_completions(env, state, tracker)
            return state, tracker, observation.observe(env, state, program, ids, mask, done, with_world=with_world)
        self._pre = pre
        self._step = jax.jit(env.step)
        self.env = env
        self.state = jax.jit(env.reset)(key)
        self.tracker = observation.tracker_init(env.scene.num_slots)

    def observe(self) -> observation.PolicyObs:
        self.state, self.tracker, obs = self._pre(self.state, self.tracker)
        return obs

    def actuate(self, action: np.ndarray) -> None:
        self.state = self._step(self.state, jnp.asarray(action, jnp.float32))


# ----------------------------------------------------------------------------- replay

_KIND_TAG = {"foreground": "<instr>", "guard": "<guard>", "recall": "<recall>"}


def _class_index(c: Any, where: str) -> int:
    if isinstance(c, str):
        if c not in objects.CLASS_NAMES:
            raise DataError(f"{where}: expected a class name of sim_mjx.objects, got {c!r}")
        return objects.CLASS_NAMES.index(c)
    return int(c)


@dataclasses.dataclass
class _Tables:
    ids: np.ndarray        # i32[N, L]
    mask: np.ndarray       # bool[N, L]
    tick: np.ndarray       # i32[N] (-1 unused)
    row_of_guard: dict     # guard_id -> instruction row


def _instruction_rows(rec, instr_len: int, where: str) -> _Tables:
    """Instruction rows: the stored instruction slot when the file names one, else in issue order."""
    n = streams.MAX_INSTR
    ids, mask = np.zeros((n, instr_len), np.int32), np.zeros((n, instr_len), bool)
    tick = np.full((n,), -1, np.int32)
    guards = {}
    items = sorted(rec.instructions, key=lambda d: d["tick"])
    free = [r for r in range(n) if r not in {d.get("slot") for d in items}]
    for i, d in enumerate(items):
        row = d.get("slot")
        if row is None:
            if not free:
                raise DataError(f"{where}.instructions: expected at most {n} instructions, got {len(items)}")
            row = free.pop(0)
        if not 0 <= int(row) < n:
            raise DataError(f"{where}.instructions[{i}].slot: expected 0..{n - 1}, got {row}")
        if d["kind"] not in _KIND_TAG:
            raise DataError(f"{where}.instructions[{i}].kind: expected one of {', '.join(_KIND_TAG)}, "
                            f"got {d['kind']!r}")
        ids[row], mask[row] = observation.encode_instruction(d["text"], _KIND_TAG[d["kind"]], instr_len)
        tick[row] = int(d["tick"])
        if d["kind"] == "guard":
            guards[int(d.get("guard_id", len(guards)))] = int(row)
    return _Tables(ids, mask, tick, guards)


class ReplaySource:
    """A recorded stream (train.mcap_io.StreamRecord) played back tick by tick; the world ignores actions.

    Observations: the recorded head frame, segmentation (absent: background), proprio;
    instructions as recorded (kind tags <instr>/<guard>/<recall>); slot uids from the
    `slot_obj` label when present (else slot s tracks nothing); the robot's recorded
    completions as done events; recall queries from the stored program (`meta["program"]`,
    as train.build writes it), otherwise inactive. teacher_gate: force the gate from the
    `trigger` label (its columns are guard ids). `actions` logs what the policy sent,
    `recorded_action(t)` is what the recording did.
    """

    def __init__(self, rec, *, instr_len: int, num_slots: int, teacher_gate: bool = False, where: str = "stream"):
        rec.validate(where)
        self.rec, self.t, self.actions, self.num_slots = rec, 0, [], num_slots
        self.tables = _instruction_rows(rec, instr_len, where)
        T = rec.ticks
        self.seg = rec.seg if rec.seg is not None else None
        slot_obj = rec.labels.get("slot_obj")
        if slot_obj is not None and slot_obj.shape[1:] != (num_slots,):
            raise DataError(f"{where}.labels['slot_obj']: expected shape [T, {num_slots}] (sim.num_slots), "
                            f"got {list(slot_obj.shape)}")
        self.slot_uid = slot_obj if slot_obj is not None else np.full((T, num_slots), -1, np.int32)
        self.done = self._done_events(rec, where)
        self.query = self._queries(rec)
        self.trigger = None
        if teacher_gate:
            trig = rec.labels.get("trigger")
            if trig is None:
                raise DataError(f"{where}.labels: teacher_gate needs a 'trigger' label, found "
                                f"{', '.join(rec.labels) or 'none'}")
            self.trigger = np.zeros((T, streams.MAX_INSTR), bool)
            for g, row in self.tables.row_of_guard.items():
                if g < trig.shape[1]:
                    self.trigger[:, row] = trig[:, g]

    @staticmethod
    def _done_events(rec, where: str) -> dict[str, np.ndarray]:
        T = rec.ticks
        out = {"valid": np.zeros((T, 2), bool), "uid": np.full((T, 2), -1, np.int32),
               "class": np.full((T, 2), -1, np.int32), "dest": np.full((T, 2), -1, np.int32)}
        for i, e in enumerate(rec.events):
            f = f"{where}.events[{i}]"
            if e["verb"] not in oracle.VERB_OF_DEST:
                raise DataError(f"{f}.verb: expected one of {', '.join(oracle.VERB_OF_DEST)}, got {e['verb']!r}")
            t, a = int(e["tick"]), int(e["arm"])
            if not (0 <= t < T and a in (0, 1)):
                raise DataError(f"{f}: expected tick in [0, {T}) and arm 0/1, got tick {t}, arm {a}")
            out["valid"][t, a] = True
            out["uid"][t, a] = int(e["obj_id"])
            out["class"][t, a] = _class_index(e["obj_class"], f"{f}.obj_class")
            out["dest"][t, a] = oracle.VERB_OF_DEST.index(e["verb"])
        return out

    @staticmethod
    def _queries(rec) -> memory_lib.Query:
        prog = rec.meta.get("program")
        if prog is not None:
            program = streams.StreamProgram(**{k: jnp.asarray(v) for k, v in prog.items()})
            return observation.parse_queries(program)
        n = streams.MAX_INSTR
        return memory_lib.query(verb=jnp.full((n,), -1), active=jnp.zeros((n,), bool))

    @property
    def ticks(self) -> int:
        return self.rec.ticks

    def recorded_action(self, t: int) -> np.ndarray:
        return self.rec.action[t]

    def observe(self) -> observation.PolicyObs:
        t = self.t
        if t >= self.rec.ticks:
            raise DataError(f"replay: the stream has {self.rec.ticks} ticks, asked for tick {t}")
        tb = self.tables
        spoken = (tb.tick >= 0) & (tb.tick <= t)
        mask = tb.mask & spoken[:, None]
        rgb = self.rec.rgb[t]
        seg = (self.seg[t].astype(np.int32) if self.seg is not None
               else np.full(rgb.shape[:2], -1, np.int32))
        q = dataclasses.replace(self.query, active=self.query.active & jnp.asarray(spoken))
        te = observation.teacher(trigger=self.trigger[t]) if self.trigger is not None else None
        d = {k: v[t] for k, v in self.done.items()}
        return observation.PolicyObs(
            rgb=jnp.asarray(rgb), seg=jnp.asarray(seg), proprio=jnp.asarray(self.rec.proprio[t]),
            t=jnp.asarray(t, jnp.int32), slot_uid=jnp.asarray(self.slot_uid[t], jnp.int32),
            instr_ids=jnp.asarray(np.where(mask, tb.ids, tok.PAD)), instr_mask=jnp.asarray(mask),
            instr_spoken=jnp.asarray(spoken), instr_new=jnp.asarray(tb.tick == t), instr_query=q,
            done_valid=jnp.asarray(d["valid"]), done_uid=jnp.asarray(d["uid"]),
            done_class=jnp.asarray(d["class"]), done_dest=jnp.asarray(d["dest"]), world=None, teacher=te)

    def actuate(self, action: np.ndarray) -> None:
        self.actions.append(np.asarray(action))
        self.t += 1
