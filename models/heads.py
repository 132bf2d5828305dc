"""Context-module heads: trigger gate, embodied-state head, memory retrieval scorer, per-arm mode head.

All are small (width cfg.head_width) and read visual tokens (the vision
tower's output, [Tv, width]) and/or token embeddings ([L, width], from the
shared embedding table) directly, so a policy can run them every tick without
the backbone. The only head that reads the backbone is `mode_logits`, off the
prefix outputs the sampler computes anyway.

Single-sample functions; vmap them for a batch.
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from models import layers as L
from models.config import ModelConfig

PRIMITIVES = ("idle", "reach", "grasp", "lift", "transport", "place", "release", "retreat")
ARM_MODES = ("continue", "begin", "withhold")
NUM_ARMS = 2
_MASKED_LOGIT = -1e9


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """x [..., T, D], mask [..., T] -> [..., D] (zeros where nothing is valid)."""
    m = mask.astype(x.dtype)[..., None]
    return (x * m).sum(-2) / jnp.maximum(m.sum(-2), 1.0)


# ----------------------------------------------------------------------------- building blocks

def _xattn_init(key: jax.Array, d_tokens: int, width: int) -> L.Params:
    """Queries [Q, width] attend over tokens [T, d_tokens]; then a residual MLP."""
    ks = jax.random.split(key, 5)
    return {"kv_norm": L.layernorm_init(d_tokens), "q_norm": L.layernorm_init(width),
            "q": L.dense_init(ks[0], width, width), "k": L.dense_init(ks[1], d_tokens, width),
            "v": L.dense_init(ks[2], d_tokens, width), "out": L.dense_init(ks[3], width, width),
            "mlp_norm": L.layernorm_init(width), "mlp": L.mlp_init(ks[4], width, 2 * width)}


def _xattn(p: L.Params, heads: int, queries: jax.Array, tokens: jax.Array, mask: jax.Array) -> jax.Array:
    """queries [Q, width], tokens [T, d], mask [T] -> [Q, width]."""
    width = queries.shape[-1]
    hd = width // heads
    kv_in = L.layernorm(p["kv_norm"], tokens)
    q = L.dense(p["q"], L.layernorm(p["q_norm"], queries)).reshape(-1, heads, hd) * hd ** -0.5
    k = L.dense(p["k"], kv_in).reshape(-1, heads, hd)
    v = L.dense(p["v"], kv_in).reshape(-1, heads, hd)
    attn_mask = jnp.broadcast_to(mask[None, :], (queries.shape[0], tokens.shape[0]))
    h = queries + L.dense(p["out"], L.attend(q, k, v, attn_mask).reshape(-1, width))
    return h + L.mlp(p["mlp"], L.layernorm(p["mlp_norm"], h))


def _text_init(key: jax.Array, d_in: int, width: int) -> L.Params:
    """Masked-mean pooled token embeddings -> LayerNorm -> MLP -> [width]."""
    k1, k2 = jax.random.split(key)
    return {"norm": L.layernorm_init(d_in), "fc1": L.dense_init(k1, d_in, width), "fc2": L.dense_init(k2, width, width)}


def _text(p: L.Params, embeds: jax.Array, mask: jax.Array) -> jax.Array:
    """embeds [..., L, d], mask [..., L] -> [..., width]."""
    x = L.layernorm(p["norm"], masked_mean(embeds, mask))
    return L.dense(p["fc2"], jax.nn.gelu(L.dense(p["fc1"], x), approximate=True))


# ----------------------------------------------------------------------------- trigger gate

def gate_init(key: jax.Array, cfg: ModelConfig) -> L.Params:
    k1, k2, k3 = jax.random.split(key, 3)
    hw = cfg.head_width
    return {"text": _text_init(k1, cfg.width, hw), "xattn": _xattn_init(k2, cfg.width, hw),
            "norm": L.layernorm_init(hw), "logit": L.dense_init(k3, hw, 1)}


def gate_logits(p: L.Params, cfg: ModelConfig, vis_tokens: jax.Array, vis_mask: jax.Array,
                guard_embeds: jax.Array, guard_mask: jax.Array) -> jax.Array:
    """One binary "this guard's condition holds now" logit per guard.

    vis_tokens [Tv, width], vis_mask [Tv]; guard_embeds [G, Lg, width] with
    guard_mask [G, Lg] (a guard with no valid token still gets a logit; the
    caller masks inactive guards). Returns [G] float32.
    """
    query = _text(p["text"], guard_embeds, guard_mask)  # [G, hw]
    h = _xattn(p["xattn"], cfg.head_heads, query, vis_tokens, vis_mask)
    return L.dense(p["logit"], L.layernorm(p["norm"], h))[:, 0].astype(jnp.float32)


# ----------------------------------------------------------------------------- embodied-state head

def state_init(key: jax.Array, cfg: ModelConfig) -> L.Params:
    ks = jax.random.split(key, 5)
    hw = cfg.head_width
    return {"queries": jax.random.normal(ks[0], (NUM_ARMS + 1, hw)) * 0.02,  # left arm, right arm, collision
            "proprio": L.dense_init(ks[1], cfg.action_dim, hw),
            "xattn": _xattn_init(ks[2], cfg.width, hw), "norm": L.layernorm_init(hw),
            "primitive": L.dense_init(ks[3], hw, len(PRIMITIVES)), "collision": L.dense_init(ks[4], hw, 1)}


def state_logits(p: L.Params, cfg: ModelConfig, vis_tokens: jax.Array, vis_mask: jax.Array,
                 proprio: jax.Array) -> dict[str, jax.Array]:
    """Per-arm action primitive and a collision flag from the scene and the arms' state.

    vis_tokens [Tv, width], vis_mask [Tv], proprio [action_dim] (ALOHA order).
    Returns {"primitive": [2, 8] logits over PRIMITIVES (left, right),
    "collision": [] logit of "the arms are on a colliding path"}, float32.
    """
    dt = vis_tokens.dtype
    q = p["queries"].astype(dt) + L.dense(p["proprio"], proprio.astype(dt))[None]
    h = L.layernorm(p["norm"], _xattn(p["xattn"], cfg.head_heads, q, vis_tokens, vis_mask))
    return {"primitive": L.dense(p["primitive"], h[:NUM_ARMS]).astype(jnp.float32),
            "collision": L.dense(p["collision"], h[NUM_ARMS])[0].astype(jnp.float32)}


# ----------------------------------------------------------------------------- memory retrieval scorer

def retrieval_init(key: jax.Array, cfg: ModelConfig) -> L.Params:
    k1, k2, k3 = jax.random.split(key, 3)
    hw = cfg.head_width
    return {"query": _text_init(k1, cfg.width, hw), "entry": _text_init(k2, cfg.width, hw),
            "time": L.dense_init(k3, hw, hw), "log_temp": jnp.zeros(())}


def retrieval_logits(p: L.Params, cfg: ModelConfig, query_embeds: jax.Array, query_mask: jax.Array,
                     entry_embeds: jax.Array, entry_mask: jax.Array, entry_valid: jax.Array,
                     entry_time: Optional[jax.Array] = None) -> jax.Array:
    """Score K memory entries against a recall query.

    query_embeds [Lq, width], query_mask [Lq]; entry_embeds [K, Le, width],
    entry_mask [K, Le], entry_valid [K] bool; entry_time [K] (optional, e.g.
    seconds or ordinal, added through sine-cosine features so recency can be
    scored). Returns [K] float32 logits, invalid entries at -1e9.
    """
    hw = cfg.head_width
    q = _text(p["query"], query_embeds, query_mask)  # [hw]
    e = _text(p["entry"], entry_embeds, entry_mask)  # [K, hw]
    if entry_time is not None:
        feats = jax.vmap(lambda t: L.sincos_embedding(t, hw, 1.0, 1000.0))(entry_time).astype(e.dtype)
        e = e + L.dense(p["time"], feats)
    logits = (e @ q).astype(jnp.float32) * jnp.exp(p["log_temp"]) / jnp.sqrt(float(hw))
    return jnp.where(entry_valid, logits, _MASKED_LOGIT)


# ----------------------------------------------------------------------------- per-arm mode head

def mode_init(key: jax.Array, cfg: ModelConfig) -> L.Params:
    k1, k2 = jax.random.split(key)
    return {"norm": L.layernorm_init(cfg.width), "fc1": L.dense_init(k1, cfg.width, cfg.head_width),
            "fc2": L.dense_init(k2, cfg.head_width, NUM_ARMS * len(ARM_MODES))}


def mode_logits(p: L.Params, prefix_out: jax.Array, prefix_mask: jax.Array) -> jax.Array:
    """Per arm: continue / begin / withhold, from the backbone's prefix outputs.

    prefix_out [Tp, width], prefix_mask [Tp] -> [2, 3] float32 logits over ARM_MODES.
    """
    x = L.layernorm(p["norm"], masked_mean(prefix_out, prefix_mask))
    y = L.dense(p["fc2"], jax.nn.gelu(L.dense(p["fc1"], x), approximate=True))
    return y.reshape(NUM_ARMS, len(ARM_MODES)).astype(jnp.float32)


def softmax_xent(logits: jax.Array, label: jax.Array) -> jax.Array:
    """Cross-entropy of integer `label` under `logits` [..., C] -> [...]."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    return -jnp.take_along_axis(logp, label[..., None].astype(jnp.int32), axis=-1)[..., 0]


def sigmoid_xent(logit: jax.Array, label: jax.Array) -> jax.Array:
    """Binary cross-entropy of a logit against a {0,1} label (elementwise, numerically stable)."""
    x = logit.astype(jnp.float32)
    return jnp.maximum(x, 0) - x * label.astype(jnp.float32) + jnp.log1p(jnp.exp(-jnp.abs(x)))
