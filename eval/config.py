"""EvalConfig (the `eval` section) with presets.

Owned by `eval`; extend fields here, keep `PRESETS` complete. The metric
thresholds below are the ones docs/METRICS.md names.
"""
from __future__ import annotations

import dataclasses

from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The Online and Probe protocols and their metric thresholds."""
    episodes_per_family: int = ranged(150, lo=1)
    split: str = one_of("heldout", ("train", "heldout"))
    seed: int = 0
    # Concur: arms closer than this (signed distance, m) while both move is a violation.
    collision_margin_m: float = ranged(0.02, lo=0.0)
    # An arm "moves" at a tick when its end-effector speed exceeds this (m/s).
    moving_speed: float = ranged(0.01, lo=0.0)
    # Concur: both arms must move together for at least this long (s).
    concur_min_overlap_s: float = ranged(0.5, lo=0.0)
    # Guard deadline = trigger + this (s) when the stream composer gives none.
    timeliness_window_s: float = ranged(10.0, lo=0.0, lo_open=True)
    # Greedy guard-reply matching also accepts replies this long (s) before the trigger (OmniPro: 3 s).
    match_window_s: float = ranged(3.0, lo=0.0)
    # FG-Res: after an interruption the foreground must progress within this window (s).
    fg_resume_window_s: float = ranged(6.0, lo=0.0, lo_open=True)
    # How long (s) after a release an object may take to register in a receptacle.
    settle_s: float = ranged(0.5, lo=0.0)
    # PAUC: omega values reported, the one shown in the PAUC column, and the reply instant.
    pauc_omegas: tuple[float, ...] = (0.0, 0.5, 1.0)
    pauc_headline_omega: float = ranged(0.5, lo=0.0, hi=1.0)
    pauc_reply_at: str = one_of("grasp", ("grasp", "complete"))
    # A suite's later rollout groups (the Oracle's) compile on a host thread while the first runs
    # (on a CPU, compiling and rolling out share the same cores). Off until timed on a card.
    compile_ahead: bool = False

    def validate(self) -> None:
        if not self.pauc_omegas or any(not 0.0 <= w <= 1.0 for w in self.pauc_omegas):
            raise ConfigError(f"eval.pauc_omegas: expected a non-empty tuple of values in [0, 1], "
                              f"got {self.pauc_omegas!r}")
        if self.pauc_headline_omega not in self.pauc_omegas:
            raise ConfigError(f"eval.pauc_headline_omega: expected one of pauc_omegas "
                              f"{self.pauc_omegas!r}, got {self.pauc_headline_omega!r}")


PRESETS: dict[str, EvalConfig] = {
    "tiny": EvalConfig(episodes_per_family=4),
    "small": EvalConfig(),
    "compact": EvalConfig(),
    "base": EvalConfig(),
    "pi05": EvalConfig(),
}
