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
from models import tokenizer as tok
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


# ----------------------------------------------------------------------------- words

# Bytes that end a word (the tokenizer is byte-level; special tokens end words too).
WORD_SEPARATORS = " ,.:;!?"
WORD_WINDOW = 9      # bytes a word feature sees: most object names whole ("tennis" is 6, "cucumber" 8)
MATCH_TEMPERATURE = 0.1   # of the soft maximum over (word byte, visual token) cosines
MATCH_GATES = ("match", "match_max")   # the gate_text values that read a guard word by word
_MASKED_PAIR = -1e4       # a masked pair's cosine / temperature: no weight in the soft maximum
_SEP_IDS = tuple(tok.BYTE_OFFSET + ord(c) for c in WORD_SEPARATORS)


def word_segments(ids: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Token ids [..., L] (mask [..., L]) -> (segment id i32[..., L], in_word bool[..., L]).

    Consecutive word bytes share a segment; a separator or special token is a segment of its own
    and not in a word; padding is not in a word."""
    sep = (ids < tok.BYTE_OFFSET) | jnp.isin(ids, jnp.asarray(_SEP_IDS, ids.dtype)) | ~mask
    seg = jnp.cumsum(sep.astype(jnp.int32), axis=-1) * 2 + sep.astype(jnp.int32)
    return seg, ~sep


def _within_word(x: jax.Array, seg: jax.Array, k: int) -> jax.Array:
    """x [L, d], seg [L] -> [L, k * d]: each position's k-neighbourhood, zero outside its own word."""
    n = x.shape[0]
    xp = jnp.pad(x, ((k // 2, k // 2), (0, 0)))
    sp = jnp.pad(seg, (k // 2, k // 2), constant_values=-1)
    return jnp.concatenate([xp[o:o + n] * (sp[o:o + n] == seg)[:, None].astype(x.dtype) for o in range(k)], -1)


def _words_init(key: jax.Array, d_in: int, width: int) -> L.Params:
    k1, k2, k3 = jax.random.split(key, 3)
    return {"norm": L.layernorm_init(d_in), "conv1": L.dense_init(k1, WORD_WINDOW * d_in, width),
            "conv2": L.dense_init(k2, 3 * width, width), "out": L.dense_init(k3, width, width)}


def word_features(p: L.Params, embeds: jax.Array, seg: jax.Array, in_word: jax.Array) -> jax.Array:
    """A feature per byte from its own word alone (two convolutions that never cross a word's edge):
    embeds [L, d], seg / in_word [L] (`word_segments`) -> [L, width], zero outside words. So a word
    reads the same whatever the words around it, which is what lets a guard's object name be
    recognised in a paraphrase never trained on."""
    w = in_word[:, None].astype(embeds.dtype)
    x = L.layernorm(p["norm"], embeds) * w
    h = jax.nn.gelu(L.dense(p["conv1"], _within_word(x, seg, WORD_WINDOW)), approximate=True) * w
    h = jax.nn.gelu(L.dense(p["conv2"], _within_word(h, seg, 3)), approximate=True) * w
    return L.dense(p["out"], h) * w


def _unit(x: jax.Array) -> jax.Array:
    x = x.astype(jnp.float32)
    return x * jax.lax.rsqrt((x * x).sum(-1, keepdims=True) + 1e-6)


# ----------------------------------------------------------------------------- trigger gate

def gate_init(key: jax.Array, cfg: ModelConfig) -> L.Params:
    k1, k2, k3 = jax.random.split(key, 3)
    hw = cfg.head_width
    if cfg.gate_text in MATCH_GATES:
        # a cosine in [-1, 1] scaled by 10 and shifted by -5: the gate starts mostly off
        return {"words": _words_init(k1, cfg.width, hw), "vis_norm": L.layernorm_init(cfg.width),
                "vis": L.dense_init(k2, cfg.width, hw), "log_scale": jnp.full((), jnp.log(10.0)),
                "bias": jnp.full((), -5.0)}
    return {"text": _text_init(k1, cfg.width, hw), "xattn": _xattn_init(k2, cfg.width, hw),
            "norm": L.layernorm_init(hw), "logit": L.dense_init(k3, hw, 1)}


def gate_logits(p: L.Params, cfg: ModelConfig, vis_tokens: jax.Array, vis_mask: jax.Array,
                guard_embeds: jax.Array, guard_mask: jax.Array, guard_ids: Optional[jax.Array] = None
                ) -> jax.Array:
    """One binary "this guard's condition holds now" logit per guard.

    vis_tokens [Tv, width], vis_mask [Tv]; guard_embeds [G, Lg, width] with
    guard_mask [G, Lg] (a guard with no valid token still gets a logit; the
    caller masks inactive guards); guard_ids [G, Lg] the guards' token ids
    (needed by `cfg.gate_text` "match"). Returns [G] float32.

    gate_text "mean": the guard text's mean token embedding, through an MLP, is the query that
    attends over the visual tokens. "match": every word of the guard (`word_features`) is compared
    with every visual token (cosine); the logit is their soft maximum (log-sum-exp at
    MATCH_TEMPERATURE), scaled and shifted. "match_max": the same with the hard maximum's value in the
    forward pass and the soft maximum's gradient (straight through), so the logit does not grow with
    the number of (byte, token) pairs, i.e. with the guard's length and the visual tokens' count.
    """
    if cfg.gate_text in MATCH_GATES:
        if guard_ids is None:
            raise ValueError(f"guard_ids: model.gate_text {cfg.gate_text!r} reads the guards' words, got None")
        seg, in_word = word_segments(guard_ids, guard_mask)
        words = _unit(jax.vmap(lambda e, s, w: word_features(p["words"], e, s, w))(guard_embeds, seg, in_word))
        vis = _unit(L.dense(p["vis"], L.layernorm(p["vis_norm"], vis_tokens)))
        sim = jnp.einsum("glh,vh->glv", words, vis)
        ok = in_word[:, :, None] & vis_mask[None, None, :]
        # a soft maximum: every (word byte, visual token) pair gets gradient, so a class whose name is
        # not its best match yet can still learn it (a hard max trains only the current best pair).
        # Padding and separators drop out (exp(-1e4) is 0), but the count of valid pairs does not: N
        # pairs at one cosine c give c + T ln N, so a long guard before many visual tokens reads higher.
        s = jnp.where(ok, sim / MATCH_TEMPERATURE, _MASKED_PAIR).reshape(sim.shape[0], -1)
        best = MATCH_TEMPERATURE * jax.nn.logsumexp(s, axis=-1)
        if cfg.gate_text == "match_max":
            # the hard maximum's value with the soft maximum's gradient: the count cannot raise it
            best = best + jax.lax.stop_gradient(MATCH_TEMPERATURE * jnp.max(s, axis=-1) - best)
        return best * jnp.exp(p["log_scale"]) + p["bias"]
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
