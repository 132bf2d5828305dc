"""SigLIP-style vision tower: patch embedding, learned positions, pre-norm blocks, head to backbone width.

Params:
    patch       {"w": [p, p, 3, Wv], "b": [Wv]}   a stride-p convolution, applied as a matmul on patches
    pos         [P, Wv]                            learned position embedding, P = (image_size / p)^2
    layers      stacked [vit_depth, ...]: ln1, attn (layers.mha), ln2, mlp (layers.mlp)
    final_norm  LayerNorm
    head        Dense Wv -> width (the backbone's stream-0 width)
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from models import layers as L
from models.config import ModelConfig


def init(key: jax.Array, cfg: ModelConfig) -> L.Params:
    kp, kpos, kl, kh = jax.random.split(key, 4)
    p, wv = cfg.patch_size, cfg.vit_width

    def layer(k):
        ka, km = jax.random.split(k)
        return {"ln1": L.layernorm_init(wv), "attn": L.mha_init(ka, wv, cfg.vit_heads),
                "ln2": L.layernorm_init(wv), "mlp": L.mlp_init(km, wv, cfg.vit_mlp_dim)}
    return {
        "patch": {"w": L.lecun_normal(kp, (p, p, 3, wv), p * p * 3), "b": jnp.zeros((wv,))},
        "pos": jax.random.normal(kpos, (cfg.num_patches, wv)) / jnp.sqrt(float(wv)),
        "layers": L.stacked_init(layer, kl, cfg.vit_depth),
        "final_norm": L.layernorm_init(wv),
        "head": L.dense_init(kh, wv, cfg.width),
    }


def patchify(image: jax.Array, patch: int) -> jax.Array:
    """[S, S, C] -> [(S/p)^2, p*p*C], patches in row-major order, pixels (row, col, channel) inside."""
    s, _, c = image.shape
    n = s // patch
    x = image.reshape(n, patch, n, patch, c).transpose(0, 2, 1, 3, 4)
    return x.reshape(n * n, patch * patch * c)


def to_unit_range(images: jax.Array) -> jax.Array:
    """uint8 pixels -> [-1, 1] floats; float images are taken to be in [-1, 1] already."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 127.5 - 1.0
    return images


def encode_image(params: L.Params, cfg: ModelConfig, image: jax.Array) -> jax.Array:
    """One image [S, S, 3] (uint8 or float in [-1, 1]) -> tokens [P, width] in cfg's compute dtype."""
    dt = cfg.compute_dtype
    x = patchify(to_unit_range(image).astype(dt), cfg.patch_size)
    w = params["patch"]["w"].reshape(-1, cfg.vit_width)
    x = x @ w.astype(dt) + params["patch"]["b"].astype(dt) + params["pos"].astype(dt)

    def block(h, lp, _):
        h = h + L.mha(lp["attn"], L.layernorm(lp["ln1"], h), impl=cfg.attention_impl)
        h = h + L.mlp(lp["mlp"], L.layernorm(lp["ln2"], h))
        return h, None
    x, _ = L.scan_layers(block, params["layers"], x, remat=cfg.remat, policy=cfg.remat_policy)
    return L.dense(params["head"], L.layernorm(params["final_norm"], x))


def apply(params: L.Params, cfg: ModelConfig, images: jax.Array, cam_mask: jax.Array
          ) -> tuple[jax.Array, jax.Array]:
    """Cameras [Ncam, S, S, 3] with cam_mask [Ncam] bool -> (tokens [Ncam*P, width], mask [Ncam*P]).

    A masked camera's tokens are zeroed and masked out (shapes stay static).
    """
    if images.ndim != 4 or images.shape[1:] != (cfg.image_size, cfg.image_size, 3):
        raise ValueError(f"images: expected [Ncam, {cfg.image_size}, {cfg.image_size}, 3] "
                         f"(model.image_size), got {tuple(images.shape)}")
    if cam_mask.shape != images.shape[:1]:
        raise ValueError(f"cam_mask: expected shape ({images.shape[0]},), got {tuple(cam_mask.shape)}")
    tok = jax.vmap(lambda im: encode_image(params, cfg, im))(images)  # [Ncam, P, W]
    mask = jnp.broadcast_to(cam_mask[:, None], tok.shape[:2]).astype(bool)
    tok = jnp.where(mask[..., None], tok, jnp.zeros((), tok.dtype))
    return tok.reshape(-1, tok.shape[-1]), mask.reshape(-1)
