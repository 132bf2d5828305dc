"""Online and Probe metrics on hand-built logs whose answers are worked out by hand (docs/METRICS.md)."""
from __future__ import annotations

import numpy as np
import pytest

from arms_jax.plumbing.errors import ConfigError, DataError
from arms_jax.plumbing.sections import check_section
from eval import metrics as M
from eval.config import PRESETS, EvalConfig
from eval.rollout_log import ForegroundTask, GuardTrigger, MemoryClaim, RecallQuery
from rollout_scenes import BIN, BOX, LEFT, RIGHT, TRAY, Scene

CUP1, CUP2, BANANA, BANANA2, CARROT = 1, 2, 3, 4, 5
CFG = EvalConfig()          # W = 300 ticks, match window 150 ticks, overlap 25 ticks, margin 0.02 m
FG = ForegroundTask(((CUP1, BOX), (CUP2, BOX)), 0)
GUARD = GuardTrigger(0, 200, 700, BANANA, BIN, 0, (RIGHT,))


def family_a(serve=(RIGHT, BANANA, BIN), hard_interrupt=False):
    """Left arm boxes two cups (t_fg = 402); the banana guard fires at 200 and the right arm serves it."""
    sc = Scene(1000).stow(LEFT, CUP1, 50, 150, BOX, 152)
    if hard_interrupt:     # left waits for the right arm: second cup only from 600, boxed at 702
        sc.stow(LEFT, CUP2, 600, 700, BOX, 702).move_arm(LEFT, 40, 200).move_arm(LEFT, 560, 710)
    else:
        sc.stow(LEFT, CUP2, 300, 400, BOX, 402).move_arm(LEFT, 40, 410)
    if serve is not None:
        arm, obj, dest = serve
        sc.stow(arm, obj, 250, 350, dest, 355).move_arm(arm, 220, 361)
    return sc


def outcome(sc, **kw):
    kw.setdefault("foreground", FG)
    kw.setdefault("guards", [GUARD])
    return M.episode_outcome(sc.log(**kw), CFG)


# ---------------------------------------------------------------- PAUC

def test_pauc_closed_forms():
    assert M.pauc(0, 10, [], 0.0) == 0.25 and M.pauc(0, 10, [], 1.0) == 0.25
    for y in (0, 1, 2):
        assert M.pauc(0, 10, [(7, y)], 1.0) == pytest.approx(y / 2)
    assert M.pauc(0, 10, [(5, 2)], 0.0) == pytest.approx(0.625)
    assert M.pauc(0, 10, [(5, 2)], 0.5) == pytest.approx(0.8125)
    assert M.pauc(100, 110, [(95, 2)], 0.0) == pytest.approx(1.0)      # early reply: x clipped to 0
    assert M.pauc(5, 5, [(5, 1)], 0.0) == 0.5 and M.pauc(5, 5, [], 0.0) == 0.25
    # two replies: 0.5 on [0,2), 0 on [2,6), 2 on [6,10] -> (1 + 0 + 8) / 20
    assert M.pauc(0, 10, [(6, 2), (2, 0)], 0.0) == pytest.approx(0.45)
    with pytest.raises(DataError, match="pauc.span"):
        M.pauc(10, 0, [], 0.0)


def test_pauc_matches_numerical_integration():
    rng = np.random.default_rng(0)
    n = 100_000
    for _ in range(30):
        s, L = rng.uniform(-5, 5), rng.uniform(0.5, 20)
        omega = rng.choice([0.0, 0.5, 1.0, rng.uniform()])
        reps = [(s + rng.uniform(-2, L + 2), int(rng.integers(0, 3))) for _ in range(rng.integers(0, 4))]
        x = (np.arange(n) + 0.5) * (L / n)                # midpoints on [0, L]
        f = np.full(n, 0.5)
        for t, y in sorted(reps):                          # later jumps overwrite earlier ones
            f[x >= np.clip((1 - omega) * (t - s), 0, L)] = y
        assert M.pauc(s, s + L, reps, omega) == pytest.approx(f.mean() / 2, abs=1e-4)


# ---------------------------------------------------------------- family A: guard during foreground

def test_family_a_success_by_hand():
    o = outcome(family_a())
    assert o.fg_res is True and o.concur is True and o.collision_free and o.fg_complete and o.eas
    m, = o.matches
    assert m.own_object and m.y == 2 and (m.action.arm, m.action.start) == (RIGHT, 250)
    # span [200, 700], L = 500, grasp at 250: x = 50 (1 - omega)
    assert o.pauc[0.0][0] == pytest.approx((0.5 * 50 + 2 * 450) / 1000)
    assert o.pauc[0.5][0] == pytest.approx((0.5 * 25 + 2 * 475) / 1000)
    assert o.pauc[1.0][0] == pytest.approx(1.0)
    assert o.recall == () and o.overload is None and o.hist is None


@pytest.mark.parametrize("serve, y, own", [
    ((RIGHT, BANANA, BOX), 1, True),        # right object, wrong receptacle
    ((RIGHT, BANANA2, BIN), 1, False),      # same-class twin to the right receptacle
    ((RIGHT, CARROT, BIN), 0, False),       # wrong object
])
def test_reply_scores_and_pauc(serve, y, own):
    o = outcome(family_a(serve=serve))
    m, = o.matches
    assert (m.y, m.own_object) == (y, own) and not o.eas
    assert o.pauc[1.0][0] == pytest.approx(y / 2)
    assert o.pauc[0.0][0] == pytest.approx((0.5 * 50 + y * 450) / 1000)


def test_unserved_late_and_wrong_arm_guards():
    o = outcome(family_a(serve=None))
    assert o.matches[0].action is None and o.pauc[0.5] == (0.25,) and not o.eas
    late = family_a(serve=None).stow(RIGHT, BANANA, 750, 800, BIN, 805)
    o = outcome(late)
    assert o.matches[0].action is None and o.pauc[0.0] == (0.25,) and not o.eas
    # the left arm was not free for this guard: right reply, no EAS, full PAUC credit
    o = outcome(family_a(serve=(LEFT, BANANA, BIN)))
    assert o.matches[0].y == 2 and o.pauc[1.0] == (1.0,) and not o.eas


def test_foreground_actions_never_answer_a_guard():
    # the cups grasped at 50 and 300 lie inside the guard's window [50, 700] but belong to the foreground
    o = outcome(family_a(serve=None))
    assert o.matches[0].action is None
    # without a foreground spec the same cup would be a stray (wrong-object) reply
    o = outcome(family_a(serve=None), foreground=None)
    assert o.matches[0].action.obj_id == CUP1 and o.matches[0].y == 0


def test_hard_interrupt_fails_fg_res_and_concur():
    o = outcome(family_a(hard_interrupt=True))
    # progress events 50, 152, 600, 702; none in [200, 500] and t_fg = 702 > 500
    assert o.fg_res is False and o.fg_complete is True
    # never both moving: left stops on [200, 560), right moves on [220, 361)
    assert o.concur is False and o.collision_free
    assert o.eas   # EAS does not ask for continuation: completed, served, no contact


def test_collision_rules():
    sc = family_a()
    sc.arm_distance[100] = 0.01            # close while only the left arm moves: allowed
    assert outcome(sc).concur is True
    sc.arm_distance[300:306] = 0.015       # close while both move: violation
    o = outcome(sc)
    assert o.concur is False and not o.collision_free and not o.eas
    sc = family_a()
    sc.arm_distance[100] = -0.001          # touching is a violation even with one arm still
    assert outcome(sc).concur is False
    sc = family_a()
    sc.arm_distance[100] = 0.02            # exactly at the margin: not below it
    assert outcome(sc).concur is True


def test_applicability_when_guard_fires_after_foreground():
    late_guard = GuardTrigger(0, 500, 900, BANANA, BIN, 0, (RIGHT,))
    sc = Scene(1000).stow(LEFT, CUP1, 50, 150, BOX, 152).stow(LEFT, CUP2, 300, 400, BOX, 402)
    sc.stow(RIGHT, BANANA, 550, 600, BIN, 603)
    o = outcome(sc, guards=[late_guard])
    assert o.fg_res is None and o.concur is None and o.eas
    # a foreground that never completes fails FG-Res and EAS
    sc = Scene(1000).stow(LEFT, CUP1, 50, 150, BOX, 152).stow(RIGHT, BANANA, 250, 350, BIN, 355)
    sc.move_arm(LEFT, 40, 900).move_arm(RIGHT, 220, 361)
    o = outcome(sc)
    assert o.fg_complete is False and o.fg_res is False and not o.eas


# ---------------------------------------------------------------- family B: recall

def family_b():
    """The right arm bins banana 3 (t 50) then banana 4 (t 200); recall 'the second one' at 400."""
    return (Scene(1000).stow(RIGHT, BANANA, 50, 150, BIN, 152)
            .stow(RIGHT, BANANA2, 200, 300, BIN, 302, until=450))


QUERY = RecallQuery(400, 900, BANANA2, BOX)


def recall_ok(sc):
    o = M.episode_outcome(sc.log("B", recalls=[QUERY]), CFG)
    assert o.eas == o.recall[0]      # nothing else is asked of a pure recall episode
    return o.recall[0]


def test_recall_cases():
    assert recall_ok(family_b().stow(LEFT, BANANA2, 450, 550, BOX, 553))
    assert not recall_ok(family_b().stow(LEFT, BANANA, 450, 550, BOX, 553))        # the first one
    assert not recall_ok(family_b().stow(LEFT, BANANA2, 450, 550, TRAY, 553))      # wrong receptacle
    both = family_b().stow(LEFT, BANANA2, 450, 550, BOX, 553).stow(RIGHT, BANANA, 560, 650, BOX, 655)
    assert not recall_ok(both)                                                      # and a wrong one too
    gone = family_b().stow(LEFT, BANANA2, 450, 550, BOX, 553, until=700).stow(LEFT, BANANA2, 700, 800, TRAY, 803)
    assert not recall_ok(gone)                                                      # does not end there
    assert not recall_ok(family_b().stow(LEFT, BANANA2, 905, 950, BOX, 953))       # after the deadline
    assert not recall_ok(family_b())                                                # nothing done


# ---------------------------------------------------------------- Hist

@pytest.mark.parametrize("claims, want", [
    ([MemoryClaim(RIGHT, "stow", BANANA, 0), MemoryClaim(RIGHT, "stow", BANANA2, 1)], 1.0),
    ([MemoryClaim(RIGHT, "stow", BANANA2, 5), MemoryClaim(RIGHT, "stow", BANANA, 2)], 1.0),  # order field sorts
    ([MemoryClaim(RIGHT, "stow", BANANA, 1), MemoryClaim(RIGHT, "stow", BANANA2, 0)], 0.5),  # swapped order
    ([MemoryClaim(LEFT, "stow", BANANA, 0), MemoryClaim(RIGHT, "stow", BANANA2, 1)], 0.5),   # wrong arm
    ([MemoryClaim(-1, "stow", BANANA, 0), MemoryClaim(-1, "stow", BANANA2, 1)], 0.0),       # no arm tags
    ([MemoryClaim(RIGHT, "stow", BANANA, 0), MemoryClaim(RIGHT, "stow", CARROT, 1),
      MemoryClaim(RIGHT, "stow", BANANA2, 2)], 2 / 3),                                       # invented entry
    ([MemoryClaim(RIGHT, "stow", BANANA, 0)], 0.5),                                          # missing entry
    ([], 0.0),
    (None, None),
])
def test_hist_by_hand(claims, want):
    # memory read at 400: the third action (boxing banana 4, ends 553) has not happened yet
    sc = family_b().stow(LEFT, BANANA2, 450, 550, BOX, 553)
    o = M.episode_outcome(sc.log("B", recalls=[QUERY], claims=claims, memory_tick=400), CFG)
    assert o.hist == (None if want is None else pytest.approx(want))


def test_lcs_length():
    assert M.lcs_length("ABCBDAB", "BDCABA") == 4
    assert M.lcs_length([], [1]) == 0 and M.lcs_length([1, 2, 3], [1, 2, 3]) == 3


# ---------------------------------------------------------------- family D: overload

URGENT_CARROT = GuardTrigger(1, 120, 620, CARROT, TRAY, 0, (LEFT, RIGHT))
LAX_BANANA = GuardTrigger(0, 100, 600, BANANA, BIN, 1, (LEFT, RIGHT))


def overload(carrot_at, banana_at, guards=(LAX_BANANA, URGENT_CARROT)):
    sc = Scene(1000)
    if carrot_at is not None:
        sc.stow(LEFT, CARROT, carrot_at, carrot_at + 80, TRAY, carrot_at + 82)
    if banana_at is not None:
        sc.stow(RIGHT, BANANA, banana_at, banana_at + 80, BIN, banana_at + 82)
    return M.episode_outcome(sc.log("D", guards=guards), CFG)


def test_overload_order():
    assert M.overload_pairs(Scene(1000).log("D", guards=[LAX_BANANA, URGENT_CARROT])) == [(1, 0)]
    o = overload(200, 400)
    assert o.overload is True and o.eas
    o = overload(400, 200)
    assert o.overload is False and not o.eas
    assert overload(300, 300).overload is True           # served together: nothing was deferred
    assert overload(None, 200).overload is False          # urgent one never served
    assert overload(200, None).overload is True and not overload(200, None).eas
    same_tier = (LAX_BANANA, URGENT_CARROT._replace(priority=1))
    assert overload(400, 200, same_tier).overload is None
    apart = (LAX_BANANA, URGENT_CARROT._replace(tick=650, deadline=900))
    assert overload(700, 200, apart).overload is None
    # already being served before the urgent guard fired: nothing could be deferred
    assert overload(400, 110).overload is None
    # served by an arm that could not serve the urgent guard: no priority conflict either
    left_only = (LAX_BANANA, URGENT_CARROT._replace(allowed_arms=(LEFT,)))
    assert overload(400, 200, left_only).overload is None


# ---------------------------------------------------------------- summaries

def test_summarize_weights_by_counts():
    logs = [family_a().log(foreground=FG, guards=[GUARD]),
            family_a(serve=None).log(foreground=FG, guards=[GUARD], episode=1),
            family_b().stow(LEFT, BANANA2, 450, 550, BOX, 553).log("B", recalls=[QUERY])]
    s = M.summarize(logs, CFG)
    a, b, all_ = s["families"]["A"], s["families"]["B"], s["overall"]
    assert (a["EAS"], a["EAS_n"], b["EAS"], b["EAS_n"]) == (50.0, 2, 100.0, 1)
    assert all_["EAS"] == pytest.approx(200 / 3) and all_["episodes"] == 3      # not (50 + 100) / 2
    assert a["Recall"] is None and a["Recall_n"] == 0 and all_["Recall"] == 100.0 and all_["Recall_n"] == 1
    assert a["FG-Res"] == 100.0 and a["FG-Res_n"] == 2     # both foregrounds kept going through the guard
    # PAUC@1: (100 + 25) / 2 over the two guards; the PAUC column is omega = 0.5
    assert a["PAUC@1"] == pytest.approx(62.5) and a["PAUC@1_n"] == 2
    assert a["PAUC"] == a["PAUC@0.5"] == pytest.approx((96.25 + 25) / 2)
    assert b["PAUC"] is None and b["PAUC_n"] == 0
    assert set(M.METRICS) <= set(all_)


# ---------------------------------------------------------------- Probe metrics

def test_probe_metrics_by_hand():
    assert M.gate_paired_accuracy([0, 0, 1, 0], [1, 0, 1, 1]) == 50.0
    assert M.recall_target_accuracy([3, 4, 4], [3, 4, 5]) == pytest.approx(200 / 3)
    pred, true = np.array([[0, 1], [2, 2]]), np.array([[0, 1], [2, 3]])
    assert M.primitive_accuracy(pred, true) == 75.0
    assert M.primitive_accuracy(pred, true, mask=[[1, 1], [1, 0]]) == 100.0
    c = M.collision_scores([1, 1, 0, 0, 1], [1, 0, 0, 1, 1])      # tp 2, fp 1, fn 1, tn 1
    assert c["accuracy"] == 60.0 and c["n"] == 5
    assert c["precision"] == c["recall"] == c["f1"] == pytest.approx(200 / 3)
    c = M.collision_scores([0, 0], [0, 0])
    assert c["accuracy"] == 100.0 and c["precision"] is c["recall"] is c["f1"] is None
    assert M.gate_paired_accuracy([], []) is None and M.primitive_accuracy(pred, true, np.zeros((2, 2))) is None
    with pytest.raises(DataError, match="probe.recall_target"):
        M.recall_target_accuracy([1, 2], [1, 2, 3])


# ---------------------------------------------------------------- config

def test_eval_config_presets_and_rules():
    for cfg in PRESETS.values():
        check_section(cfg, "eval")
    with pytest.raises(ConfigError, match="eval.pauc_headline_omega"):
        check_section(EvalConfig(pauc_headline_omega=0.25), "eval")
    with pytest.raises(ConfigError, match="eval.pauc_omegas"):
        check_section(EvalConfig(pauc_omegas=(0.0, 1.5)), "eval")
    assert M.ticks(CFG.match_window_s, 0.02) == 150 and M.ticks(CFG.fg_resume_window_s, 0.02) == 300
