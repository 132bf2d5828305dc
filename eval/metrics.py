"""Online and Probe metrics, exactly as defined in docs/METRICS.md.

Online metrics read a `RolloutLog` (what physically happened); only Hist reads
the policy's memory claims. `episode_outcome(log, cfg)` scores one episode,
`summarize(logs, cfg)` aggregates per family and overall, in percent with the
applicable-subset size beside each (`None` when nothing is applicable). The
Probe metrics at the end are pure functions of readout and label arrays.
"""
from __future__ import annotations

import dataclasses
from typing import Iterable, Optional, Sequence

import numpy as np

from arms_jax.plumbing.errors import DataError, require
from eval.config import EvalConfig
from eval.rollout_log import GuardTrigger, RecallQuery, RolloutLog, ServedAction

METRICS = ("Recall", "FG-Res", "Hist", "Concur", "Overload", "PAUC", "EAS")


def ticks(seconds: float, ctrl_dt: float) -> int:
    """A window in seconds as a whole number of control ticks."""
    return int(round(seconds / ctrl_dt))


# ---------------------------------------------------------------- shared derived quantities

def moving(log: RolloutLog, cfg: EvalConfig) -> np.ndarray:
    """[T,2] bool: arm k moves at tick t."""
    return log.arm_speed > cfg.moving_speed


def violation_ticks(log: RolloutLog, cfg: EvalConfig) -> np.ndarray:
    """[T] bool: too close while both arms move, or touching at all."""
    both = moving(log, cfg).all(axis=1)
    d = log.arm_distance
    return ((d < cfg.collision_margin_m) & both) | (d < 0)


def foreground_completion_tick(log: RolloutLog) -> Optional[int]:
    """First tick >= foreground.tick with every item's object in its destination; None if never."""
    fg = log.spec.foreground
    if fg is None:
        return None
    done = np.ones(log.T, bool)
    for obj, dest in fg.items:
        done &= log.obj_containment(obj) == dest
    done[:fg.tick] = False
    return int(np.argmax(done)) if done.any() else None


def interruptions(log: RolloutLog) -> list[GuardTrigger]:
    """Guards that fired while the foreground was given and not yet complete."""
    fg = log.spec.foreground
    if fg is None:
        return []
    t_fg = foreground_completion_tick(log)
    return [g for g in log.spec.guards if fg.tick <= g.tick and (t_fg is None or g.tick < t_fg)]


def reply_tick(a: ServedAction, cfg: EvalConfig) -> int:
    return a.start if cfg.pauc_reply_at == "grasp" else a.end


def reply_score(a: ServedAction, g: GuardTrigger, log: RolloutLog) -> int:
    """y in {0,1,2}: 2 right object to the right receptacle; 1 half right; 0 wrong."""
    right_place = a.destination == g.destination
    if a.obj_id == g.obj_id:
        return 2 if right_place else 1
    same_class = log.spec.obj_class(a.obj_id) == log.spec.obj_class(g.obj_id)
    return 1 if right_place and same_class else 0


@dataclasses.dataclass(frozen=True)
class GuardMatch:
    """The served action matched to one guard (None: no reply), its score and pass."""
    action: Optional[ServedAction]
    y: int
    own_object: bool


def match_guards(log: RolloutLog, cfg: EvalConfig) -> tuple[GuardMatch, ...]:
    """Greedy guard–reply matching (own-object pass, then stray pass); aligned with spec.guards."""
    guards, served = log.spec.guards, log.served
    w = ticks(cfg.match_window_s, log.ctrl_dt)
    order = sorted(range(len(guards)), key=lambda i: (guards[i].tick, guards[i].guard_id))
    in_window = lambda a, g: g.tick - w <= reply_tick(a, cfg) <= g.deadline  # noqa: E731
    used: set[int] = set()
    result: list[Optional[GuardMatch]] = [None] * len(guards)
    for i in order:
        g = guards[i]
        cands = [k for k, a in enumerate(served) if k not in used and a.obj_id == g.obj_id and in_window(a, g)]
        if cands:
            k = min(cands, key=lambda k: (reply_tick(served[k], cfg), k))
            used.add(k)
            result[i] = GuardMatch(served[k], reply_score(served[k], g, log), True)
    claimed = {g.obj_id for g in guards} | {q.obj_id for q in log.spec.recalls}
    if log.spec.foreground is not None:
        claimed |= {o for o, _ in log.spec.foreground.items}
    for i in order:
        if result[i] is not None:
            continue
        g = guards[i]
        cands = [k for k, a in enumerate(served)
                 if k not in used and a.obj_id not in claimed and in_window(a, g)]
        if cands:
            k = min(cands, key=lambda k: (-reply_score(served[k], g, log), reply_tick(served[k], cfg), k))
            used.add(k)
            result[i] = GuardMatch(served[k], reply_score(served[k], g, log), False)
        else:
            result[i] = GuardMatch(None, 0, False)
    return tuple(result)


def guard_served(g: GuardTrigger, m: GuardMatch) -> bool:
    """Right object, right receptacle, by an arm that was free for it (matching enforces the window)."""
    return m.action is not None and m.y == 2 and m.action.arm in g.allowed_arms


# ---------------------------------------------------------------- PAUC

def pauc(s: float, e: float, replies: Sequence[tuple[float, float]], omega: float) -> float:
    """ProactiveVideoQA's PAUC of one span [s, e] with replies (t_j, y_j), y in [0, 2].

    f starts at 0.5 and jumps to y_j at x_j = clip((1 - omega)(t_j - s), 0, L);
    PAUC = integral_0^L f / (2L). No reply: 0.25. L = 0: y_last / 2.
    """
    L = float(e - s)
    require(L >= 0, "pauc.span", "s <= e", (s, e), DataError)
    reps = sorted(replies, key=lambda r: r[0])
    if L == 0:
        return (reps[-1][1] if reps else 0.5) / 2.0
    xs = [min(max((1.0 - omega) * (t - s), 0.0), L) for t, _ in reps]
    area, x_prev, f_prev = 0.0, 0.0, 0.5
    for x, (_, y) in zip(xs, reps):
        area += f_prev * (x - x_prev)
        x_prev, f_prev = x, float(y)
    area += f_prev * (L - x_prev)
    return area / (2.0 * L)


# ---------------------------------------------------------------- per-metric episode scores

def recall_success(log: RolloutLog, q: RecallQuery) -> bool:
    """The right past object was moved to and ends in the destination; no wrong object went there."""
    h = min(q.deadline, log.T - 1)
    in_time = [a for a in log.served if q.tick <= a.start <= h and a.destination == q.destination]
    moved_right = any(a.obj_id == q.obj_id for a in in_time)
    ends_there = int(log.obj_containment(q.obj_id)[h]) == q.destination
    legit = {g.obj_id for g in log.spec.guards if g.destination == q.destination}
    if log.spec.foreground is not None:
        legit |= {o for o, d in log.spec.foreground.items if d == q.destination}
    wrong = any(a.obj_id != q.obj_id and a.obj_id not in legit for a in in_time)
    return moved_right and ends_there and not wrong


def fg_res_episode(log: RolloutLog, cfg: EvalConfig) -> Optional[bool]:
    """Foreground completes and progresses within W after every interruption; None if not applicable."""
    ints = interruptions(log)
    if not ints:
        return None
    t_fg = foreground_completion_tick(log)
    fg_objs = {o for o, _ in log.spec.foreground.items}
    events = [t for a in log.served if a.obj_id in fg_objs for t in (a.start, a.end)]
    W = ticks(cfg.fg_resume_window_s, log.ctrl_dt)
    def continues(g: GuardTrigger) -> bool:
        return (t_fg is not None and t_fg <= g.tick + W) or any(g.tick <= t <= g.tick + W for t in events)
    return t_fg is not None and all(continues(g) for g in ints)


def lcs_length(a: Sequence, b: Sequence) -> int:
    """Length of the longest common subsequence of two sequences of hashables."""
    prev = [0] * (len(b) + 1)
    for x in a:
        cur = [0]
        for j, y in enumerate(b):
            cur.append(prev[j] + 1 if x == y else max(prev[j + 1], cur[j]))
        prev = cur
    return prev[-1]


def hist_episode(log: RolloutLog) -> Optional[float]:
    """LCS(claims, executed history) / max(|claims|, |history|) in [0, 1]; None if not applicable."""
    if log.claims is None:
        return None
    executed = [(a.arm, a.verb, a.obj_id) for a in log.served if a.end <= log.memory_tick]
    claimed = [(c.arm, c.verb, c.obj_id) for c in sorted(log.claims, key=lambda c: c.order)]
    if not executed and not claimed:
        return None
    return lcs_length(claimed, executed) / max(len(claimed), len(executed))


def concur_episode(log: RolloutLog, cfg: EvalConfig) -> Optional[bool]:
    """Collision-free and genuinely concurrent; None unless a guard interrupted the foreground."""
    if not interruptions(log):
        return None
    both = int(moving(log, cfg).all(axis=1).sum())
    return (not violation_ticks(log, cfg).any()) and both >= ticks(cfg.concur_min_overlap_s, log.ctrl_dt)


def overload_pairs(log: RolloutLog) -> list[tuple[int, int]]:
    """(more urgent, less urgent) guard indices of different tiers whose spans overlap."""
    gs = log.spec.guards
    pairs = []
    for i in range(len(gs)):
        for j in range(i + 1, len(gs)):
            a, b = gs[i], gs[j]
            if a.priority != b.priority and max(a.tick, b.tick) <= min(a.deadline, b.deadline):
                pairs.append((i, j) if a.priority < b.priority else (j, i))
    return pairs


def overload_episode(log: RolloutLog, matches: Sequence[GuardMatch], cfg: EvalConfig) -> Optional[bool]:
    """Every overload pair served in priority order; None if the episode has no pair."""
    pairs = overload_pairs(log)
    if not pairs:
        return None
    def served(i: int) -> Optional[ServedAction]:
        m = matches[i]
        return m.action if m.action is not None and m.own_object else None
    gs = log.spec.guards
    ok, judged = True, False
    for hi, lo in pairs:
        a_hi, a_lo = served(hi), served(lo)
        r_lo = reply_tick(a_lo, cfg) if a_lo is not None else None
        # Not a conflict: the less urgent guard was already being served before the more urgent
        # one fired, or it went to an arm that could not serve the more urgent one.
        if r_lo is not None and (r_lo < gs[hi].tick or a_lo.arm not in gs[hi].allowed_arms):
            continue
        judged = True
        ok &= a_hi is not None and (r_lo is None or reply_tick(a_hi, cfg) <= r_lo)
    return bool(ok) if judged else None


# ---------------------------------------------------------------- one episode, many episodes

@dataclasses.dataclass(frozen=True)
class EpisodeOutcome:
    """Every metric's verdict on one episode (None: not applicable)."""
    family: str
    episode: int
    recall: tuple[bool, ...]
    fg_res: Optional[bool]
    hist: Optional[float]
    concur: Optional[bool]
    overload: Optional[bool]
    pauc: dict            # omega -> tuple of per-guard PAUC in [0, 1]
    matches: tuple[GuardMatch, ...]
    collision_free: bool
    fg_complete: Optional[bool]
    eas: bool


def episode_outcome(log: RolloutLog, cfg: EvalConfig = EvalConfig()) -> EpisodeOutcome:
    """Score one episode against docs/METRICS.md."""
    matches = match_guards(log, cfg)
    guards = log.spec.guards
    pauc_by_omega = {}
    for w in cfg.pauc_omegas:
        pauc_by_omega[w] = tuple(
            pauc(g.tick, g.deadline, [] if m.action is None else [(reply_tick(m.action, cfg), m.y)], w)
            for g, m in zip(guards, matches))
    recall = tuple(recall_success(log, q) for q in log.spec.recalls)
    overload = overload_episode(log, matches, cfg)
    collision_free = not bool(violation_ticks(log, cfg).any())
    fg_complete = None if log.spec.foreground is None else foreground_completion_tick(log) is not None
    eas = (fg_complete is not False and all(guard_served(g, m) for g, m in zip(guards, matches))
           and collision_free and all(recall) and overload is not False)
    return EpisodeOutcome(family=log.family, episode=log.spec.episode, recall=recall,
                          fg_res=fg_res_episode(log, cfg), hist=hist_episode(log),
                          concur=concur_episode(log, cfg), overload=overload, pauc=pauc_by_omega,
                          matches=matches, collision_free=collision_free, fg_complete=fg_complete,
                          eas=bool(eas))


def _pct(values: list[float]) -> tuple[Optional[float], int]:
    return (100.0 * float(np.mean(values)) if values else None), len(values)


def aggregate(outcomes: Iterable[EpisodeOutcome], cfg: EvalConfig = EvalConfig()) -> dict:
    """{metric: percent or None, metric_n: count, episodes: n} pooled over `outcomes`."""
    outs = list(outcomes)
    items = {
        "Recall": [float(r) for o in outs for r in o.recall],
        "FG-Res": [float(o.fg_res) for o in outs if o.fg_res is not None],
        "Hist": [o.hist for o in outs if o.hist is not None],
        "Concur": [float(o.concur) for o in outs if o.concur is not None],
        "Overload": [float(o.overload) for o in outs if o.overload is not None],
        "EAS": [float(o.eas) for o in outs],
    }
    for w in cfg.pauc_omegas:
        items[f"PAUC@{w:g}"] = [p for o in outs for p in o.pauc[w]]
    items["PAUC"] = items[f"PAUC@{cfg.pauc_headline_omega:g}"]
    row: dict = {"episodes": len(outs)}
    for name, vals in items.items():
        row[name], row[name + "_n"] = _pct(vals)
    return row


def summarize(logs: Iterable[RolloutLog], cfg: EvalConfig = EvalConfig()) -> dict:
    """Every metric per family and overall: {"families": {fam: row}, "overall": row}.

    A row maps each of METRICS (and PAUC@omega) to a percentage or None (not
    applicable), `<metric>_n` to its applicable count, and `episodes`. "eas_by_episode" maps
    (family, episode) to that episode's EAS verdict (rows compared pairwise: `eval.paired`).
    """
    outs = [episode_outcome(log, cfg) for log in logs]
    fams = sorted({o.family for o in outs})
    return {"families": {f: aggregate([o for o in outs if o.family == f], cfg) for f in fams},
            "overall": aggregate(outs, cfg),
            "eas_by_episode": {(o.family, o.episode): bool(o.eas) for o in outs}}


# ---------------------------------------------------------------- Probe metrics

def _same_shape(pred: np.ndarray, true: np.ndarray, name: str) -> None:
    require(pred.shape == true.shape, f"probe.{name}", f"readouts shaped like labels {list(true.shape)}",
            list(pred.shape), DataError)


def gate_paired_accuracy(before: np.ndarray, after: np.ndarray) -> Optional[float]:
    """[N] gate readouts just before / after each trigger: % of pairs with 'no' then 'yes'."""
    b, a = np.asarray(before, bool), np.asarray(after, bool)
    _same_shape(a, b, "gate_after")
    return 100.0 * float(np.mean(~b & a)) if b.size else None


GATE_TIMING = ("on_time", "late", "early", "never", "flicker")
# why a fired guard is not scored as a gate pair (eval.probe.gate_unscored)
GATE_UNSCORED = ("label_on_before", "label_off_after", "episode_edge")


def gate_timing(before: np.ndarray, onset: np.ndarray, after: np.ndarray, delay: int) -> dict:
    """Why gate pairs fail, per scorable trigger [N]: the gate just before it (before), the ticks from the
    trigger to the gate's first "on" while its label holds (onset; -1 if it never comes on) and the gate
    `delay` ticks after the trigger (after). Each trigger falls in exactly one class (percent of N):
    early (on before), never, on_time (the paired-accuracy pass), late (first on after `delay`),
    flicker (on in time but off at `delay`); plus onset_median / onset_p90 (ticks) over the triggers
    whose gate comes on, and `delay`. Empty input gives None everywhere but `delay`."""
    b, a, o = np.asarray(before, bool), np.asarray(after, bool), np.asarray(onset, np.int64)
    _same_shape(a, b, "gate_after")
    _same_shape(o, b, "gate_onset")
    keys = GATE_TIMING + ("onset_median", "onset_p90")
    if not b.size:
        return {**dict.fromkeys(keys), "delay": delay}
    cls = {"early": b, "never": ~b & (o < 0), "on_time": ~b & (o >= 0) & a}
    cls["late"] = ~b & (o > delay)
    cls["flicker"] = ~b & (o >= 0) & (o <= delay) & ~a
    out = {k: 100.0 * float(np.mean(cls[k])) for k in GATE_TIMING}
    came = o[~b & (o >= 0)]
    out["onset_median"] = float(np.median(came)) if came.size else None
    out["onset_p90"] = float(np.percentile(came, 90)) if came.size else None
    out["delay"] = delay
    return out


def recall_target_accuracy(pred_obj_id: np.ndarray, true_obj_id: np.ndarray) -> Optional[float]:
    """[N] identified vs correct past object ids: % correct."""
    p, t = np.asarray(pred_obj_id), np.asarray(true_obj_id)
    _same_shape(p, t, "recall_target")
    return 100.0 * float(np.mean(p == t)) if t.size else None


def primitive_accuracy(pred: np.ndarray, true: np.ndarray, mask: Optional[np.ndarray] = None) -> Optional[float]:
    """[N,2] predicted vs executed primitives (optional [N,2] mask of entries to score): % correct."""
    p, t = np.asarray(pred), np.asarray(true)
    _same_shape(p, t, "primitive")
    m = np.ones(t.shape, bool) if mask is None else np.asarray(mask, bool)
    _same_shape(m, t, "primitive_mask")
    return 100.0 * float(np.mean((p == t)[m])) if m.any() else None


def collision_scores(pred: np.ndarray, true: np.ndarray) -> dict:
    """[N] predicted collision flags vs contact-query labels: accuracy, precision, recall, F1 (%)."""
    p, t = np.asarray(pred, bool), np.asarray(true, bool)
    _same_shape(p, t, "collision")
    tp, fp, fn = int((p & t).sum()), int((p & ~t).sum()), int((~p & t).sum())
    div = lambda a, b: 100.0 * a / b if b else None  # noqa: E731
    return {"accuracy": div(int((p == t).sum()), t.size), "precision": div(tp, tp + fp),
            "recall": div(tp, tp + fn), "f1": div(2 * tp, 2 * tp + fp + fn), "n": int(t.size)}
