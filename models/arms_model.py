"""The ARMS network: vision tower + two-stream backbone + flow-matching action expert + context heads.

Params (nested dict, fp32): SUBTREES below.
    vit         vision tower (models.vit), output width = cfg.width
    llm         {"vlm", "expert"} streams of the backbone (models.gemma)
    embed       {"table": [vocab_size, width]} token embedding, shared by the prefix and the heads
    action_in   Dense action_pad_dim -> expert_width
    action_out  Dense expert_width -> action_pad_dim
    time_mlp    {"fc1", "fc2"} Dense expert_width -> expert_width (flow time -> adaRMS conditioning)
    gate, state_head, retrieval, mode_head   models.heads

All functions take one sample (no batch axis); vmap them for a batch. The
prefix is whatever the caller concatenates (images, language, context
segments) as embeddings [Tp, width] with a validity mask [Tp]; it is
bidirectional. The suffix is the action chunk, which sees the prefix and
itself; the prefix never sees the suffix.

Typical use:
    x, m = embed_prefix(params, cfg, images, cam_mask, tokens, token_mask)
    loss, aux = flow_loss(params, cfg, key, x, m, actions)        # training
    out = sample_actions(params, cfg, key, x, m)                  # acting
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from models import flow, gemma, heads, vit
from models import layers as L
from models.config import ModelConfig

SUBTREES = ("vit", "llm", "embed", "action_in", "action_out", "time_mlp",
            "gate", "state_head", "retrieval", "mode_head")


def init(key: jax.Array, cfg: ModelConfig) -> L.Params:
    """All parameters for `cfg` (float32). Jit it (`jax.jit(init, static_argnums=1)`): eagerly it
    dispatches hundreds of small ops."""
    ks = dict(zip(SUBTREES, jax.random.split(key, len(SUBTREES))))
    we = cfg.expert_width
    k1, k2 = jax.random.split(ks["time_mlp"])
    return {
        "vit": vit.init(ks["vit"], cfg),
        "llm": gemma.init(ks["llm"], cfg),
        # Gemma's table init (std 0.01); embeddings are scaled by sqrt(width) on lookup.
        "embed": {"table": jax.random.normal(ks["embed"], (cfg.vocab_size, cfg.width)) * 0.01},
        "action_in": L.dense_init(ks["action_in"], cfg.action_pad_dim, we),
        "action_out": L.dense_init(ks["action_out"], we, cfg.action_pad_dim),
        "time_mlp": {"fc1": L.dense_init(k1, we, we), "fc2": L.dense_init(k2, we, we)},
        "gate": heads.gate_init(ks["gate"], cfg),
        "state_head": heads.state_init(ks["state_head"], cfg),
        "retrieval": heads.retrieval_init(ks["retrieval"], cfg),
        "mode_head": heads.mode_init(ks["mode_head"], cfg),
    }


# ----------------------------------------------------------------------------- prefix

def embed_tokens(params: L.Params, cfg: ModelConfig, tokens: jax.Array) -> jax.Array:
    """Token ids [..., L] int32 -> embeddings [..., L, width] (compute dtype, scaled by sqrt(width))."""
    table = params["embed"]["table"]
    return (table[tokens] * jnp.sqrt(float(cfg.width))).astype(cfg.compute_dtype)


def encode_images(params: L.Params, cfg: ModelConfig, images: jax.Array, cam_mask: jax.Array
                  ) -> tuple[jax.Array, jax.Array]:
    """Cameras [Ncam, S, S, 3] (uint8, or float in [-1, 1]), cam_mask [Ncam] bool
    -> (visual tokens [Ncam * P, width], mask [Ncam * P])."""
    if images.shape[0] != cfg.num_cameras:
        raise ValueError(f"images: expected {cfg.num_cameras} cameras (model.num_cameras), got {images.shape[0]}")
    return vit.apply(params["vit"], cfg, images, cam_mask)


def embed_prefix(params: L.Params, cfg: ModelConfig, images: jax.Array, cam_mask: jax.Array,
                 tokens: jax.Array, token_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Images then language: -> (prefix embeddings [Ncam*P + L, width], mask [Ncam*P + L]).

    Further context segments (embeddings + masks) may be concatenated after this.
    """
    vis, vmask = encode_images(params, cfg, images, cam_mask)
    return (jnp.concatenate([vis, embed_tokens(params, cfg, tokens)], axis=0),
            jnp.concatenate([vmask, token_mask.astype(bool)], axis=0))


def prefix_forward(params: L.Params, cfg: ModelConfig, prefix_x: jax.Array, prefix_mask: jax.Array
                   ) -> tuple[jax.Array, gemma.KVCache]:
    """Run the vision-language stream alone: -> (prefix outputs [Tp, width], KV cache [depth, Tp, K, H])."""
    ar = jnp.zeros(prefix_mask.shape, bool)
    outs, kv = gemma.apply(params["llm"], cfg, [prefix_x.astype(cfg.compute_dtype), None],
                           gemma.positions_of(prefix_mask), gemma.block_causal_mask(ar, prefix_mask))
    return outs[0], kv


# ----------------------------------------------------------------------------- suffix (actions)

def _suffix_ar(cfg: ModelConfig) -> jax.Array:
    return jnp.arange(cfg.action_horizon) == 0  # one new block: the prefix cannot see the actions


def embed_suffix(params: L.Params, cfg: ModelConfig, x_t: jax.Array, t: jax.Array
                 ) -> tuple[jax.Array, jax.Array]:
    """Noisy chunk x_t [H, action_pad_dim] at flow time t -> (action tokens [H, expert_width],
    adaRMS conditioning [expert_width])."""
    dt = cfg.compute_dtype
    tokens = L.dense(params["action_in"], x_t.astype(dt))
    temb = L.sincos_embedding(t, cfg.expert_width).astype(dt)
    cond = jax.nn.swish(L.dense(params["time_mlp"]["fc2"], jax.nn.swish(L.dense(params["time_mlp"]["fc1"], temb))))
    return tokens, cond


def velocity(params: L.Params, cfg: ModelConfig, x_t: jax.Array, t: jax.Array, kv_cache: gemma.KVCache,
             prefix_mask: jax.Array) -> jax.Array:
    """Predicted dx/dt [H, action_pad_dim] (float32), decoding the suffix against a prefix KV cache."""
    tokens, cond = embed_suffix(params, cfg, x_t, t)
    smask = jnp.ones((cfg.action_horizon,), bool)
    pos = gemma.positions_of(smask, offset=prefix_mask.astype(jnp.int32).sum())
    outs, _ = gemma.apply(params["llm"], cfg, [None, tokens], pos,
                          gemma.suffix_mask(prefix_mask, smask, _suffix_ar(cfg)),
                          kv_cache=kv_cache, adarms_cond=cond, return_kv=False)
    return L.dense(params["action_out"], outs[1]).astype(cfg.acc_dtype)


def joint_forward(params: L.Params, cfg: ModelConfig, prefix_x: jax.Array, prefix_mask: jax.Array,
                  x_t: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Prefix and suffix in one pass (training): -> (prefix outputs [Tp, width], velocity [H, pad])."""
    tokens, cond = embed_suffix(params, cfg, x_t, t)
    smask = jnp.ones((cfg.action_horizon,), bool)
    mask = jnp.concatenate([prefix_mask.astype(bool), smask])
    ar = jnp.concatenate([jnp.zeros(prefix_mask.shape, bool), _suffix_ar(cfg)])
    outs, _ = gemma.apply(params["llm"], cfg, [prefix_x.astype(cfg.compute_dtype), tokens],
                          gemma.positions_of(mask), gemma.block_causal_mask(ar, mask),
                          adarms_cond=cond, return_kv=False)
    return outs[0], L.dense(params["action_out"], outs[1]).astype(cfg.acc_dtype)


def flow_loss(params: L.Params, cfg: ModelConfig, key: jax.Array, prefix_x: jax.Array, prefix_mask: jax.Array,
              actions: jax.Array, action_valid: Optional[jax.Array] = None) -> tuple[jax.Array, dict]:
    """Flow-matching loss for one sample.

    actions [H, action_dim] (normalised), action_valid None / [H] / [H, action_dim].
    Returns (scalar MSE between predicted and target velocity over real action
    dims, aux {"t": flow time, "prefix_out": [Tp, width], "mode_logits": [2, 3]}).
    """
    if actions.shape != (cfg.action_horizon, cfg.action_dim):
        raise ValueError(f"actions: expected [{cfg.action_horizon}, {cfg.action_dim}] "
                         f"(model.action_horizon, model.action_dim), got {tuple(actions.shape)}")
    k_noise, k_t = jax.random.split(key)
    a = flow.pad_actions(actions.astype(cfg.acc_dtype), cfg.action_pad_dim)
    noise = jax.random.normal(k_noise, a.shape, cfg.acc_dtype)
    t = flow.sample_time(k_t, dtype=cfg.acc_dtype)
    x_t, u = flow.interpolate(a, noise, t)
    prefix_out, v = joint_forward(params, cfg, prefix_x, prefix_mask, x_t, t)
    w = flow.loss_weight(cfg.action_horizon, cfg.action_dim, cfg.action_pad_dim, action_valid)
    aux = {"t": t, "prefix_out": prefix_out, "mode_logits": heads.mode_logits(params["mode_head"], prefix_out,
                                                                             prefix_mask)}
    return flow.masked_mse(v, u, w), aux


def sample_actions(params: L.Params, cfg: ModelConfig, key: jax.Array, prefix_x: jax.Array,
                   prefix_mask: jax.Array, num_steps: Optional[int] = None) -> dict[str, jax.Array]:
    """Fill the prefix KV cache once, then `num_steps` (default cfg.flow_steps) Euler steps.

    Returns {"actions": [H, action_dim] float32 (float64 in float64 mode), "mode_logits": [2, 3] per-arm
    continue/begin/withhold logits}.
    """
    prefix_out, kv = prefix_forward(params, cfg, prefix_x, prefix_mask)
    noise = jax.random.normal(key, (cfg.action_horizon, cfg.action_pad_dim), cfg.acc_dtype)
    x0 = flow.euler_sample(lambda x, t: velocity(params, cfg, x, t, kv, prefix_mask), noise,
                           num_steps or cfg.flow_steps)
    return {"actions": x0[:, :cfg.action_dim],
            "mode_logits": heads.mode_logits(params["mode_head"], prefix_out, prefix_mask)}


def decide(params: L.Params, cfg: ModelConfig, key: jax.Array, images: jax.Array, cam_mask: jax.Array,
           tokens: jax.Array, token_mask: jax.Array, num_steps: Optional[int] = None) -> dict[str, jax.Array]:
    """One decision from raw inputs: embed_prefix + sample_actions."""
    x, m = embed_prefix(params, cfg, images, cam_mask, tokens, token_mask)
    return sample_actions(params, cfg, key, x, m, num_steps)


# ----------------------------------------------------------------------------- heads (no backbone)

def gate_logits(params: L.Params, cfg: ModelConfig, vis_tokens: jax.Array, vis_mask: jax.Array,
                guard_tokens: jax.Array, guard_mask: jax.Array) -> jax.Array:
    """Visual tokens [Tv, width] + guard texts [G, Lg] int32 (mask [G, Lg]) -> [G] trigger logits."""
    return heads.gate_logits(params["gate"], cfg, vis_tokens, vis_mask,
                             embed_tokens(params, cfg, guard_tokens), guard_mask, guard_tokens)


def state_logits(params: L.Params, cfg: ModelConfig, vis_tokens: jax.Array, vis_mask: jax.Array,
                 proprio: jax.Array) -> dict[str, jax.Array]:
    """Visual tokens + proprio [action_dim] -> {"primitive": [2, 8], "collision": []} logits."""
    return heads.state_logits(params["state_head"], cfg, vis_tokens, vis_mask, proprio)


def retrieval_logits(params: L.Params, cfg: ModelConfig, query_tokens: jax.Array, query_mask: jax.Array,
                     entry_tokens: jax.Array, entry_mask: jax.Array, entry_valid: jax.Array,
                     entry_time: Optional[jax.Array] = None) -> jax.Array:
    """Recall query [Lq] int32 vs K memory entries [K, Le] int32 -> [K] logits (invalid at -1e9)."""
    return heads.retrieval_logits(params["retrieval"], cfg, embed_tokens(params, cfg, query_tokens), query_mask,
                                  embed_tokens(params, cfg, entry_tokens), entry_mask, entry_valid, entry_time)


def mode_logits(params: L.Params, prefix_out: jax.Array, prefix_mask: jax.Array) -> jax.Array:
    """Prefix outputs [Tp, width] -> per-arm continue/begin/withhold logits [2, 3]."""
    return heads.mode_logits(params["mode_head"], prefix_out, prefix_mask)
