"""The training loss: flow matching on the dual-arm chunk plus the context modules' heads.

    total = w_flow * flow + w_gate * gate + w_primitive * primitive
          + w_collision * collision + w_retrieval * retrieval + w_mode * mode

Each term is a mean over the batch entries that carry its label (a sample
whose label is unknown, or a padding sample of a final partial batch, adds
nothing): flow = MSE between predicted and target velocity over the valid
ticks and real action dims (models.arms_model.flow_loss); gate = BCE of each
active guard's trigger logit vs `labels.trigger[guard_id]`; primitive = CE over
the 8 primitives per arm (`labels.primitive` [2]); collision = BCE
(`labels.collision`); retrieval = CE over the memory entries, the target being
the newest entry holding the object `labels.recall_target` (samples with an
active recall instruction whose target is in memory); mode = CE over
continue/begin/withhold per arm (`labels.arm_mode` [2], -1 unknown; datasets
without that label leave it at 0 weight).

Ablations, and where they act:
  inference-time (one trained model serves them all): w/o memory
    (`policy.memory_mode = none`: the memory segment is removed) and w/o
    embodied-state head (`policy.embodied_state = false`: the state segment is
    removed). `train.context_dropout = p` removes each of these segments per
    sample with probability p during training, so the model has seen its
    context without them; removal keeps every shape (arms_jax.context.build).
    The hard-interrupt ablation is a control scheme and needs no training.
  train-time (train a model per setting, set at training as at evaluation):
    memory w/o agent-causal tags (`no_agent_tags`: arms unnamed, no times) and
    memory w/o temporal order (`no_temporal_order`: no times, entries shuffled)
    change what the memory *contains*, so the batch builder renders the memory
    entries that way too. Setting `policy.memory_mode = none` or
    `embodied_state = false` at training drops the segment for every sample.
"""
from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp

from models import arms_model, heads
from models.config import ModelConfig
from train import batch as B

TERMS = ("flow", "gate", "primitive", "collision", "retrieval", "mode")


def weights_of(train_cfg: Any) -> dict[str, float]:
    """{term: weight} from a TrainConfig (its w_* fields)."""
    return {t: float(getattr(train_cfg, f"w_{t}")) for t in TERMS}


def sample_terms(params: Any, mcfg: ModelConfig, tables: B.Tables, key: jax.Array, s: dict,
                 dropout: float) -> dict[str, tuple[jax.Array, jax.Array]]:
    """One (normalised) sample -> {term: (summed loss, weight)} (float32 scalars).

    A term's batch value is sum(loss) / sum(weight) over the batch.
    """
    k_flow, k_drop, k_mem = jax.random.split(key, 3)
    valid = s["valid"].astype(jnp.float32)
    images, cam_mask = B.camera_images(mcfg, s["rgb"], s["frame_mask"])
    vis, vmask = arms_model.encode_images(params, mcfg, images, cam_mask)
    mem = B.memory_entries(tables, s, k_mem) if tables.memory_items else None
    c = B.build_context(tables, vis, vmask, s, mem, B.drop_vector(tables, k_drop, dropout))
    tok_emb = arms_model.embed_tokens(params, mcfg, c.tokens)
    prefix = jnp.where(c.use_embed[:, None], c.embeds.astype(tok_emb.dtype), tok_emb)

    H = mcfg.action_horizon
    act_valid = s["action_mask"][:H]
    flow, aux = arms_model.flow_loss(params, mcfg, k_flow, prefix, c.mask, s["action"][:H], act_valid)
    w_flow = valid * act_valid.any()
    out = {"flow": (flow * w_flow, w_flow)}

    label, w = B.gate_targets(s)
    logits = arms_model.gate_logits(params, mcfg, vis, vmask, s["instr_ids"], s["instr_mask"])
    w = w * valid
    out["gate"] = ((heads.sigmoid_xent(logits, label) * w).sum(), w.sum())

    labels = s["labels"]
    st = arms_model.state_logits(params, mcfg, vis, vmask, s["proprio"])
    if "primitive" in labels:
        prim = labels["primitive"]
        w = ((prim >= 0) & (prim < len(heads.PRIMITIVES))).astype(jnp.float32) * valid
        ce = heads.softmax_xent(st["primitive"], jnp.clip(prim, 0, len(heads.PRIMITIVES) - 1))
        out["primitive"] = ((ce * w).sum(), w.sum())
    if "collision" in labels:
        out["collision"] = (heads.sigmoid_xent(st["collision"], labels["collision"]) * valid, valid)

    if mem is not None:
        q_ids, q_mask, has_query = B.recall_query(s)
        target, w = B.retrieval_target(s, mem)
        w = w * has_query * valid
        r = arms_model.retrieval_logits(params, mcfg, q_ids, q_mask, mem["tokens"], mem["mask"], mem["valid"],
                                        mem["time"])
        out["retrieval"] = (heads.softmax_xent(r, target) * w, w)

    if "arm_mode" in labels:
        m = labels["arm_mode"]
        w = ((m >= 0) & (m < len(heads.ARM_MODES))).astype(jnp.float32) * valid
        ce = heads.softmax_xent(aux["mode_logits"], jnp.clip(m, 0, len(heads.ARM_MODES) - 1))
        out["mode"] = ((ce * w).sum(), w.sum())
    zero = jnp.zeros((), jnp.float32)
    return {t: tuple(jnp.asarray(x, jnp.float32) for x in out.get(t, (zero, zero))) for t in TERMS}


def batch_loss(params: Any, mcfg: ModelConfig, tables: B.Tables, weights: Mapping[str, float], key: jax.Array,
               batch: dict, norm: Mapping[str, Any], dropout: float) -> tuple[jax.Array, dict]:
    """Batched loader arrays (leading axis B) -> (total loss [], metrics {term: mean, "total"}).

    `norm`: {"action", "proprio"} NormStats (arrays); one PRNG key per sample is split from `key`.
    """
    n = batch["valid"].shape[0]
    keys = jax.random.split(key, n)
    fn = lambda k, s: sample_terms(params, mcfg, tables, k, B.normalize_sample(s, norm), dropout)  # noqa: E731
    terms = jax.vmap(fn)(keys, batch)
    metrics, total = {}, jnp.zeros((), jnp.float32)
    for t in TERMS:
        loss_sum, w_sum = terms[t]
        mean = loss_sum.sum() / jnp.maximum(w_sum.sum(), 1.0)
        metrics[t] = mean
        total = total + weights[t] * mean
    metrics["total"] = total
    return total, metrics
