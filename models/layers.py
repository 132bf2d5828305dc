"""Layers written with JAX primitives: params are dicts of arrays, functions are pure.

Every layer has `<name>_init(key, ...) -> params` and `<name>(params, x, ...)`.
Functions take one sample (leading axes are tokens/heads, no batch axis); vmap
them for a batch. Params are float32; a layer computes in the dtype of its
input `x` (weights are cast on use), with norms and softmax in float32.

Weight layouts follow the einsum naming of Gemma/SigLIP so published weights
map on without transposes: W width, N query heads, K kv heads, H head dim,
F hidden width.
"""
from __future__ import annotations

from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp

Params = dict[str, Any]
_NEG_INF = -2.3819763e38  # large negative logit for masked keys (as Gemma), finite so rows never NaN


def lecun_normal(key: jax.Array, shape: tuple[int, ...], fan_in: int) -> jax.Array:
    """Normal(0, 1/fan_in) initialiser, truncated-free (what LeCun init means for a linear map)."""
    return jax.random.normal(key, shape, jnp.float32) / jnp.sqrt(float(fan_in))


# ----------------------------------------------------------------------------- dense / norms

def dense_init(key: jax.Array, d_in: int, d_out: int, *, bias: bool = True, zero: bool = False) -> Params:
    """{"w": [d_in, d_out], "b": [d_out]}; `zero` gives an all-zero map (adaRMS, output heads)."""
    w = jnp.zeros((d_in, d_out), jnp.float32) if zero else lecun_normal(key, (d_in, d_out), d_in)
    p = {"w": w}
    if bias:
        p["b"] = jnp.zeros((d_out,), jnp.float32)
    return p


def dense(p: Params, x: jax.Array) -> jax.Array:
    """x [..., d_in] -> [..., d_out]."""
    y = x @ p["w"].astype(x.dtype)
    if "b" in p:
        y = y + p["b"].astype(x.dtype)
    return y


def acc_dtype(dtype) -> jnp.dtype:
    """Accumulation dtype for `dtype`: float32 for bf16/f32 compute, float64 under float64 checks."""
    return jnp.promote_types(dtype, jnp.float32)


def _rms(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    x32 = x.astype(acc_dtype(x.dtype))
    return x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + eps)


def rmsnorm_init(width: int) -> Params:
    """Gemma RMSNorm: output is normed * (1 + scale), scale zero-initialised."""
    return {"scale": jnp.zeros((width,), jnp.float32)}


def rmsnorm(p: Params, x: jax.Array) -> jax.Array:
    """x [..., W] -> [..., W] (statistics in float32, result in x.dtype)."""
    return (_rms(x) * (1.0 + p["scale"])).astype(x.dtype)


def adarms_init(width: int, cond_dim: int) -> Params:
    """Adaptive RMSNorm: a zero-initialised Dense(cond -> 3*width) giving scale, shift, gate."""
    return {"mod": dense_init(None, cond_dim, 3 * width, zero=True)}


def adarms(p: Params, x: jax.Array, cond: jax.Array) -> tuple[jax.Array, jax.Array]:
    """x [T, W], cond [C] -> (normed [T, W], gate [W]).

    normed = rms(x) * (1 + scale) + shift; the caller adds `y * gate` to the
    residual. With the zero init, scale = shift = gate = 0 at the start.
    """
    mod = dense(p["mod"], cond.astype(x.dtype)).astype(acc_dtype(x.dtype))
    scale, shift, gate = jnp.split(mod, 3, axis=-1)
    return (_rms(x) * (1.0 + scale) + shift).astype(x.dtype), gate.astype(x.dtype)


def layernorm_init(width: int) -> Params:
    return {"scale": jnp.ones((width,), jnp.float32), "bias": jnp.zeros((width,), jnp.float32)}


def layernorm(p: Params, x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """x [..., W] -> [..., W] (float32 statistics)."""
    x32 = x.astype(acc_dtype(x.dtype))
    mu = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mu), axis=-1, keepdims=True)
    return ((x32 - mu) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]).astype(x.dtype)


# ----------------------------------------------------------------------------- position encodings

def rope(x: jax.Array, positions: jax.Array, max_wavelength: float = 10_000.0) -> jax.Array:
    """Rotary embedding of x [T, N, H] at integer positions [T] (halves rotated, as Gemma)."""
    h = x.shape[-1]
    acc = acc_dtype(x.dtype)
    timescale = max_wavelength ** (2.0 * jnp.arange(h // 2, dtype=acc) / h)
    radians = positions.astype(acc)[:, None, None] / timescale  # [T, 1, H/2]
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x.astype(acc), 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


def sincos_embedding(t: jax.Array, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> jax.Array:
    """Scalar t -> [dim] sine-cosine features with log-spaced periods (flow time, as pi0)."""
    t = jnp.asarray(t)
    acc = acc_dtype(t.dtype)
    frac = jnp.linspace(0.0, 1.0, dim // 2, dtype=acc)
    period = min_period * (max_period / min_period) ** frac
    arg = t.astype(acc) * (2.0 * jnp.pi / period)
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


# ----------------------------------------------------------------------------- attention

def attend(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array) -> jax.Array:
    """Grouped softmax attention.

    q [Tq, N, H] (already scaled), k/v [Tk, K, H] with N a multiple of K,
    mask [Tq, Tk] bool (True = may attend) -> [Tq, N, H]. Logits and softmax
    run in float32; a fully masked row returns zeros (never NaN).
    """
    tq, n, h = q.shape
    kh = k.shape[1]
    qg = q.reshape(tq, kh, n // kh, h)
    logits = jnp.einsum("tkgh,skh->kgts", qg, k, preferred_element_type=acc_dtype(q.dtype))
    logits = jnp.where(mask[None, None], logits, _NEG_INF)
    # Zeroing masked probabilities makes a fully masked row (a padding query) output exactly 0,
    # so padding rows never depend on tokens they may not see.
    probs = jnp.where(mask[None, None], jax.nn.softmax(logits, axis=-1), 0.0).astype(v.dtype)
    out = jnp.einsum("kgts,skh->tkgh", probs, v)
    return out.reshape(tq, n, h)


def mqa_init(key: jax.Array, width: int, num_heads: int, num_kv_heads: int, head_dim: int) -> Params:
    """Gemma attention weights: q [N, W, H], kv [2, K, W, H], out [N, H, W] (no biases)."""
    kq, kkv, ko = jax.random.split(key, 3)
    return {
        "q": lecun_normal(kq, (num_heads, width, head_dim), width),
        "kv": lecun_normal(kkv, (2, num_kv_heads, width, head_dim), width),
        "out": lecun_normal(ko, (num_heads, head_dim, width), num_heads * head_dim),
    }


def mqa_project(p: Params, x: jax.Array, positions: jax.Array, max_wavelength: float
                ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """x [T, W] -> (q [T, N, H] rotated and scaled by H^-1/2, k [T, K, H] rotated, v [T, K, H])."""
    dt = x.dtype
    q = jnp.einsum("tw,nwh->tnh", x, p["q"].astype(dt))
    k, v = jnp.einsum("tw,ckwh->ctkh", x, p["kv"].astype(dt))
    q = rope(q, positions, max_wavelength) * jnp.asarray(q.shape[-1] ** -0.5, dt)
    return q, rope(k, positions, max_wavelength), v


def mqa_output(p: Params, enc: jax.Array) -> jax.Array:
    """enc [T, N, H] -> [T, W]."""
    return jnp.einsum("tnh,nhw->tw", enc, p["out"].astype(enc.dtype))


def mqa(p: Params, x: jax.Array, positions: jax.Array, mask: jax.Array,
        kv_cache: Optional[tuple[jax.Array, jax.Array]] = None, max_wavelength: float = 10_000.0
        ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """Single-stream multi-query self-attention with an optional KV cache.

    x [T, W], positions [T], mask [T, S + T] where S is the cached length (0
    without a cache), kv_cache (k [S, K, H], v [S, K, H]) of earlier tokens.
    Returns (out [T, W], (k, v) [S + T, K, H]) so the result can be cached.
    """
    q, k, v = mqa_project(p, x, positions, max_wavelength)
    if kv_cache is not None:
        k = jnp.concatenate([kv_cache[0].astype(k.dtype), k], axis=0)
        v = jnp.concatenate([kv_cache[1].astype(v.dtype), v], axis=0)
    return mqa_output(p, attend(q, k, v, mask)), (k, v)


def mha_init(key: jax.Array, width: int, num_heads: int) -> Params:
    """ViT attention with biases: query/key/value {w [W, N, H], b [N, H]}, out {w [N, H, W], b [W]}."""
    h = width // num_heads
    ks = jax.random.split(key, 4)
    p = {name: {"w": lecun_normal(kk, (width, num_heads, h), width), "b": jnp.zeros((num_heads, h))}
         for name, kk in zip(("query", "key", "value"), ks[:3])}
    p["out"] = {"w": lecun_normal(ks[3], (num_heads, h, width), width), "b": jnp.zeros((width,))}
    return p


def mha(p: Params, x: jax.Array, mask: Optional[jax.Array] = None) -> jax.Array:
    """Bidirectional multi-head attention x [T, W] -> [T, W] (mask [T, T] bool, default all True)."""
    dt = x.dtype

    def proj(name):
        return jnp.einsum("tw,wnh->tnh", x, p[name]["w"].astype(dt)) + p[name]["b"].astype(dt)
    q, k, v = proj("query"), proj("key"), proj("value")
    q = q * jnp.asarray(q.shape[-1] ** -0.5, dt)
    if mask is None:
        mask = jnp.ones((x.shape[0], x.shape[0]), bool)
    # Full multi-head attention is grouped attention with one query head per kv head.
    enc = attend(q, k, v, mask)
    return jnp.einsum("tnh,nhw->tw", enc, p["out"]["w"].astype(dt)) + p["out"]["b"].astype(dt)


# ----------------------------------------------------------------------------- MLPs

def geglu_init(key: jax.Array, width: int, hidden: int) -> Params:
    """Gemma gated MLP: gating [2, W, F] (gate, up), linear [F, W]."""
    kg, kl = jax.random.split(key)
    return {"gating": lecun_normal(kg, (2, width, hidden), width), "linear": lecun_normal(kl, (hidden, width), hidden)}


def geglu(p: Params, x: jax.Array) -> jax.Array:
    """x [..., W] -> gelu_tanh(x G0) * (x G1) L, [..., W]."""
    g = p["gating"].astype(x.dtype)
    return (jax.nn.gelu(x @ g[0], approximate=True) * (x @ g[1])) @ p["linear"].astype(x.dtype)


def mlp_init(key: jax.Array, width: int, hidden: int) -> Params:
    """ViT MLP: fc1 [W, F] + bias, gelu_tanh, fc2 [F, W] + bias."""
    k1, k2 = jax.random.split(key)
    return {"fc1": dense_init(k1, width, hidden), "fc2": dense_init(k2, hidden, width)}


def mlp(p: Params, x: jax.Array) -> jax.Array:
    return dense(p["fc2"], jax.nn.gelu(dense(p["fc1"], x), approximate=True))


# ----------------------------------------------------------------------------- stacking

def stacked_init(init_fn: Callable[[jax.Array], Params], key: jax.Array, depth: int) -> Params:
    """Params of `depth` layers stacked on a new leading axis (init_fn: key -> one layer's params)."""
    return jax.vmap(init_fn)(jax.random.split(key, depth))


def scan_layers(layer_fn: Callable[[Any, Params, Any], tuple[Any, Any]], stacked: Params, carry: Any,
                per_layer: Any = None, *, remat: bool = False) -> tuple[Any, Any]:
    """Run `layer_fn(carry, layer_params, per_layer_input) -> (carry, output)` over stacked layers.

    lax.scan keeps one compiled layer whatever the depth; `remat` recomputes a
    layer's activations in the backward pass instead of storing them.
    """
    fn = jax.checkpoint(layer_fn) if remat else layer_fn

    def body(c, xs):
        lp, extra = xs
        return fn(c, lp, extra)
    return jax.lax.scan(body, carry, (stacked, per_layer))
