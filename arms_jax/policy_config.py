"""PolicyConfig: the `policy` section (ARMS modules, rates and the paper's ablations).

Owned by `arms_jax`; extend fields here, keep `PRESETS` complete.
"""
from __future__ import annotations

import dataclasses

from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Which context modules run, memory capacity and mode, and the control scheme."""
    memory_mode: str = one_of("full", ("full", "none", "no_agent_tags", "no_temporal_order"))
    memory_capacity: int = ranged(16, lo=1)
    embodied_state: bool = True
    hard_interrupt: bool = False


PRESETS: dict[str, PolicyConfig] = {
    "tiny": PolicyConfig(),
    "small": PolicyConfig(),
    "base": PolicyConfig(),
    "pi05": PolicyConfig(),
}
