"""SPEC's training augmentation on the accelerator: image_transforms.augment_image, batched in JAX.

    batch = pipeline.batch(step)          # data.augment_on = "device": decoded images at the stored size
    batch = augment_batch(place_on_mesh(batch, mesh), image_size)    # jitted; images now at the model's size

With `augment_on = "host"` the pipeline's threads crop, resize and colour-jitter every image in OpenCV; that
is about ten OpenCV calls and some NumPy per image, enough Python between them that 16 threads keep only
~2.5 cores busy (docs/BENCHMARKS.md, "Data"). With "device" they only decode, and this module applies the
same draws (the pipeline's `AugmentationParams`, so the stream is still a function of (seed, step,
process)) to the whole batch at once:

    crop + resize  per image, as two matrices built from its crop box (OpenCV's rule, as eval's
                   policy_io.resize_weights: area averaging when shrinking 2x or more, else bilinear with
                   half-pixel centres), rounded to uint8 levels as OpenCV's resize returns them
    colour         brightness, contrast about the per-channel mean, then one HSV round trip for saturation
                   and hue, with OpenCV's float formulas (RGB2HSV_f / HSV2RGB_f)

It differs from the OpenCV path only by OpenCV's fixed-point bilinear weights (a level here and there,
tests/test_data_device_augment.py bounds it).

Batch keys: images uint8 [B, V, S, S, 3] (S the stored size), augment_crop float32 [B, V, 4] (top, left,
height, width as fractions), augment_color float32 [B, V, 4] (brightness delta, contrast, saturation, hue
delta in turns); out: images uint8 [B, V, size, size, 3], the augment_* keys dropped.
"""
from __future__ import annotations

import functools
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

AUGMENT_KEYS = ("augment_crop", "augment_color")


def _pixel_box(start_fraction: jax.Array, length_fraction: jax.Array, side: int):
    """image_transforms.crop_box_pixels along one axis: (start, length) in whole pixels (float32)."""
    length = jnp.clip(jnp.round(length_fraction * side), 1, side)
    start = jnp.clip(jnp.round(start_fraction * side), 0, side - length)
    return start, length


def _resize_matrix(start: jax.Array, length: jax.Array, area_mode: jax.Array, side: int, size: int) -> jax.Array:
    """float32 [..., size, side]: output pixel i of the crop [start, start + length) resized to `size`, by area
    averaging where `area_mode` (OpenCV's INTER_AREA), else bilinearly."""
    start, length, area_mode = start[..., None, None], length[..., None, None], area_mode[..., None, None]
    scale = length / size
    out = jnp.arange(size, dtype=jnp.float32)[:, None]  # [size, 1]
    source = jnp.arange(side, dtype=jnp.float32)[None, :]  # [1, side]
    # INTER_AREA: the share of source pixel j in [start + i * scale, start + (i + 1) * scale)
    low, high = start + out * scale, start + (out + 1) * scale
    area = jnp.clip(jnp.minimum(high, source + 1) - jnp.maximum(low, source), 0.0, None) / scale
    # INTER_LINEAR: half-pixel centres inside the crop, edge pixels repeated
    x = jnp.clip((out + 0.5) * scale - 0.5, 0.0, length - 1) + start
    left = jnp.floor(x)
    right = jnp.minimum(left + 1, start + length - 1)
    frac = x - left
    linear = jnp.where(source == left, 1.0 - frac, 0.0) + jnp.where(source == right, frac, 0.0)
    return jnp.where(area_mode, area, linear)


def crop_and_resize(images: jax.Array, crop: jax.Array, size: int) -> jax.Array:
    """uint8 [N, S, S, 3], crop float32 [N, 4] -> float32 [N, size, size, 3] of uint8 levels (rounded)."""
    side = images.shape[-2]
    top, height = _pixel_box(crop[:, 0], crop[:, 2], side)
    left, width = _pixel_box(crop[:, 1], crop[:, 3], side)
    area_mode = size * 2 <= jnp.minimum(height, width)  # image_transforms._interpolation: one choice per image
    rows = _resize_matrix(top, height, area_mode, side, size)
    cols = _resize_matrix(left, width, area_mode, side, size)
    resized = jnp.einsum("noh,nhwc,npw->nopc", rows, images.astype(jnp.float32), cols,
                         precision=jax.lax.Precision.HIGHEST)
    return jnp.clip(jnp.round(resized), 0, 255)


def _rgb_to_hsv(rgb: jax.Array) -> jax.Array:
    """OpenCV's RGB2HSV on floats in [0, 1]: H in degrees [0, 360), S and V in [0, 1]."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    value = jnp.maximum(jnp.maximum(r, g), b)
    diff = value - jnp.minimum(jnp.minimum(r, g), b)
    saturation = diff / (value + jnp.finfo(jnp.float32).eps)  # OpenCV: diff / (v + FLT_EPSILON)
    inverse = 60.0 / (diff + jnp.finfo(jnp.float32).eps)
    hue = jnp.where(value == r, (g - b) * inverse,
                    jnp.where(value == g, (b - r) * inverse + 120.0, (r - g) * inverse + 240.0))
    hue = jnp.where(hue < 0, hue + 360.0, hue)
    return jnp.stack([hue, saturation, value], axis=-1)


def _hsv_to_rgb(hsv: jax.Array) -> jax.Array:
    """OpenCV's HSV2RGB on floats: H in degrees (wrapped into [0, 360)), S and V in [0, 1]."""
    h, s, v = hsv[..., 0] / 60.0, hsv[..., 1], hsv[..., 2]
    h = h - 6.0 * jnp.floor(h / 6.0)
    sector = jnp.floor(h)
    h = jnp.where(sector >= 6, 0.0, h - sector)
    sector = jnp.where(sector >= 6, 0, sector).astype(jnp.int32)
    p, q, t = v * (1 - s), v * (1 - s * h), v * (1 - s * (1 - h))
    table = jnp.stack([v, p, q, t], axis=-1)  # OpenCV's tab order
    # per sector, the tab entries of (r, g, b)
    choose = jnp.asarray(np.array([[0, 3, 1], [2, 0, 1], [1, 0, 3], [1, 2, 0], [3, 1, 0], [0, 1, 2]], np.int32))
    return jnp.take_along_axis(table, choose[sector], axis=-1)


def color_jitter(levels: jax.Array, color: jax.Array) -> jax.Array:
    """float32 [N, H, W, 3] uint8 levels, color float32 [N, 4] -> uint8 [N, H, W, 3] (augment_image's order)."""
    brightness, contrast, saturation, hue = (color[:, i, None, None, None] for i in range(4))
    bright = jnp.clip(levels / 255.0 + brightness, 0.0, 1.0)
    mean = jnp.mean(bright, axis=(1, 2), keepdims=True)
    rgb = jnp.clip((bright - mean) * contrast + mean, 0.0, 1.0)
    hsv = _rgb_to_hsv(rgb)
    hue_degrees = jnp.mod(hue[..., 0] * 360.0, 360.0)
    hsv = jnp.stack([hsv[..., 0] + hue_degrees, jnp.minimum(hsv[..., 1] * saturation[..., 0], 1.0), hsv[..., 2]],
                    axis=-1)
    return jnp.clip(jnp.round(_hsv_to_rgb(hsv) * 255.0), 0, 255).astype(jnp.uint8)


def augment_images(images: jax.Array, crop: jax.Array, color: jax.Array, size: int) -> jax.Array:
    """uint8 [..., S, S, 3], crop / color float32 [..., 4] -> uint8 [..., size, size, 3]."""
    lead = images.shape[:-3]
    flat = images.reshape((-1,) + images.shape[-3:])
    out = color_jitter(crop_and_resize(flat, crop.reshape(-1, 4), size), color.reshape(-1, 4))
    return out.reshape(lead + out.shape[1:])


@functools.partial(jax.jit, static_argnames="image_size")
def augment_batch(batch: Mapping[str, jax.Array], image_size: int) -> dict[str, jax.Array]:
    """A pipeline batch made with data.augment_on = "device" -> the batch the model takes (module docstring).
    Sharded inputs keep their batch sharding: every op is per image."""
    out = {k: v for k, v in batch.items() if k not in AUGMENT_KEYS}
    out["images"] = augment_images(batch["images"], batch["augment_crop"], batch["augment_color"], image_size)
    return out


def needs_device_augmentation(batch: Mapping) -> bool:
    return all(k in batch for k in AUGMENT_KEYS)
