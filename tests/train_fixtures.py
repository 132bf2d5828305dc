"""Small datasets shaped like `arms data build` output (no physics) and tiny run configs for the training tests."""
from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np

from arms_jax import config
from sim_mjx import objects, oracle, streams
from sim_mjx.scene import FINGER_TRAVEL
from train import build, dataset as ds, mcap_io

# Short instructions and history keep the prefix (and the compile) small.
DATA = {"data.instr_len": "16", "data.max_instructions": "3", "data.history": "4", "data.horizon": "4",
        "data.workers": "0", "data.shuffle_buffer": "32", "data.resident_streams": "2"}
SLOTS, HW = 8, 16
PRESENT = 4                     # slots 0..3 hold objects (uid 100 + slot), the rest are empty
EVENTS = ((5, 0), (12, 1), (30, 0))  # (tick, arm) of the robot's completions


def composer(ticks: int) -> streams.Composer:
    return streams.Composer(slot_kind=tuple(objects.KINDS[s % 4] for s in range(SLOTS)), length=ticks, skill_ticks=6)


def fake_rollout(program, seed: int, ticks: int) -> oracle.TickRecord:
    """A TickRecord [T] with consistent labels: three completions into the bin of objects of the class the
    program's recall asks for, the recall target (101, the second completion: what the recall names)
    from the recall until the completion that serves it, seg bands of the present slots, random
    module labels."""
    rng = np.random.default_rng(seed)
    T, N, S = ticks, streams.MAX_INSTR, SLOTS
    recall = np.flatnonzero(program.in_valid & (program.in_kind >= streams.RECALL_ORD))
    cls = int(program.in_what[recall[0]]) if len(recall) and program.in_what[recall[0]] >= 0 else 5
    ev_valid = np.zeros((T, 2), bool)
    ev_uid = np.full((T, 2), -1, np.int32)
    for j, (t, a) in enumerate(EVENTS):
        # with a recall, the last completion moves the recalled object (101) again: that serves it
        ev_valid[t, a], ev_uid[t, a] = True, 101 if (j == 2 and len(recall)) else 100 + j
    recall_target = np.full(T, -1, np.int32)
    if len(recall):
        recall_target[int(program.in_tick[recall[0]]):EVENTS[2][0]] = 101  # open until served
    slot_obj = np.where(np.arange(S) < PRESENT, 100 + np.arange(S), -1).astype(np.int32)
    seg = np.full((HW, HW), -1, np.int32)
    for s in range(PRESENT):
        seg[4:12, s * 4:s * 4 + 3] = s
    arm_slot = rng.integers(-1, PRESENT, (T, 2)).astype(np.int32)
    return oracle.TickRecord(
        action=rng.normal(size=(T, 14)).astype(np.float32),
        proprio=rng.normal(size=(T, 14)).astype(np.float32),
        trigger=rng.random((T, N)) < 0.4, primitive=rng.integers(0, 8, (T, 2)).astype(np.int32),
        collision=rng.random(T) < 0.3, min_dist=rng.random(T).astype(np.float32), recall_target=recall_target,
        arm_mode=rng.integers(0, 3, (T, 2)).astype(np.int32), arm_slot=arm_slot,
        arm_dest=np.where(arm_slot >= 0, rng.integers(0, 3, (T, 2)), -1).astype(np.int32),
        event_valid=ev_valid, event_uid=ev_uid, event_class=np.full((T, 2), cls, np.int32),
        event_dest=np.zeros((T, 2), np.int32), slot_obj=np.tile(slot_obj, (T, 1)),
        containment=np.full((T, S), -1, np.int32), held_by=np.full((T, S), -1, np.int32),
        arm_speed=rng.random((T, 2)).astype(np.float32), paused=np.zeros((T, 2), bool),
        rgb=rng.integers(0, 255, (T, HW, HW, 3), dtype=np.uint8),
        depth=rng.random((T, HW, HW)).astype(np.float16), seg=np.tile(seg, (T, 1, 1)))


# what oracle.init reads of a Scene (an initial oracle state for shard tests, no physics)
_STATE_SCENE = type("S", (), {"home_qpos14": np.zeros(14), "finger_travel": FINGER_TRAVEL})()


_BUILT: dict[tuple[int, int], Path] = {}


def make_dataset(path: Path, streams_n: int = 5, ticks: int = 40) -> Path:
    """`streams_n` shards written by `train.build.to_record` (families A..D in turn; B and C hold a recall).

    Built once per process and shape (10-20 s each time), then copied into `path`: the build is
    deterministic, and every caller gets a directory of its own to write into."""
    key = (streams_n, ticks)
    if key not in _BUILT:
        tmp = tempfile.mkdtemp(prefix="arms_test_data_")
        atexit.register(shutil.rmtree, tmp, True)
        _BUILT[key] = _build_dataset(Path(tmp) / "data", streams_n, ticks)
    shutil.copytree(_BUILT[key], path, dirs_exist_ok=True)
    return path


def _build_dataset(path: Path, streams_n: int, ticks: int) -> Path:
    cfg = config.to_dict(config.preset("tiny"))
    comp = composer(ticks)
    os = jax.tree.map(np.asarray, oracle.init(_STATE_SCENE))
    for i in range(streams_n):
        prog = jax.tree.map(np.asarray, streams.compose(build.stream_key(0, i), build.stream_family(i), comp))
        rec = build.to_record(i, 0, prog, fake_rollout(prog, i, ticks), os, cfg)
        mcap_io.write_stream(ds.shard_path(path, build.stream_id(i)), rec)
    ds.build_index(path, val_fraction=0.2)
    return path


def tiny_cfg(**overrides: str) -> config.RunConfig:
    """The tiny preset with short sequences, batch 4, 6 steps and fast run-loop settings (tests keep
    train.steps and the loss settings fixed so that they share one compiled step)."""
    base = {"train.batch_size": "4", "train.steps": "6", "train.warmup_steps": "2",
            "train.log_every": "1",
            "train.eval_every": "2", "train.eval_batches": "1", "train.checkpoint_every": "2", **DATA}
    return config.override(config.preset("tiny"), {**base, **overrides})


def random_tick_record(seed: int, T: int, S: int, H: int, W: int, ev_valid: np.ndarray, *, trigger_p: float,
                       collision_p: float, event_uid: int, event_class: int):
    """(TickRecord [T] with random module labels and the given completion ticks, an initial oracle
    state): a fake rollout for shard-level tests (no physics)."""
    rng = np.random.default_rng(seed)
    N = streams.MAX_INSTR
    rec = oracle.TickRecord(
        action=rng.normal(size=(T, 14)).astype(np.float32), proprio=rng.normal(size=(T, 14)).astype(np.float32),
        trigger=rng.random((T, N)) < trigger_p, primitive=rng.integers(0, 8, (T, 2)).astype(np.int32),
        collision=rng.random(T) < collision_p, min_dist=rng.random(T).astype(np.float32),
        recall_target=np.full(T, -1, np.int32), arm_mode=rng.integers(0, 3, (T, 2)).astype(np.int32),
        arm_slot=rng.integers(-1, S, (T, 2)).astype(np.int32), arm_dest=rng.integers(-1, 3, (T, 2)).astype(np.int32),
        event_valid=ev_valid, event_uid=np.full((T, 2), event_uid, np.int32),
        event_class=np.full((T, 2), event_class, np.int32),
        event_dest=np.zeros((T, 2), np.int32), slot_obj=np.full((T, S), -1, np.int32),
        containment=np.full((T, S), -1, np.int32), held_by=np.full((T, S), -1, np.int32),
        arm_speed=rng.random((T, 2)).astype(np.float32), paused=np.zeros((T, 2), bool),
        rgb=rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8),
        depth=rng.random((T, H, W)).astype(np.float16), seg=rng.integers(-6, S, (T, H, W)).astype(np.int32))
    os = jax.tree.map(np.asarray, oracle.init(_STATE_SCENE))
    return rec, os
