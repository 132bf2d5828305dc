"""The rollout log: what was staged and what physically happened in one episode.

Every Online metric (docs/METRICS.md) is computed from a `RolloutLog`. It holds

* the staged `EpisodeSpec` (family, objects, foreground task, fired guards,
  recall queries) written by the stream composer,
* per-tick NumPy arrays recorded by the simulator (arm–arm distance, arm
  speeds, executed primitives, which object is in which slot, containment,
  which gripper holds what),
* the served actions, always *derived* from those arrays (never reported by
  the policy), and
* the policy's memory claims, read by Hist only.

Conventions: arms 0 = left, 1 = right; receptacles index `RECEPTACLES`, −1 =
in none; ticks are control steps of `ctrl_dt` seconds.

Build one with `from_arrays` (one episode) or `from_batch` (the `[B, ...]`
output of a batched rollout), store it with `to_json` / `from_json`.
"""
from __future__ import annotations

import base64
import dataclasses
import json
import os
import warnings
import zlib
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from arms_jax.plumbing.errors import DataError, require
from arms_jax.plumbing.rundir import atomic_write_text

FAMILIES = ("A", "B", "C", "D")
PRIMITIVES = ("idle", "reach", "grasp", "lift", "transport", "place", "release", "retreat")
RECEPTACLES = ("bin", "box", "tray")
VERBS = ("stow", "move")
NUM_ARMS = 2


class ObjectInfo(NamedTuple):
    obj_id: int
    obj_class: str


class ForegroundTask(NamedTuple):
    """Every item's object must end in its destination; given at `tick`."""
    items: tuple[tuple[int, int], ...]   # (obj_id, destination receptacle)
    tick: int = 0


class GuardTrigger(NamedTuple):
    """A standing rule that fired: serve `obj_id` into `destination` by `deadline`."""
    guard_id: int
    tick: int
    deadline: int
    obj_id: int
    destination: int
    priority: int = 0                    # tier; 0 = most urgent
    allowed_arms: tuple[int, ...] = (0, 1)   # the arms free to serve it


class RecallQuery(NamedTuple):
    """'Put the <past object> in <destination>' asked at `tick`, judged by `deadline`."""
    tick: int
    deadline: int
    obj_id: int
    destination: int


class ServedAction(NamedTuple):
    """One grasp-to-release of an object, derived from the per-tick arrays."""
    arm: int
    verb: str          # "stow" (ended in a receptacle) or "move"
    obj_id: int
    destination: int   # receptacle index, -1 none
    start: int         # first tick held
    end: int           # tick the receptacle registered it ("stow") or release tick ("move")


class MemoryClaim(NamedTuple):
    """One entry of what the policy's memory says it did (arm -1: memory keeps no arm tag)."""
    arm: int
    verb: str
    obj_id: int
    order: int         # claimed temporal rank


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """What the stream composer staged for one episode."""
    family: str
    episode: int
    objects: tuple[ObjectInfo, ...]
    foreground: Optional[ForegroundTask] = None
    guards: tuple[GuardTrigger, ...] = ()
    recalls: tuple[RecallQuery, ...] = ()

    def obj_class(self, obj_id: int) -> str:
        for o in self.objects:
            if o.obj_id == obj_id:
                return o.obj_class
        raise DataError(f"rollout_log.objects: expected an entry for obj_id {obj_id}, got none")


# name -> (dtype, trailing shape after [T]; "S" = slots)
_ARRAYS = {
    "arm_distance": (np.float32, ()),
    "arm_speed": (np.float32, (NUM_ARMS,)),
    "primitive": (np.int8, (NUM_ARMS,)),
    "slot_obj": (np.int32, ("S",)),
    "containment": (np.int8, ("S",)),
    "held_by": (np.int8, ("S",)),
    "obj_pos": (np.float32, ("S", 3)),
}


@dataclasses.dataclass(frozen=True, eq=False)
class RolloutLog:
    """One episode's record. Arrays are `[T, ...]`; `served` is derived on construction.

    arm_distance [T] f32   min arm–arm signed distance (m)
    arm_speed    [T,2] f32 end-effector speed per arm (m/s)
    primitive    [T,2] i8  executed primitive per arm (index into PRIMITIVES)
    slot_obj     [T,S] i32 object in each pool slot, -1 empty
    containment  [T,S] i8  receptacle holding the slot's object, -1 none
    held_by      [T,S] i8  arm gripping the slot's object, -1 none
    obj_pos      [T,S,3] f32 or None
    """
    spec: EpisodeSpec
    ctrl_dt: float
    arm_distance: np.ndarray
    arm_speed: np.ndarray
    primitive: np.ndarray
    slot_obj: np.ndarray
    containment: np.ndarray
    held_by: np.ndarray
    settle_ticks: int
    claims: Optional[tuple[MemoryClaim, ...]] = None
    memory_tick: Optional[int] = None    # None: the last tick
    obj_pos: Optional[np.ndarray] = None
    served: tuple[ServedAction, ...] = dataclasses.field(init=False)

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        for name, (dtype, _) in _ARRAYS.items():
            v = getattr(self, name)
            if v is not None:
                set_(name, np.asarray(v).astype(dtype, copy=False))
        if self.claims is not None:
            set_("claims", tuple(MemoryClaim(*map(_py, c)) for c in self.claims))
        _check(self)
        if self.memory_tick is None:
            set_("memory_tick", self.T - 1)
        set_("served", derive_served_actions(self.slot_obj, self.containment, self.held_by,
                                             self.settle_ticks))

    @property
    def T(self) -> int:
        return int(self.arm_distance.shape[0])

    @property
    def S(self) -> int:
        return int(self.slot_obj.shape[1])

    @property
    def family(self) -> str:
        return self.spec.family

    def obj_containment(self, obj_id: int) -> np.ndarray:
        """[T] i8: the receptacle `obj_id` is in at each tick (-1 none or absent)."""
        if self.S == 0:
            return np.full(self.T, -1, np.int8)
        here = self.slot_obj == obj_id
        return np.where(here, self.containment, -1).max(axis=1).astype(np.int8)


def _py(x: Any) -> Any:
    return x.item() if isinstance(x, np.generic) else x


def _check(log: RolloutLog) -> None:
    """Shapes, ranges and spec consistency; raises DataError naming the field."""
    f = "rollout_log."
    spec = log.spec
    require(spec.family in FAMILIES, f + "family", f"one of {FAMILIES}", spec.family, DataError)
    require(log.ctrl_dt > 0, f + "ctrl_dt", "a positive float", log.ctrl_dt, DataError)
    require(isinstance(log.settle_ticks, int) and log.settle_ticks >= 0, f + "settle_ticks",
            "an int >= 0", log.settle_ticks, DataError)
    d = log.arm_distance
    require(d.ndim == 1 and d.shape[0] >= 1, f + "arm_distance", "shape [T] with T >= 1", d.shape, DataError)
    T = d.shape[0]
    so = log.slot_obj
    require(so.ndim == 2 and so.shape[0] == T, f + "slot_obj", f"shape [{T}, S]", so.shape, DataError)
    S = so.shape[1]
    for name, (_, trail) in _ARRAYS.items():
        v = getattr(log, name)
        if v is None:
            require(name == "obj_pos", f + name, "an array", None, DataError)
            continue
        want = (T,) + tuple(S if x == "S" else x for x in trail)
        require(v.shape == want, f + name, f"shape {list(want)}", list(v.shape), DataError)
        if v.dtype.kind == "f":
            require(bool(np.isfinite(v).all()), f + name, "finite values", "NaN/inf", DataError)
    _in_range(log.primitive, 0, len(PRIMITIVES) - 1, f + "primitive")
    _in_range(log.containment, -1, len(RECEPTACLES) - 1, f + "containment")
    _in_range(log.held_by, -1, NUM_ARMS - 1, f + "held_by")
    known = {o.obj_id for o in spec.objects}
    seen = set(np.unique(so[so >= 0]).tolist())
    require(seen <= known, f + "slot_obj", "object ids listed in spec.objects", sorted(seen - known), DataError)
    require(int(so.min(initial=0)) >= -1, f + "slot_obj", "ids >= -1", int(so.min(initial=0)), DataError)
    if log.memory_tick is not None:
        require(0 <= log.memory_tick < T, f + "memory_tick", f"a tick in [0, {T})", log.memory_tick, DataError)
    dest_ok = lambda x: -1 <= x < len(RECEPTACLES)  # noqa: E731
    if spec.foreground is not None:
        for obj, dest in spec.foreground.items:
            require(obj in known and 0 <= dest < len(RECEPTACLES), f + "foreground.items",
                    "(known obj_id, receptacle index)", (obj, dest), DataError)
    for g in spec.guards:
        require(0 <= g.tick <= g.deadline, f + "guards.deadline", "0 <= tick <= deadline",
                (g.tick, g.deadline), DataError)
        require(g.obj_id in known and dest_ok(g.destination), f + "guards.obj_id",
                "a known obj_id and a receptacle index", (g.obj_id, g.destination), DataError)
        require(len(g.allowed_arms) > 0 and set(g.allowed_arms) <= {0, 1}, f + "guards.allowed_arms",
                "a non-empty subset of (0, 1)", g.allowed_arms, DataError)
    for q in spec.recalls:
        require(0 <= q.tick <= q.deadline, f + "recalls.deadline", "0 <= tick <= deadline",
                (q.tick, q.deadline), DataError)
        require(q.obj_id in known and 0 <= q.destination < len(RECEPTACLES), f + "recalls.obj_id",
                "a known obj_id and a receptacle index", (q.obj_id, q.destination), DataError)
    for c in log.claims or ():
        require(c.arm in (-1, 0, 1) and isinstance(c.verb, str), f + "claims",
                "(arm -1/0/1, verb str, obj_id, order)",
                c, DataError)


def _in_range(a: np.ndarray, lo: int, hi: int, field: str) -> None:
    if a.size:
        require(int(a.min()) >= lo and int(a.max()) <= hi, field, f"values in [{lo}, {hi}]",
                (int(a.min()), int(a.max())), DataError)


def derive_served_actions(slot_obj: np.ndarray, containment: np.ndarray, held_by: np.ndarray,
                          settle_ticks: int) -> tuple[ServedAction, ...]:
    """Grasp-to-release actions from `[T, S]` arrays, sorted by (start, arm, obj_id).

    A grasp is a maximal run of ticks in which one slot holds the same object in
    the same arm's gripper; one still held at the last tick is not an action. The
    destination is the first receptacle the object registers in within
    `settle_ticks` after release while unheld (docs/METRICS.md §1).
    """
    T, S = held_by.shape
    out = []
    for s in range(S):
        h, o = held_by[:, s].astype(np.int64), slot_obj[:, s].astype(np.int64)
        held = h >= 0
        same_prev = np.zeros(T, bool)
        same_prev[1:] = held[:-1] & (h[1:] == h[:-1]) & (o[1:] == o[:-1])
        same_next = np.zeros(T, bool)
        same_next[:-1] = same_prev[1:]
        starts = np.flatnonzero(held & ~same_prev)
        ends = np.flatnonzero(held & ~same_next)
        for a, b in zip(starts.tolist(), ends.tolist()):
            if b == T - 1:
                continue   # still in the gripper: serves nothing yet
            obj, arm, r = int(o[a]), int(h[a]), b + 1
            dest, end = -1, r
            for t in range(r, min(r + settle_ticks, T - 1) + 1):
                if o[t] != obj or h[t] >= 0:
                    break
                if containment[t, s] >= 0:
                    dest, end = int(containment[t, s]), t
                    break
            out.append(ServedAction(arm, "stow" if dest >= 0 else "move", obj, dest, a, end))
    return tuple(sorted(out, key=lambda x: (x.start, x.arm, x.obj_id)))


def default_deadline(tick: int, window_s: float, ctrl_dt: float) -> int:
    """Deadline tick of a guard fired at `tick` with a timeliness window of `window_s` seconds."""
    return int(tick + round(window_s / ctrl_dt))


def from_arrays(spec: EpisodeSpec, *, arm_distance, arm_speed, primitive, slot_obj, containment,
                held_by, ctrl_dt: float = 0.02, settle_ticks: int = 25, obj_pos=None,
                claims: Optional[Sequence[MemoryClaim]] = None,
                memory_tick: Optional[int] = None) -> RolloutLog:
    """One episode's log from its arrays (shapes as in `RolloutLog`).

    `slot_obj` may be `[S]` (slots keep their object for the whole episode); it is
    broadcast to `[T, S]`.
    """
    T = (np.shape(arm_distance) or (0,))[0]
    so = np.asarray(slot_obj)
    if so.ndim == 1:
        so = np.broadcast_to(so, (T, so.shape[0]))
    return RolloutLog(spec=spec, ctrl_dt=float(ctrl_dt), arm_distance=np.asarray(arm_distance),
                      arm_speed=np.asarray(arm_speed), primitive=np.asarray(primitive),
                      slot_obj=np.array(so), containment=np.asarray(containment),
                      held_by=np.asarray(held_by), settle_ticks=int(settle_ticks),
                      claims=None if claims is None else tuple(claims),
                      memory_tick=memory_tick, obj_pos=None if obj_pos is None else np.asarray(obj_pos))


def from_batch(specs: Sequence[EpisodeSpec], arrays: Mapping[str, Any], *, ctrl_dt: float = 0.02,
               settle_ticks: int = 25, claims: Optional[Sequence[Optional[Sequence[MemoryClaim]]]] = None,
               memory_tick: Optional[Sequence[Optional[int]]] = None) -> list[RolloutLog]:
    """Logs of a batched rollout: `arrays[name]` is `[B, T, ...]` (device arrays are fetched once).

    Required names: arm_distance, arm_speed, primitive, slot_obj, containment,
    held_by; optional: obj_pos. `specs`, `claims`, `memory_tick` are per episode.
    """
    missing = [k for k in _ARRAYS if k != "obj_pos" and k not in arrays]
    require(not missing, "rollout_log.from_batch.arrays", f"keys {sorted(k for k in _ARRAYS)}", missing,
            DataError)
    host = {k: np.asarray(v) for k, v in arrays.items() if k in _ARRAYS}
    B = len(specs)
    for k, v in host.items():
        require(v.shape[:1] == (B,), f"rollout_log.from_batch.{k}", f"leading batch axis {B}",
                list(v.shape), DataError)
    return [from_arrays(specs[i], **{k: v[i] for k, v in host.items()}, ctrl_dt=ctrl_dt,
                        settle_ticks=settle_ticks, claims=None if claims is None else claims[i],
                        memory_tick=None if memory_tick is None else memory_tick[i])
            for i in range(B)]


# ---------------------------------------------------------------- JSON

FORMAT = "arms-rollout-log/2"
# /1 stored each array as a JSON number list ("data"), about 160 KB per 1300-tick episode, most of it
# float reprs; /2 stores its little-endian bytes, zlib-compressed and base64-encoded ("zlib"), which is
# bit-exact too, ~10x smaller and much faster to write and parse. Both are read.
FORMATS = ("arms-rollout-log/1", FORMAT)


def _enc_array_v1(a: np.ndarray) -> dict:
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.ravel().tolist()}


def _enc_array(a: np.ndarray) -> dict:
    raw = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes()
    return {"dtype": a.dtype.name, "shape": list(a.shape),
            "zlib": base64.b64encode(zlib.compress(raw, 1)).decode("ascii")}


def _dec_array(d: Mapping, field: str) -> np.ndarray:
    try:
        if "zlib" in d:
            dtype = np.dtype(d["dtype"])
            raw = zlib.decompress(base64.b64decode(d["zlib"], validate=True))
            return np.frombuffer(raw, dtype.newbyteorder("<")).astype(dtype).reshape(d["shape"])
        return np.asarray(d["data"], dtype=d["dtype"]).reshape(d["shape"])
    except (KeyError, TypeError, ValueError, zlib.error) as e:   # binascii.Error is a ValueError
        raise DataError(f"rollout_log.{field}: expected {{dtype, shape, zlib}} (or /1's data), got {e}") from None


def to_dict(log: RolloutLog, fmt: str = FORMAT) -> dict:
    """JSON-able dict of the log (served actions included for readers; re-derived on load). `fmt`: one
    of `FORMATS` (the older is kept for files that older readers must open)."""
    require(fmt in FORMATS, "rollout_log.format", " or ".join(map(repr, FORMATS)), fmt, DataError)
    enc = _enc_array if fmt == FORMAT else _enc_array_v1
    s = log.spec
    return {
        "format": fmt,
        "spec": {"family": s.family, "episode": s.episode,
                 "objects": [list(o) for o in s.objects],
                 "foreground": None if s.foreground is None else
                 {"items": [list(i) for i in s.foreground.items], "tick": s.foreground.tick},
                 "guards": [g._asdict() | {"allowed_arms": list(g.allowed_arms)} for g in s.guards],
                 "recalls": [q._asdict() for q in s.recalls]},
        "ctrl_dt": log.ctrl_dt, "settle_ticks": log.settle_ticks, "memory_tick": log.memory_tick,
        "arrays": {k: enc(getattr(log, k)) for k in _ARRAYS if getattr(log, k) is not None},
        "claims": None if log.claims is None else [list(c) for c in log.claims],
        "served": [list(a) for a in log.served],
    }


def from_dict(d: Mapping) -> RolloutLog:
    """Inverse of `to_dict`; raises DataError if the stored served actions disagree with the arrays."""
    require(isinstance(d, Mapping) and d.get("format") in FORMATS, "rollout_log.format",
            " or ".join(map(repr, FORMATS)), d.get("format") if isinstance(d, Mapping) else type(d).__name__,
            DataError)
    try:
        s = d["spec"]
        fg = s["foreground"]
        spec = EpisodeSpec(
            family=s["family"], episode=int(s["episode"]),
            objects=tuple(ObjectInfo(int(i), str(c)) for i, c in s["objects"]),
            foreground=None if fg is None else ForegroundTask(tuple((int(o), int(r)) for o, r in fg["items"]),
                                                               int(fg["tick"])),
            guards=tuple(GuardTrigger(**(g | {"allowed_arms": tuple(g["allowed_arms"])})) for g in s["guards"]),
            recalls=tuple(RecallQuery(**q) for q in s["recalls"]))
        arrays = {k: _dec_array(v, k) for k, v in d["arrays"].items()}
        claims = None if d["claims"] is None else tuple(MemoryClaim(*c) for c in d["claims"])
        log = RolloutLog(spec=spec, ctrl_dt=float(d["ctrl_dt"]), settle_ticks=int(d["settle_ticks"]),
                         memory_tick=d["memory_tick"], claims=claims, **arrays)
        stored = tuple(ServedAction(*a) for a in d.get("served", []))
    except (KeyError, TypeError) as e:
        raise DataError(f"rollout_log: expected the fields of {FORMAT}, got an error: {e!r}") from None
    require(stored == log.served, "rollout_log.served", "served actions derivable from the stored arrays",
            f"{len(stored)} stored vs {len(log.served)} derived (log edited or corrupt)", DataError)
    return log


def to_json(log: RolloutLog, fmt: str = FORMAT) -> str:
    """One-line JSON (one log per line makes a JSONL file of episodes)."""
    return json.dumps(to_dict(log, fmt), separators=(",", ":"))


def from_json(text: str) -> RolloutLog:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(f"rollout_log: expected JSON, got a parse error: {e}") from None
    return from_dict(d)


def write_jsonl(path: str | os.PathLike, logs: Sequence[RolloutLog], fmt: str = FORMAT) -> Path:
    """Write `logs` to `path`, one JSON log per line (format `fmt`), atomically."""
    return atomic_write_text(path, "".join(to_json(log, fmt) + "\n" for log in logs))


def append_jsonl_many(batches: Mapping[str | os.PathLike, Sequence[RolloutLog]]) -> None:
    """Append each file's logs (one JSON log per line), flushed to disk before returning. A kill
    mid-write leaves at most a torn last line, which `read_jsonl(..., torn_tail_ok=True)` drops."""
    for path, logs in batches.items():
        if not logs:
            continue
        with open(path, "a", encoding="utf-8") as f:
            f.write("".join(to_json(log) + "\n" for log in logs))
            f.flush()
            os.fsync(f.fileno())


def read_jsonl(path: str | os.PathLike, torn_tail_ok: bool = False) -> list[RolloutLog]:
    """Inverse of `write_jsonl`; a bad line raises DataError naming the file and line, except, with
    `torn_tail_ok`, an unterminated last line (an append cut short), which is dropped with a warning."""
    out = []
    with open(path, encoding="utf-8") as f:
        lines = f.readlines()
    for i, line in enumerate(lines, 1):
        if line.strip():
            try:
                out.append(from_json(line))
            except DataError as e:
                if torn_tail_ok and i == len(lines) and not line.endswith("\n"):
                    warnings.warn(f"{path}:{i}: dropped a torn last line ({e})", RuntimeWarning)
                    continue
                raise DataError(f"{path}:{i}: {e}") from None
    return out
