"""Training-time image augmentation of the head camera, in jit, one PRNG key per sample.

    batch = augment_batch(train_cfg, key, batch)     # inside the jitted train step only

A small vision head trained on a few dozen streams learns which pixels each
object occupies in those streams rather than what the object looks like; the
augmentation perturbs exactly that (openpi's pi0.5 recipe for a non-wrist
camera): a random crop keeping a fraction of the area at a random position,
resized back to the full frame, a small rotation about the centre, and colour
jitter (brightness, contrast, saturation). Validation and evaluation never call
it (train.step's `evaluate` has no augmentation).

What the policy reads of a frame is its rgb (the vision tokens) and its seg
mask (the object tokens pool the vision tokens under each slot's pixels;
train.batch.policy_inputs), so:

  geometric (crop + resize + rotation): one sampling grid per sample, applied
    to rgb (bilinear) and seg (nearest, so codes stay codes) alike: a slot's
    mask still covers that slot's pixels after the warp. Depth is not read by
    the policy and is not in a training batch; a depth map would take the
    same grid as seg, bilinear, and no photometric op.
  photometric (brightness, contrast, saturation): rgb only.

A window of F frames (data.frames) gets one draw for all its frames, both the
grid and the colour factors (the contrast mean is the window's): frame
differences (the motion cue of a multi-frame window) stay what the camera saw,
and only the view as a whole changes.

Out-of-frame samples (the corners a rotation brings in) repeat the edge pixel:
black wedges would be an artefact the evaluation camera never shows, and the
edge pixel keeps a valid seg code there.

All strengths 0 (augment_crop = 1) is the identity, bit for bit: the grid then
lands on pixel centres with interpolation weights exactly 0 / 1, and each colour
op is `f * x + (1 - f) * ref` with f = 1.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

_GRAY = (0.299, 0.587, 0.114)  # ITU-R 601 luma: the grey that contrast and saturation blend towards


class Draw(NamedTuple):
    """One sample's augmentation (float32 scalars).

    scale: kept side fraction of the crop (1 = whole frame); cx, cy: crop centre offset from the
    frame centre, in pixels; angle: rotation in radians (> 0 turns the content counter-clockwise
    as displayed, row 0 at the top); brightness, contrast, saturation: blend factors (1 = unchanged).
    """
    scale: jax.Array
    cx: jax.Array
    cy: jax.Array
    angle: jax.Array
    brightness: jax.Array
    contrast: jax.Array
    saturation: jax.Array


def identity_draw() -> Draw:
    """The draw that changes nothing."""
    one, zero = jnp.ones((), jnp.float32), jnp.zeros((), jnp.float32)
    return Draw(scale=one, cx=zero, cy=zero, angle=zero, brightness=one, contrast=one, saturation=one)


def draw(cfg: Any, key: jax.Array, height: int, width: int) -> Draw:
    """A random Draw for one sample of an H x W frame from the `train.augment_*` strengths of `cfg`.

    Kept area ~ U[augment_crop, 1] (side = its square root), centre uniform over the positions
    that keep the crop inside the frame; angle ~ U[-r, r] with r = augment_rotate degrees; each
    colour factor ~ U[1 - s, 1 + s] for its strength s.
    """
    ks = jax.random.split(key, 7)
    u = lambda k, lo, hi: jax.random.uniform(k, (), jnp.float32, lo, hi)  # noqa: E731
    scale = jnp.sqrt(u(ks[0], cfg.augment_crop, 1.0))
    # Free room on each axis: the crop centre moves at most (1 - scale) / 2 of the side.
    cx = u(ks[1], -1.0, 1.0) * (1.0 - scale) * width / 2
    cy = u(ks[2], -1.0, 1.0) * (1.0 - scale) * height / 2
    r = jnp.deg2rad(jnp.float32(cfg.augment_rotate))
    angle = u(ks[3], -1.0, 1.0) * r
    f = lambda k, s: u(k, 1.0 - s, 1.0 + s)  # noqa: E731
    return Draw(scale=scale, cx=cx, cy=cy, angle=angle, brightness=f(ks[4], cfg.augment_brightness),
                contrast=f(ks[5], cfg.augment_contrast), saturation=f(ks[6], cfg.augment_saturation))


def sample_grid(d: Draw, height: int, width: int) -> tuple[jax.Array, jax.Array]:
    """Where each output pixel samples the input: (rows [H, W], cols [H, W]) float32 pixel
    coordinates (pixel centres are integers), clamped to the frame (edge pixels repeat).

    The output is rotate(resize(crop(input))): an output pixel at offset p from the frame centre
    is rotated back by -angle, scaled into the crop window and moved to the crop centre.
    """
    dy = jnp.arange(height, dtype=jnp.float32)[:, None] + 0.5 - height / 2
    dx = jnp.arange(width, dtype=jnp.float32)[None, :] + 0.5 - width / 2
    c, s = jnp.cos(d.angle), jnp.sin(d.angle)
    # With angle 0 and scale 1 these are exact integers: x = (j + 0.5 - W/2) + W/2 - 0.5 = j.
    cols = d.scale * (c * dx - s * dy) + d.cx + width / 2 - 0.5
    rows = d.scale * (s * dx + c * dy) + d.cy + height / 2 - 0.5
    return jnp.clip(rows, 0.0, height - 1.0), jnp.clip(cols, 0.0, width - 1.0)


def warp_bilinear(image: jax.Array, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """image [H, W, C] (any real dtype) sampled at the grid (in-frame coordinates) -> float32 [H', W', C]."""
    h, w = image.shape[:2]
    x = image.astype(jnp.float32)
    r0 = jnp.clip(jnp.floor(rows), 0, max(h - 2, 0)).astype(jnp.int32)
    c0 = jnp.clip(jnp.floor(cols), 0, max(w - 2, 0)).astype(jnp.int32)
    fr, fc = (rows - r0)[..., None], (cols - c0)[..., None]
    r1, c1 = jnp.minimum(r0 + 1, h - 1), jnp.minimum(c0 + 1, w - 1)
    top = (1.0 - fc) * x[r0, c0] + fc * x[r0, c1]
    bottom = (1.0 - fc) * x[r1, c0] + fc * x[r1, c1]
    return (1.0 - fr) * top + fr * bottom


def warp_nearest(image: jax.Array, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """image [H, W, ...] sampled at the grid by the nearest pixel (dtype and values kept)."""
    r = jnp.round(rows).astype(jnp.int32)
    c = jnp.round(cols).astype(jnp.int32)
    return image[r, c]


def _gray(x: jax.Array) -> jax.Array:
    """[..., 3] -> [...] luma."""
    return x[..., 0] * _GRAY[0] + x[..., 1] * _GRAY[1] + x[..., 2] * _GRAY[2]


def _blend(f: jax.Array, x: jax.Array, ref: jax.Array) -> jax.Array:
    # f * x + (1 - f) * ref equals x exactly at f = 1 (x - ref + ref would not, in float).
    return jnp.clip(f * x + (1.0 - f) * ref, 0.0, 255.0)


def color(d: Draw, rgb: jax.Array) -> jax.Array:
    """Float rgb [F, H, W, 3] in [0, 255] -> brightness, then contrast (towards the window's mean
    grey), then saturation (towards each pixel's grey); same shape, float32 in [0, 255]."""
    x = _blend(d.brightness, rgb, jnp.zeros((), jnp.float32))
    x = _blend(d.contrast, x, jnp.mean(_gray(x)))
    return _blend(d.saturation, x, _gray(x)[..., None])


def apply(d: Draw, rgb: jax.Array, seg: jax.Array | None = None) -> tuple[jax.Array, jax.Array | None]:
    """One sample's window: rgb u8 [F, H, W, 3], seg int [F, H, W] (or None) -> the same shapes and
    dtypes, every frame warped by the same grid and coloured by the same factors."""
    h, w = rgb.shape[1:3]
    rows, cols = sample_grid(d, h, w)
    x = jax.vmap(lambda im: warp_bilinear(im, rows, cols))(rgb)
    x = jnp.round(color(d, x)).astype(rgb.dtype)
    if seg is not None:
        seg = jax.vmap(lambda im: warp_nearest(im, rows, cols))(seg)
    return x, seg


def augment_batch(cfg: Any, key: jax.Array, batch: dict) -> dict:
    """A batch (leading axis B) with each sample's "rgb" [B, F, H, W, 3] and "seg" [B, F, H, W] (if
    present) augmented under its own key split from `key`, every other field untouched; the batch
    itself when `cfg.augment` is off (static: nothing is traced)."""
    if not cfg.augment:
        return batch
    b, _, h, w = batch["rgb"].shape[:4]
    keys = jax.random.split(key, b)
    one = lambda k, rgb, seg: apply(draw(cfg, k, h, w), rgb, seg)  # noqa: E731
    rgb, seg = jax.vmap(one)(keys, batch["rgb"], batch.get("seg"))
    out = dict(batch, rgb=rgb)
    if seg is not None:
        out["seg"] = seg
    return out
