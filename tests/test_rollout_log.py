"""The rollout log: served actions derived from the arrays, validation, JSON, batches."""
from __future__ import annotations

import json

import numpy as np
import pytest

from arms_jax.plumbing.errors import DataError
from eval import rollout_log as rl
from eval.rollout_log import (EpisodeSpec, ForegroundTask, GuardTrigger, MemoryClaim, ObjectInfo,
                              RecallQuery, ServedAction, derive_served_actions)
from rollout_scenes import BIN, BOX, LEFT, RIGHT, TRAY, Scene

BANANA, CARROT, CUP = 3, 5, 1


def _derive(held, cont, obj=7, settle=2):
    held = np.asarray(held, np.int8)[:, None]
    cont = np.asarray(cont, np.int8)[:, None]
    return derive_served_actions(np.full_like(held, obj, dtype=np.int32), cont, held, settle)


def test_stow_lands_within_settle_window_boundary():
    # held ticks 2..4 by the right arm, released at 5; the tray registers at 7 = 5 + settle.
    held = [-1, -1, 1, 1, 1, -1, -1, -1, -1, -1]
    cont = [-1, -1, -1, -1, -1, -1, -1, 2, 2, 2]
    assert _derive(held, cont, settle=2) == (ServedAction(RIGHT, "stow", 7, TRAY, 2, 7),)
    # one tick less of settling: it never registered in time, so it was just moved.
    assert _derive(held, cont, settle=1) == (ServedAction(RIGHT, "move", 7, -1, 2, 5),)


def test_put_down_unfinished_hold_and_handover():
    held = [0, 0, -1, -1, -1, 1, 1, 1]           # a grasp from tick 0; a second one never released
    cont = [-1] * 8
    assert _derive(held, cont) == (ServedAction(LEFT, "move", 7, -1, 0, 2),)
    # left hands over to right at tick 3; right drops it into the bin at 6.
    held = [-1, 0, 0, 1, 1, -1, -1, -1]
    cont = [-1, -1, -1, -1, -1, -1, 0, 0]
    assert _derive(held, cont) == (ServedAction(LEFT, "move", 7, -1, 1, 3),
                                   ServedAction(RIGHT, "stow", 7, BIN, 3, 6))


def test_receptacle_change_after_pickup_from_a_receptacle():
    sc = Scene(200).stow(RIGHT, BANANA, 10, 50, BIN, 55, until=100).stow(LEFT, BANANA, 100, 150, BOX, 152)
    log = sc.log()
    assert log.served == (ServedAction(RIGHT, "stow", BANANA, BIN, 10, 55),
                          ServedAction(LEFT, "stow", BANANA, BOX, 100, 152))
    c = log.obj_containment(BANANA)
    assert c[54] == -1 and c[55] == BIN and c[120] == -1 and c[199] == BOX
    assert (log.obj_containment(CARROT) == -1).all()


def _full_log():
    sc = Scene(300).stow(LEFT, CUP, 10, 60, BOX, 62).stow(RIGHT, BANANA, 80, 120, BIN, 125)
    sc.move_arm(LEFT, 5, 70).move_arm(RIGHT, 70, 130)
    sc.arm_distance[100:103] = np.float32(0.0123)
    return sc.log("A", foreground=ForegroundTask(((CUP, BOX),), 0),
                  guards=[GuardTrigger(0, 70, 570, BANANA, BIN, 1, (RIGHT,))],
                  recalls=[RecallQuery(200, 290, BANANA, TRAY)],
                  claims=[MemoryClaim(LEFT, "stow", CUP, 0)], memory_tick=250)


def test_json_round_trip_is_exact():
    log = _full_log()
    text = rl.to_json(log)
    back = rl.from_json(text)
    assert back.spec == log.spec and back.served == log.served and back.claims == log.claims
    assert back.memory_tick == 250 and back.ctrl_dt == log.ctrl_dt and back.settle_ticks == 25
    for name in ("arm_distance", "arm_speed", "primitive", "slot_obj", "containment", "held_by"):
        a, b = getattr(log, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert back.obj_pos is None
    assert rl.to_json(back) == text


def test_both_formats_round_trip_exactly_and_the_old_one_is_still_read():
    """/1 (number lists) and /2 (zlib bytes) store the same log bit for bit; a /1 file written before
    /2 existed reads back to the same log, and /2 is the smaller of the two."""
    log = _full_log()
    old, new = (rl.to_json(log, fmt) for fmt in rl.FORMATS)
    assert json.loads(old)["format"] == "arms-rollout-log/1" and json.loads(new)["format"] == rl.FORMAT
    assert "data" in json.loads(old)["arrays"]["slot_obj"] and "zlib" in json.loads(new)["arrays"]["slot_obj"]
    a, b = rl.from_json(old), rl.from_json(new)
    for name in ("arm_distance", "arm_speed", "primitive", "slot_obj", "containment", "held_by"):
        x, y, z = getattr(log, name), getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == z.dtype and x.tobytes() == y.tobytes() == z.tobytes(), name
    assert a.served == b.served == log.served and rl.to_json(a) == rl.to_json(b) == new
    assert len(new) < len(old)
    with pytest.raises(DataError, match="rollout_log.format"):
        rl.to_json(log, "arms-rollout-log/9")


def test_a_corrupt_array_payload_names_the_field():
    d = json.loads(rl.to_json(_full_log()))
    d["arrays"]["held_by"]["zlib"] = d["arrays"]["held_by"]["zlib"][:-8] + "AAAAAAAA"   # bytes, not a stream
    with pytest.raises(DataError, match="rollout_log.held_by"):
        rl.from_dict(d)
    d = json.loads(rl.to_json(_full_log()))
    d["arrays"]["arm_speed"]["shape"] = [7, 2]                                          # wrong length
    with pytest.raises(DataError, match="rollout_log.arm_speed"):
        rl.from_dict(d)


def test_json_rejects_edited_or_foreign_files():
    d = json.loads(rl.to_json(_full_log()))
    d["served"][0][3] = TRAY                      # claim the cup went to the tray
    with pytest.raises(DataError, match="rollout_log.served"):
        rl.from_dict(d)
    with pytest.raises(DataError, match="rollout_log.format"):
        rl.from_dict({"format": "something-else"})
    with pytest.raises(DataError, match="expected JSON"):
        rl.from_json("{not json")


@pytest.mark.parametrize("edit, field", [
    (lambda a: a.update(primitive=np.full((50, 2), 8)), "rollout_log.primitive"),
    (lambda a: a.update(arm_speed=np.zeros((50, 3))), "rollout_log.arm_speed"),
    (lambda a: a.update(containment=np.full((50, 5), 3)), "rollout_log.containment"),
    (lambda a: a.update(arm_distance=np.full(50, np.nan)), "rollout_log.arm_distance"),
    (lambda a: a.update(slot_obj=np.array([1, 2, 3, 4, 99])), "rollout_log.slot_obj"),
])
def test_bad_arrays_name_the_field(edit, field):
    sc = Scene(50)
    arrays = dict(arm_distance=sc.arm_distance, arm_speed=sc.arm_speed, primitive=sc.primitive,
                  slot_obj=np.array([1, 2, 3, 4, 5]), containment=sc.containment, held_by=sc.held_by)
    edit(arrays)
    spec = EpisodeSpec("A", 0, (ObjectInfo(1, "cup"), ObjectInfo(2, "cup"), ObjectInfo(3, "banana"),
                                ObjectInfo(4, "banana"), ObjectInfo(5, "carrot")))
    with pytest.raises(DataError, match=field):
        rl.from_arrays(spec, **arrays)


def test_bad_spec_names_the_field():
    with pytest.raises(DataError, match="rollout_log.family"):
        Scene(50).log("E")
    with pytest.raises(DataError, match="rollout_log.guards.deadline"):
        Scene(50).log(guards=[GuardTrigger(0, 30, 10, BANANA, BIN)])
    with pytest.raises(DataError, match="rollout_log.guards.allowed_arms"):
        Scene(50).log(guards=[GuardTrigger(0, 10, 30, BANANA, BIN, 0, ())])
    with pytest.raises(DataError, match="rollout_log.recalls.obj_id"):
        Scene(50).log(recalls=[RecallQuery(10, 30, 42, BOX)])


def test_from_batch_splits_episodes():
    a = Scene(100).stow(LEFT, CUP, 10, 20, BOX, 22)
    b = Scene(100).stow(RIGHT, CARROT, 30, 40, TRAY, 41)
    arrays = {k: np.stack([getattr(a, k), getattr(b, k)])
              for k in ("arm_distance", "arm_speed", "primitive", "containment", "held_by")}
    arrays["slot_obj"] = np.broadcast_to(np.array([1, 2, 3, 4, 5]), (2, 100, 5))
    specs = [a.log(episode=0).spec, b.log("B", episode=1).spec]
    logs = rl.from_batch(specs, arrays, claims=[None, [MemoryClaim(RIGHT, "stow", CARROT, 0)]])
    assert [l.family for l in logs] == ["A", "B"]
    assert logs[0].served == (ServedAction(LEFT, "stow", CUP, BOX, 10, 22),)
    assert logs[1].served == (ServedAction(RIGHT, "stow", CARROT, TRAY, 30, 41),)
    assert logs[0].claims is None and logs[1].claims == (MemoryClaim(RIGHT, "stow", CARROT, 0),)
    with pytest.raises(DataError, match="from_batch.arrays"):
        rl.from_batch(specs, {k: v for k, v in arrays.items() if k != "held_by"})
    with pytest.raises(DataError, match="leading batch axis"):
        rl.from_batch(specs[:1], arrays)


def test_jsonl_files(tmp_path):
    logs = [_full_log(), Scene(20).log("C", episode=3)]
    path = rl.write_jsonl(tmp_path / "episodes.jsonl", logs)
    back = rl.read_jsonl(path)
    assert [l.spec for l in back] == [l.spec for l in logs] and back[0].served == logs[0].served
    path.write_text(path.read_text() + "{broken\n")
    with pytest.raises(DataError, match="episodes.jsonl:3"):
        rl.read_jsonl(path)


def test_default_deadline():
    assert rl.default_deadline(100, 10.0, 0.02) == 600
