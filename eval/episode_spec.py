"""The staged ground truth of one episode: a `StreamProgram` (+ what the arms did) -> `EpisodeSpec`.

The stream composer's program says what the person and the operator do; this
module turns it into the rollout log's `EpisodeSpec` on the host, with the
same rules the oracle uses to open its tasks (sim_mjx/oracle.py), so the spec
of an oracle run equals the oracle's own task table:

* **foreground**: objects present when the foreground instruction is spoken
  and matching its class / category, each to its destination;
* **guards**: one per appearance of an object that matches a guard spoken at
  or before it appears (the trigger tick is the appearance); the highest
  spoken tier among matching guards gives its destination and tier. The
  composer's tiers are "larger = more urgent" (sim_mjx.language); the log's
  are "0 = most urgent", so `tier = PRIORITY_TIERS - 1 - spoken`;
  `allowed_arms` are the arms that can reach both the object and the
  destination (the oracle's feasibility test, `OracleConfig.reach`);
* **recalls**: every recall / relocate instruction; the correct past object
  is resolved from the *executed history of this very run* (completed stows
  before the query, in completion order), as the oracle resolves it from its
  true history. When that history holds no answer (the policy never did the
  prerequisite work), the staged expectation is used instead: the guard
  objects in trigger order, each attributed to the arm on its side.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from eval.rollout_log import (EpisodeSpec, ForegroundTask, GuardTrigger, ObjectInfo, RecallQuery,
                              ServedAction, default_deadline)
from sim_mjx import language, objects, streams
from sim_mjx.scene import ARM_X, ARM_Y

REACH = 0.60   # sim_mjx.oracle.OracleConfig().reach: max xy distance from an arm's base


def _host(program) -> dict:
    return {k: np.asarray(v) for k, v in program._asdict().items()}


def _matches(p: dict, n: int, e: int) -> bool:
    """Whether appearance e's class satisfies instruction n's `what` (as oracle._matches)."""
    cls = int(p["ev_class"][e])
    if bool(p["in_by_class"][n]):
        return cls == int(p["in_what"][n])
    return int(streams.CLASS_CATEGORY[cls]) == int(p["in_what"][n])


def _reachable(arm: int, xy: np.ndarray, reach: float) -> bool:
    base = np.array([-ARM_X if arm == 0 else ARM_X, ARM_Y])
    return float(np.linalg.norm(np.asarray(xy, np.float64) - base)) <= reach


def guard_rows(p: dict) -> list[tuple[int, int]]:
    """(appearance e, guard instruction n) of every fired guard, in appearance order."""
    out = []
    guard = p["in_valid"] & (p["in_kind"] == streams.GUARD)
    for e in np.flatnonzero(p["ev_valid"]):
        hits = [n for n in np.flatnonzero(guard)
                if p["in_tick"][n] <= p["ev_tick"][e] and _matches(p, n, e)]
        if hits:
            best = max(hits, key=lambda n: (int(p["in_priority"][n]), -n))   # first of the highest tier
            out.append((int(e), int(best)))
    return out


def _history(served: Sequence[ServedAction], before: int, obj_class: dict) -> list[tuple[int, int, int, int]]:
    """(obj_id, arm, class, dest) of stows completed before tick `before`, in completion order."""
    done = sorted((a for a in served if a.destination >= 0 and a.end < before), key=lambda a: (a.end, a.arm))
    return [(a.obj_id, a.arm, obj_class[a.obj_id], a.destination) for a in done]


def resolve(p: dict, n: int, history: Sequence[tuple[int, int, int, int]]) -> int:
    """Object id instruction n (recall / relocate) refers to in `history`; -1 if none (oracle._resolve)."""
    kind, what, ordinal = int(p["in_kind"][n]), int(p["in_what"][n]), int(p["in_ordinal"][n])
    stowed = [h for h in history if h[3] == streams.BIN]
    if kind == streams.RECALL_ORD:
        sel = stowed
    elif kind == streams.RECALL_CLASS:
        sel = [h for h in stowed if h[2] == what]
    elif kind == streams.RECALL_ARM:
        sel = [h for h in stowed if h[1] == int(p["in_arm"][n])]
    else:   # relocate: the latest completed move of that class, wherever it went
        sel = [h for h in history if h[2] == what]
    if not sel:
        return -1
    if kind in (streams.RECALL_ORD, streams.RECALL_CLASS):
        want = len(sel) - 1 if ordinal == len(language.ORDINALS) - 1 else ordinal
    else:
        want = len(sel) - 1
    return sel[want][0] if 0 <= want < len(sel) else -1


def _staged_history(p: dict, rows: list[tuple[int, int]], fg_items) -> list[tuple[int, int, int, int]]:
    """The history the staging expects: foreground items, then guard objects, by trigger tick."""
    hist = []
    for obj, dest in fg_items:
        e = int(np.flatnonzero(p["ev_obj"] == obj)[0])
        hist.append((int(p["ev_tick"][e]), obj, int(p["ev_class"][e]), dest, float(p["ev_pos"][e, 0])))
    for e, n in rows:
        hist.append((int(p["ev_tick"][e]), int(p["ev_obj"][e]), int(p["ev_class"][e]), int(p["in_dest"][n]),
                     float(p["ev_pos"][e, 0])))
    hist.sort(key=lambda h: h[0])
    side = lambda x: 0 if x < -0.1 else (1 if x > 0.1 else -1)  # noqa: E731
    return [(obj, side(x), cls, dest) for _, obj, cls, dest, x in hist]


def episode_spec(program, episode: int, *, window_s: float, ctrl_dt: float,
                 served: Optional[Sequence[ServedAction]] = None, receptacle_xy: Optional[np.ndarray] = None,
                 reach: float = REACH, class_names: tuple[str, ...] = objects.CLASS_NAMES) -> EpisodeSpec:
    """The `EpisodeSpec` of one unbatched program.

    window_s: guard / recall deadline after its tick (EvalConfig.timeliness_window_s);
    served: the run's served actions (recall resolution; None = the staged expectation);
    receptacle_xy [3, 2]: receptacle centres in `language.RECEPTACLES` order (for `allowed_arms`;
    None = both arms allowed).
    """
    p = _host(program)
    family = streams.FAMILIES[int(p["family"])]
    valid = np.flatnonzero(p["ev_valid"])
    objs = tuple(ObjectInfo(int(p["ev_obj"][e]), class_names[int(p["ev_class"][e])]) for e in valid)
    obj_class = {int(p["ev_obj"][e]): int(p["ev_class"][e]) for e in valid}
    rows = guard_rows(p)
    guard_es = {e for e, _ in rows}

    fg = None
    for n in np.flatnonzero(p["in_valid"] & (p["in_kind"] == streams.FG)):
        t = int(p["in_tick"][n])
        items = tuple((int(p["ev_obj"][e]), int(p["in_dest"][n])) for e in valid
                      if p["ev_tick"][e] <= t and _matches(p, n, e)
                      and not (e in guard_es and p["ev_tick"][e] == t))
        if items:
            fg = ForegroundTask(items=items, tick=t)
            break

    guards = []
    for e, n in rows:
        tick, dest = int(p["ev_tick"][e]), int(p["in_dest"][n])
        xy = p["ev_pos"][e]
        if receptacle_xy is None:
            arms = (0, 1)
        else:
            arms = tuple(a for a in (0, 1) if _reachable(a, xy, reach) and _reachable(a, receptacle_xy[dest], reach))
            arms = arms or (0, 1)
        guards.append(GuardTrigger(guard_id=e, tick=tick, deadline=default_deadline(tick, window_s, ctrl_dt),
                                   obj_id=int(p["ev_obj"][e]), destination=dest,
                                   priority=language.PRIORITY_TIERS - 1 - int(p["in_priority"][n]),
                                   allowed_arms=arms))

    staged = _staged_history(p, rows, fg.items if fg is not None else ())
    recalls = []
    for n in np.flatnonzero(p["in_valid"] & (p["in_kind"] >= streams.RECALL_ORD)):
        tick = int(p["in_tick"][n])
        obj = resolve(p, n, _history(served, tick, obj_class)) if served is not None else -1
        if obj < 0:
            obj = resolve(p, n, staged)
        if obj < 0:
            continue   # unanswerable even as staged: the composer never does this (tests/test_streams.py)
        recalls.append(RecallQuery(tick=tick, deadline=default_deadline(tick, window_s, ctrl_dt), obj_id=obj,
                                   destination=int(p["in_dest"][n])))
    return EpisodeSpec(family=family, episode=int(episode), objects=objs, foreground=fg, guards=tuple(guards),
                       recalls=tuple(recalls))


def receptacle_xy(scene) -> np.ndarray:
    """[3, 2] receptacle centres in `language.RECEPTACLES` order."""
    return np.array([scene.receptacles[n].pos[:2] for n in language.RECEPTACLES], np.float32)
