"""Small synthetic datasets and tiny run configs shared by the training tests."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from arms_jax import config
from train import dataset as ds
from train.synthetic import synthetic_record

# Short instructions and history keep the prefix (and the compile) small.
DATA = {"data.instr_len": "16", "data.max_instructions": "3", "data.history": "4", "data.horizon": "4",
        "data.workers": "0", "data.shuffle_buffer": "32", "data.resident_streams": "2"}


def make_dataset(path: Path, streams: int = 5, ticks: int = 24) -> Path:
    """Synthetic streams whose recall target is an object the robot handled (so retrieval is supervised)."""
    recs = []
    for i in range(streams):
        r = synthetic_record(f"s{i:02d}", seed=i, ticks=ticks)
        ev_obj = np.array([e["obj_id"] for e in r.events])
        r.labels["recall_target"] = np.where(np.arange(ticks) > ticks // 2, ev_obj[0], -1).astype(np.int32)
        r.labels["arm_mode"] = np.stack([np.arange(ticks) % 3, (np.arange(ticks) + 1) % 3], 1).astype(np.int32)
        recs.append(r)
    ds.write_dataset(path, recs, val_fraction=0.2)
    return path


def tiny_cfg(**overrides: str) -> config.RunConfig:
    """The tiny preset with short sequences, batch 4, 6 steps and fast run-loop settings (tests keep
    train.steps and the loss settings fixed so that they share one compiled step)."""
    base = {"train.batch_size": "4", "train.steps": "6", "train.warmup_steps": "2",
            "train.log_every": "1",
            "train.eval_every": "2", "train.eval_batches": "1", "train.checkpoint_every": "2", **DATA}
    return config.override(config.preset("tiny"), {**base, **overrides})
