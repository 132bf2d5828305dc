"""The training loss of the ARMS policy: flow matching on the dual-arm chunk plus every head the policy reads.

    total = w_flow * flow + w_gate * gate + w_primitive * primitive + w_collision * collision
          + w_mode * mode + w_slot * slot + w_dest * dest

The params are the policy's own tree (`Policy.init_params`: "model", "decision",
"action_q01", "action_q99"; the quantiles are frozen, see train.batch.FROZEN).
Per sample, `train.batch.policy_forward` runs the policy's teacher-forced
`perceive` and `context`; the prefix is embedded exactly as `Policy.decide` does
and one joint forward gives the flow loss and the prefix outputs the mode head
(models.arms_model.mode_logits) and the decision heads
(arms_jax.decision.decision_logits) read.

Each term is a mean over the batch entries that carry its label (a padding
sample of a final partial batch adds nothing): flow = MSE between predicted and
target velocity over the valid ticks and real action dims; gate = BCE of each
spoken guard's logit vs `labels.trigger[slot]`; primitive = CE over the 8
primitives per arm; collision = BCE; mode = CE over continue/begin/withhold per
arm (`labels.arm_mode`, -1 unknown); slot = CE over the policy's S + 1 target
choices per arm (`labels.arm_slot`, -1 = the "none" choice; a label naming an
empty slot is skipped); dest = CE over the receptacles per arm, only where the
arm has a task (`labels.arm_dest` >= 0). The primitive / collision terms are 0
with `policy.embodied_state = false` (the policy zeroes that head's outputs).

There is no retrieval term: the policy's memory retrieval is exact
(arms_jax.memory.retrieve) and nothing learned reads memory at inference.

Ablations, and where they act:
  inference-time (one trained model serves them all): w/o memory
    (`policy.memory_mode = none`: the memory segment is removed) and w/o
    embodied-state head (`policy.embodied_state = false`: the state segment is
    removed). `train.context_dropout = p` removes each of these segments per
    sample with probability p (the same drop vector `arms_jax.context.build`
    applies), so the model has seen its context without them.
    The hard-interrupt ablation is a control scheme and needs no training.
  train-time: memory w/o agent-causal tags and w/o temporal order change what
    the memory *contains*; the training memory is initialised in the policy's
    mode, so it holds (and renders) what the policy's would.
"""
from __future__ import annotations

from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp

from arms_jax import decision
from arms_jax.policy import BEGIN, Switches
from models import arms_model, heads
from train import batch as B

TERMS = ("flow", "gate", "primitive", "collision", "mode", "slot", "dest")
# Reported, not optimised: slot and destination CE on the begin ticks alone (labels.arm_mode = begin), the only
# ticks whose choice the policy latches (arms_jax.policy.Policy.act); the terms above also count the ticks
# an arm continues a task, where its object is in the state sentence and the image.
DIAGNOSTICS = ("slot_begin", "dest_begin")


def weights_of(train_cfg: Any) -> dict[str, float]:
    """{term: weight} from a TrainConfig (its w_* fields)."""
    return {t: float(getattr(train_cfg, f"w_{t}")) for t in TERMS}


def _ce(logits: jax.Array, label: jax.Array, ok: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(sum of CE over the entries with ok, their count) for per-arm logits [2, C] and labels [2]."""
    w = ok.astype(jnp.float32) * valid
    ce = heads.softmax_xent(logits, jnp.clip(label, 0, logits.shape[-1] - 1))
    return (ce * w).sum(), w.sum()


def sample_terms(params: dict, tables: B.Tables, key: jax.Array, s: dict, dropout: float,
                 switches: Optional[Switches] = None, begin_weight: float = 1.0
                 ) -> dict[str, tuple[jax.Array, jax.Array]]:
    """One (normalised) sample -> {term: (summed loss, weight)} (float32 scalars), TERMS and DIAGNOSTICS.

    A term's batch value is sum(loss) / sum(weight) over the batch. switches: the ablations of the
    model trained (default: the tables' policy config's); data, so models that differ only in them
    share one program (train.step, several models). begin_weight (`train.pointer_begin_weight`): the
    weight of an arm's begin tick in the slot and dest terms, every other labelled tick weighing 1.
    """
    pol = tables.policy
    mc = pol.model_cfg
    mp = params["model"]
    k_flow, k_drop, k_state = jax.random.split(key, 3)
    valid = s["valid"].astype(jnp.float32)
    lab = s["labels"]
    sw = Switches.of(pol.policy_cfg) if switches is None else switches
    c, obj_start, p, obs = B.policy_forward(tables, params, s, k_state, B.drop_vector(tables, k_drop, dropout, sw),
                                            sw)
    x = jnp.where(c.use_embed[:, None], c.embeds.astype(mc.compute_dtype), arms_model.embed_tokens(mp, mc, c.tokens))

    H = mc.action_horizon
    act_valid = s["action_mask"][:H]
    flow, aux = arms_model.flow_loss(mp, mc, k_flow, x, c.mask, s["action"][:H], act_valid)
    w_flow = valid * act_valid.any()
    out = {"flow": (flow * w_flow, w_flow)}

    w = p["guard"].astype(jnp.float32) * valid
    out["gate"] = ((heads.sigmoid_xent(p["gate_logit"], lab["trigger"].astype(jnp.float32)) * w).sum(), w.sum())

    # without the embodied-state head the policy zeroes its outputs: no label weighs them
    es = valid * jnp.asarray(sw.embodied_state, jnp.float32)
    prim = lab["primitive"]
    out["primitive"] = _ce(p["primitive_logits"], prim, (prim >= 0) & (prim < len(heads.PRIMITIVES)), es)
    out["collision"] = (heads.sigmoid_xent(p["collision_logit"], lab["collision"].astype(jnp.float32)) * es, es)

    prefix_out = aux["prefix_out"]
    m = lab["arm_mode"]
    out["mode"] = _ce(arms_model.mode_logits(mp, prefix_out, c.mask), m, (m >= 0) & (m < len(heads.ARM_MODES)),
                      valid)
    target, w = B.slot_target(lab, obs.slot_uid)
    # the destination reads the labelled target's object token (teacher forcing of the pointer)
    dl = decision.decision_logits(params["decision"], prefix_out, c.mask, obj_start, obs.slot_uid >= 0,
                                  decision.slot_of_choice(target, obs.slot_uid.shape[0]))
    begin = m == BEGIN                                          # [2] the ticks the policy reads the pointer
    w_ptr = valid * jnp.where(begin, jnp.asarray(begin_weight, jnp.float32), 1.0)
    d = lab["arm_dest"]
    d_ok = (d >= 0) & (d < decision.NUM_DEST)
    out["slot"] = _ce(dl["slot"], target, w > 0, w_ptr)
    out["dest"] = _ce(dl["dest"], d, d_ok, w_ptr)
    out["slot_begin"] = _ce(dl["slot"], target, (w > 0) & begin, valid)
    out["dest_begin"] = _ce(dl["dest"], d, d_ok & begin, valid)
    zero = jnp.zeros((), jnp.float32)
    return {t: tuple(jnp.asarray(v, jnp.float32) for v in out.get(t, (zero, zero))) for t in TERMS + DIAGNOSTICS}


def batch_terms(params: dict, tables: B.Tables, key: jax.Array, batch: dict, norm: Mapping[str, Any],
                dropout: float, switches: Optional[Switches] = None, begin_weight: float = 1.0
                ) -> dict[str, tuple[jax.Array, jax.Array]]:
    """Batched loader arrays (leading axis B) -> {term: (summed loss [], summed weight [])} over the batch.

    `norm`: {"action", ...} NormStats (arrays); one PRNG key per sample is split from `key`.
    The frozen leaves (train.batch.FROZEN) get no gradient.
    """
    params = {k: (jax.lax.stop_gradient(v) if k in B.FROZEN else v) for k, v in params.items()}
    keys = jax.random.split(key, batch["valid"].shape[0])
    fn = lambda k, s: sample_terms(params, tables, k, B.normalize_sample(s, norm), dropout, switches,  # noqa: E731
                                   begin_weight)
    terms = jax.vmap(fn)(keys, batch)
    return {t: (terms[t][0].sum(), terms[t][1].sum()) for t in TERMS + DIAGNOSTICS}


def pooled(sums: Mapping[str, tuple[Any, Any]], weights: Mapping[str, float]) -> dict:
    """{term: (loss sum, weight sum)} -> {term: sum / weight (0 without weight), "total": weighted sum of
    TERMS} (DIAGNOSTICS, where given, are pooled alike and weigh nothing)."""
    metrics = {t: sums[t][0] / jnp.maximum(sums[t][1], 1.0) for t in TERMS + DIAGNOSTICS if t in sums}
    metrics["total"] = sum(weights[t] * metrics[t] for t in TERMS)
    return metrics


def batch_loss(params: dict, tables: B.Tables, weights: Mapping[str, float], key: jax.Array,
               batch: dict, norm: Mapping[str, Any], dropout: float,
               switches: Optional[Switches] = None, begin_weight: float = 1.0) -> tuple[jax.Array, dict]:
    """Batched loader arrays (leading axis B) -> (total loss [], metrics {term: mean, "total"}); see batch_terms."""
    metrics = pooled(batch_terms(params, tables, key, batch, norm, dropout, switches, begin_weight), weights)
    return metrics["total"], metrics
