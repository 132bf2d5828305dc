"""DataConfig (the `data` section) and TrainConfig (the `train` section), with presets.

Owned by `train`; extend fields here, keep `PRESETS` complete.
"""
from __future__ import annotations

import dataclasses

from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The ARMS dataset on disk and its loader."""
    streams: int = ranged(16, lo=1)
    val_fraction: float = ranged(0.1, lo=0.0, hi=1.0, hi_open=True)
    jpeg_quality: int = ranged(90, lo=1, hi=100)
    split_seed: int = 0                                  # seeds the 90/10 stream split
    # Loader (train/data.py). `horizon` must equal the model's action-chunk length.
    horizon: int = ranged(50, lo=1)                      # action chunk H ticks (padded + masked at stream end)
    frames: int = ranged(1, lo=1)                        # current frame + frames-1 past frames
    frame_stride: int = ranged(5, lo=1)                  # ticks between those frames
    max_instructions: int = ranged(4, lo=1)              # I: latest foreground + newest guards/recalls
    instr_len: int = ranged(104, lo=1)                   # L tokens per instruction (as policy.instr_len)
    history: int = ranged(16, lo=0)                      # K most recent completed self-actions
    shuffle_buffer: int = ranged(4096, lo=1)             # samples held for shuffling
    resident_streams: int = ranged(8, lo=1)              # streams interleaved at once
    visit_ticks: int = ranged(128, lo=1)                 # a training run reads streams this many samples at a time
    stream_cache_mb: int = ranged(2048, lo=0)            # prepared streams a run keeps between visits (MiB)
    workers: int = ranged(2, lo=0)                       # JPEG-decode workers (0: in the caller)
    worker_kind: str = one_of("thread", ("thread", "process"))
    prefetch: int = ranged(4, lo=1)                      # batches decoded ahead
    read_processes: int = ranged(0, lo=0)                # shards read + parsed in this many processes (0: one thread)
    # `arms data build`: shards encoded + written in this many processes while the next batch is
    # generated (0: in the build's thread, each after its batch; train.build.ShardWriter)
    write_processes: int = ranged(0, lo=0)
    strict: bool = False                                 # a bad shard fails the run instead of being skipped
    # Normalisation statistics (train/normalize.py): rows kept for exact quantiles.
    norm_reservoir: int = ranged(100_000, lo=1)
    # Live source (train/live.py, `arms train --source live`): oracle streams generated per pool
    # on the device, and how many micro-batches are cut from one pool before the next is generated.
    live_streams: int = ranged(8, lo=1)
    live_reuse: int = ranged(50, lo=1)
    # Validation of the live source. 0 = a separate validation pool of live_streams streams (numbers
    # VAL_OFFSET + i; costs one more pool's generation); f > 0 = the last V = clamp(round(f * E), 1, E - 1)
    # streams of every pool are never drawn for training and validation cuts its batches from them, from
    # the pool resident at that step (no extra generation; the validation set then changes with the pool).
    live_val_fraction: float = ranged(0.0, lo=0.0, hi=1.0, hi_open=True)
    # Expected fraction of training windows cut at decision ticks (an arm's `arm_mode` label is
    # "begin"), the rest uniform over ticks. The policy decides only at its wake-up ticks, where
    # "begin" is the answer, yet a begin labels one tick per task (about 1 % of arm-ticks), so
    # uniform windows teach "withhold" almost only. 0 = uniform (both the Loader and --source live).
    decision_fraction: float = ranged(0.0, lo=0.0, hi=1.0, hi_open=True)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and the run loop.

    `steps` counts optimizer updates; with `grad_accum` = k each update consumes
    k micro-batches of `batch_size // k` samples, so `batch_size` is always the
    effective batch.
    """
    steps: int = ranged(1000, lo=0)
    batch_size: int = ranged(32, lo=1)
    lr: float = ranged(2.5e-5, lo=0.0, lo_open=True)
    seed: int = 0
    # Seed of the initial params alone (-1: `seed`). Instances of one recipe that differ only here see the
    # same streams, batches and step keys (`arms train --seeds`).
    init_seed: int = ranged(-1, lo=-1)
    schedule: str = one_of("warmup_cosine", ("warmup_cosine", "linear", "constant"))
    warmup_steps: int = ranged(1000, lo=0)
    # Learning rate at the end of the decay, as a fraction of `lr` (cosine/linear).
    final_lr_frac: float = ranged(0.1, lo=0.0, hi=1.0)
    # AdamW.
    b1: float = ranged(0.9, lo=0.0, hi=1.0, hi_open=True)
    b2: float = ranged(0.95, lo=0.0, hi=1.0, hi_open=True)
    eps: float = ranged(1e-8, lo=0.0, lo_open=True)
    weight_decay: float = ranged(1e-4, lo=0.0)
    # Global-norm gradient clipping; 0 disables it.
    clip_norm: float = ranged(1.0, lo=0.0)
    # Parameter EMA decay; 0 disables it (no EMA copy is kept). Warmed up: update t uses
    # min(ema_decay, (1 + t) / (10 + t)) (train.optim.ema_decay_at).
    ema_decay: float = ranged(0.0, lo=0.0, hi=1.0, hi_open=True)
    grad_accum: int = ranged(1, lo=1)
    # Parameter-path globs (fnmatch, '/'-joined key paths) left untouched by the optimizer.
    frozen: tuple[str, ...] = ()
    checkpoint_every: int = ranged(1000, lo=1)
    keep_checkpoints: int = ranged(3, lo=1)
    # Loss weights (train/loss.py): flow matching on the action chunk, trigger-gate BCE,
    # per-arm primitive CE, collision BCE, per-arm mode CE, per-arm target-slot CE and
    # destination CE (the policy's decision heads).
    w_flow: float = ranged(1.0, lo=0.0)
    w_gate: float = ranged(0.5, lo=0.0)
    w_primitive: float = ranged(0.5, lo=0.0)
    w_collision: float = ranged(0.5, lo=0.0)
    # No loss term reads it: the policy's memory retrieval is exact (kept so older run configs load).
    w_retrieval: float = ranged(0.5, lo=0.0)
    w_mode: float = ranged(0.5, lo=0.0)
    w_slot: float = ranged(0.5, lo=0.0)
    w_dest: float = ranged(0.5, lo=0.0)
    # The weight of an arm's begin tick in the slot and dest terms (every other labelled tick: 1). The policy
    # reads those heads only when a free arm begins; 1 trains them on every tick alike. Validation always
    # reports them unweighted, and on the begin ticks alone (slot_begin, dest_begin).
    pointer_begin_weight: float = ranged(1.0, lo=0.0)
    # Per sample, each droppable context segment (state, memory) is removed with this
    # probability, so one model can be evaluated with those segments ablated.
    context_dropout: float = ranged(0.1, lo=0.0, hi=1.0)
    # Image augmentation of the head camera in the train step (train/augment.py; openpi's recipe for
    # a non-wrist camera): a crop keeping U[augment_crop, 1] of the area, resized back, a rotation of
    # U[-augment_rotate, augment_rotate] degrees, and colour factors U[1 - s, 1 + s] for brightness,
    # contrast and saturation. Geometric ops warp rgb and seg alike, colour ops rgb only; the frames
    # of one window share a draw. Validation never augments. Strengths 0 (crop 1) are the identity.
    augment: bool = False
    augment_crop: float = ranged(0.9, lo=0.25, hi=1.0)
    augment_rotate: float = ranged(5.0, lo=0.0, hi=45.0)
    augment_brightness: float = ranged(0.3, lo=0.0, hi=1.0)
    augment_contrast: float = ranged(0.4, lo=0.0, hi=1.0)
    augment_saturation: float = ranged(0.5, lo=0.0, hi=1.0)
    # Run loop (train/loop.py).
    eval_every: int = ranged(500, lo=1)                 # validate on the held-out split every N steps
    eval_batches: int = ranged(8, lo=1)                 # at most this many validation batches per pass
    log_every: int = ranged(10, lo=1)                   # metrics read back from the device every N steps
    nan_patience: int = ranged(5, lo=1)                 # this many non-finite steps in a row stop the run
    fsdp: int = ranged(1, lo=1)                         # size of the mesh's 'fsdp' axis (params sharded on it)
    # DAgger (train/dagger.py, `arms train --dagger K`): K rounds, each rolls out the current policy on
    # `dagger_episodes` fresh streams, relabels the visited states with the oracle and adds them to an
    # aggregate of at most `dagger_buffer` streams; after round 1 a fraction `dagger_mix` of every batch
    # comes from the aggregate, the rest from the round-0 source. The `steps` are split evenly over
    # the K + 1 phases, so a DAgger run trains on as many samples as plain behaviour cloning.
    dagger_rounds: int = ranged(0, lo=0)
    dagger_episodes: int = ranged(8, lo=1)
    dagger_buffer: int = ranged(64, lo=1)
    dagger_mix: float = ranged(0.5, lo=0.0, hi=1.0)

    def validate(self) -> None:
        if self.dagger_rounds and self.steps < self.dagger_rounds + 1:
            raise ConfigError(f"train.steps: expected >= train.dagger_rounds + 1 ({self.dagger_rounds + 1}: "
                              f"one phase per round), got {self.steps}")
        if self.dagger_rounds and self.dagger_buffer < self.dagger_episodes:
            raise ConfigError(f"train.dagger_buffer: expected >= train.dagger_episodes ({self.dagger_episodes}), "
                              f"got {self.dagger_buffer}")
        if self.batch_size % self.grad_accum:
            raise ConfigError(f"train.grad_accum: expected a divisor of train.batch_size "
                              f"({self.batch_size}), got {self.grad_accum}")
        for pattern in self.frozen:
            if not pattern or pattern != pattern.strip("/"):
                raise ConfigError(f"train.frozen: expected path globs like 'backbone/*' "
                                  f"(no leading/trailing '/'), got {pattern!r}")


# Augmentation: on where a run trains on many streams for many steps (openpi augments pi0.5's
# non-wrist cameras); off for `tiny`, the preset of tests and of `arms demo`'s few-step run
# (a CPU run of it on few streams: `--train.augment on`, docs/TRAINING.md "Image augmentation").
PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(steps=200, batch_size=8, lr=1e-3, warmup_steps=10,
                        checkpoint_every=100, weight_decay=1e-4, eval_every=50, eval_batches=2),
    "small": TrainConfig(steps=5000, batch_size=64, lr=3e-4, warmup_steps=200,
                         checkpoint_every=1000, ema_decay=0.999, augment=True),
    "compact": TrainConfig(steps=5000, batch_size=64, lr=3e-4, warmup_steps=200,
                           checkpoint_every=1000, ema_decay=0.999, augment=True),
    "base": TrainConfig(steps=20000, batch_size=128, lr=1e-4, warmup_steps=1000,
                        checkpoint_every=2000, ema_decay=0.999, augment=True),
    # openpi's pi0.5 recipe: AdamW b2 0.95, clip 1.0, 1k warmup, cosine to lr/10, EMA 0.99.
    "pi05": TrainConfig(steps=30000, batch_size=32, lr=2.5e-5, warmup_steps=1000,
                        weight_decay=1e-10, ema_decay=0.99, checkpoint_every=5000, augment=True),
}

DATA_PRESETS: dict[str, DataConfig] = {
    "tiny": DataConfig(streams=8, horizon=10, shuffle_buffer=256, resident_streams=4, workers=1),
    # GPU-sized runs read shards in 4 processes: one thread parses ~600 samples/s of 128-sample
    # visits, half what `small` trains at on one H100 (docs/BENCHMARKS.md "Data loader"); live runs
    # validate on held-out streams of each pool (a separate validation pool cost as much as a training pool);
    # `arms data build` encodes shards in 8 processes (one encodes ~900 stream-ticks/s, the GPU generates ~10 K)
    "small": DataConfig(streams=200, decision_fraction=0.25, read_processes=4, live_val_fraction=0.125,
                        write_processes=8),
    "compact": DataConfig(streams=200, decision_fraction=0.25, read_processes=4, live_val_fraction=0.125,
                          write_processes=8),
    "base": DataConfig(streams=1000, decision_fraction=0.25, read_processes=4, live_val_fraction=0.125,
                       write_processes=8),
    "pi05": DataConfig(streams=1000, decision_fraction=0.25, read_processes=4, live_val_fraction=0.125,
                       write_processes=8),
}
