"""PolicyConfig: the `policy` section (ARMS modules, rates and the paper's ablations).

Owned by `arms_jax`; extend fields here, keep `PRESETS` complete.
"""
from __future__ import annotations

import dataclasses

from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Which context modules run, memory capacity and mode, and the control scheme.

    memory_mode: full, none (w/o memory), no_agent_tags (arm and tick dropped),
      no_temporal_order (tick, order and ordinals dropped); see arms_jax.memory.
    memory_capacity: raw memory entries K (consolidated summaries come on top,
      one cell per verb x class x arm).
    memory_sentence_len / memory_sentence_items: tokens of the recall sentence
      and how many matching entries it names (the answer first).
    state_sentence_len: tokens of the embodied-state sentence.
    embodied_state: False = the w/o embodied-state head ablation (its segment
      is removed from the context).
    hard_interrupt: a fired guard stops both arms and runs serially.
    executor: "skill" = a begun arm latches (target slot, destination) and the
      scripted skill moves it; "flow" = the arm executes its 7 columns of the
      backbone's flow-matching chunk tick by tick.
    backbone_stride: 0 = event-driven (the backbone runs only when a gate
      fires, an instruction arrives or an arm's work runs out); n > 0 = also
      every n ticks (the Fixed-rate baseline; 1 = every tick).
    withhold_ticks: an idle arm's "chunk" length: an arm without a task asks the backbone
      again after this many ticks while any instruction is spoken, as an acting arm does
      when its chunk runs out (0 = only on events; the oracle begins a task the moment it
      is feasible, which need not be a tick the policy woke on).
    withhold_retries: at most this many such re-asks in a row; the next event-driven call
      (gate, instruction, a chunk or task that ends, collision) renews them, so a stream
      where nothing happens costs a bounded number of backbone calls.
    echo_wake: the backbone runs again on the tick after a gate fires or an instruction
      arrives: what the event makes possible is observable only then (the frame of an
      object placed at tick t is rendered after t's physics step).
    gate_threshold: trigger probability above which a guard's gate is on.
    instr_len: tokens per instruction slot (BOS, kind tag, text, EOS): 104 holds the longest
      package instruction (94 bytes); a longer one is cut, with an InstructionCutWarning.
    """
    memory_mode: str = one_of("full", ("full", "none", "no_agent_tags", "no_temporal_order"))
    memory_capacity: int = ranged(16, lo=1)
    memory_sentence_len: int = ranged(128, lo=8)
    memory_sentence_items: int = ranged(3, lo=1)
    state_sentence_len: int = ranged(96, lo=8)
    embodied_state: bool = True
    hard_interrupt: bool = False
    # Control scheme (arms_jax.policy): how decisions become joint targets and when the backbone runs.
    executor: str = one_of("skill", ("skill", "flow"))
    backbone_stride: int = ranged(0, lo=0)
    withhold_ticks: int = ranged(25, lo=0)
    withhold_retries: int = ranged(4, lo=0)
    echo_wake: bool = True
    gate_threshold: float = ranged(0.5, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    instr_len: int = ranged(104, lo=8)
    # Batched rollouts (Policy.batch_step): the backbone runs on the woken envs only, gathered
    # `decide_chunk` at a time (as many chunks as envs woke); 0 or >= the batch: on the whole batch.
    # At batch 600 with ~3 % of envs waking per tick some env wakes on almost every tick, so the
    # whole-batch branch would run the backbone ~30x more than needed. The decisions are the same.
    decide_chunk: int = ranged(32, lo=0)

    def validate(self) -> None:
        if self.memory_sentence_items > self.memory_capacity:
            raise ConfigError(f"policy.memory_sentence_items: expected <= policy.memory_capacity "
                              f"({self.memory_capacity}), got {self.memory_sentence_items}")


PRESETS: dict[str, PolicyConfig] = {
    "tiny": PolicyConfig(memory_capacity=8, memory_sentence_items=2, memory_sentence_len=96),
    "small": PolicyConfig(),
    "compact": PolicyConfig(),
    "base": PolicyConfig(memory_capacity=32),
    "pi05": PolicyConfig(memory_capacity=32),
}
