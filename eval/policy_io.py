"""What sits between the environment and the network at evaluation: jittable, pure, batched.

    act = make_act_fn(model, model_config, statistics_entry, prompt, image_size=256, center_crop=True)
    commands = act(params, images, proprio)        # inside the rollout's jit

images  uint8   [W, V, R, R, 3]  the env's cameras (LIBERO's 180-degree flip already applied), R = render size
proprio float32 [W, 8]           the env's raw proprio (eef pos, axis-angle, gripper qpos)
returns float32 [W, K, 7]        LIBERO commands: arm deltas in data units, gripper -1 (open) / +1 (close)

The same transforms as training, in JAX so that they run inside one jitted rollout: resize to the
model's size (OpenCV's rule, as two small matrices: area averaging when shrinking by 2x or more,
bilinear otherwise) after the
centre crop that OpenVLA applies at evaluation to policies trained with random crops; bounds_q99
normalisation of proprio and un-normalisation of the arm actions (svla_jax/data/normalization.py);
the policy's gripper open fraction g -> -sign(2g - 1) (svla_jax/data/gripper.py).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from svla_jax.data.normalization import Bounds

_EPS = 1e-8


@dataclasses.dataclass(frozen=True)
class Prompt:
    """One task's tokenised instruction, shared by all its worlds (rows of length P and M)."""

    prompt_tokens: np.ndarray  # int32 [P] LLM ids of OpenVLA's prompt
    prompt_mask: np.ndarray  # bool [P]
    text_tokens: np.ndarray  # int32 [M] SigLIP text ids of the instruction
    text_mask: np.ndarray  # bool [M]


def crop_box(render_size: int, center_crop: bool, crop_scale: float = 0.9) -> tuple[int, int]:
    """(offset, side) in pixels of the square evaluation crop, rounded as data.image_transforms does."""
    if not center_crop:
        return 0, render_size
    side_fraction = math.sqrt(crop_scale)
    side = int(min(render_size, max(1, round(side_fraction * render_size))))
    offset = int(min(render_size - side, max(0, round((1.0 - side_fraction) / 2.0 * render_size))))
    return offset, side


def resize_weights(source: int, size: int) -> np.ndarray:
    """float32 [size, source]: OpenCV's resize along one axis as a matrix (what image_transforms uses):
    INTER_AREA (each output pixel the area-weighted mean of the input pixels it covers) when shrinking by
    2x or more, else INTER_LINEAR (half-pixel centres, edge pixels repeated)."""
    scale = source / size
    weights = np.zeros((size, source), np.float64)
    if size * 2 <= source:
        for i in range(size):
            start, stop = i * scale, (i + 1) * scale
            for j in range(int(np.floor(start)), min(source, int(np.ceil(stop)))):
                weights[i, j] = min(stop, j + 1) - max(start, j)
        weights /= scale
    else:
        for i in range(size):
            x = min(max((i + 0.5) * scale - 0.5, 0.0), source - 1.0)
            left = int(np.floor(x))
            right = min(left + 1, source - 1)
            weights[i, left] += 1.0 - (x - left)
            weights[i, right] += x - left
    return weights.astype(np.float32)


def preprocess_images(images: jax.Array, size: int, center_crop: bool) -> jax.Array:
    """uint8 [..., R, R, 3] -> uint8 [..., size, size, 3]: optional centre crop, then resize."""
    render_size = images.shape[-2]
    offset, side = crop_box(render_size, center_crop)
    crop = images[..., offset:offset + side, offset:offset + side, :]
    if side == size:
        return crop
    weights = jnp.asarray(resize_weights(side, size))
    resized = jnp.einsum("oh,...hwc,pw->...opc", weights, crop.astype(jnp.float32), weights,
                         precision=jax.lax.Precision.HIGHEST)
    return jnp.clip(jnp.round(resized), 0, 255).astype(jnp.uint8)


def normalize(x: jax.Array, bounds: Bounds) -> jax.Array:
    """JAX twin of svla_jax.data.normalization.normalize."""
    scaled = jnp.clip(2.0 * (x - bounds.q01) / (bounds.q99 - bounds.q01 + _EPS) - 1.0, -1.0, 1.0)
    y = jnp.where(bounds.mask, scaled, x)
    return jnp.where(bounds.constant, 0.0, y).astype(jnp.float32)


def unnormalize(y: jax.Array, bounds: Bounds) -> jax.Array:
    """JAX twin of svla_jax.data.normalization.unnormalize."""
    x = 0.5 * (y + 1.0) * (bounds.q99 - bounds.q01 + _EPS) + bounds.q01
    return jnp.where(bounds.mask, x, y).astype(jnp.float32)


def gripper_command(open_fraction: jax.Array) -> jax.Array:
    """Policy gripper value (1 = open) -> LIBERO command -1 (open) / +1 (close); 0.5 -> 0 as np.sign."""
    return -jnp.sign(2.0 * open_fraction - 1.0)


def to_env_actions(normalized: jax.Array, action_bounds: Bounds) -> jax.Array:
    """float [..., 7] normalised policy output -> float32 [..., 7] LIBERO commands."""
    actions = unnormalize(normalized.astype(jnp.float32), action_bounds)
    return jnp.concatenate([actions[..., :-1], gripper_command(actions[..., -1:])], axis=-1)


def make_act_fn(model, model_config, statistics: Mapping, prompt: Prompt, *, center_crop: bool) -> Callable:
    """(params, images uint8 [W, V, R, R, 3], proprio [W, 8]) -> LIBERO commands [W, K, 7].

    statistics: one dataset's OpenVLA-format entry ({'action': ..., 'proprio': ...}).
    """
    action_bounds = Bounds.from_statistics(statistics["action"])
    proprio_bounds = Bounds.from_statistics(statistics["proprio"])
    if action_bounds.q01.shape != (model_config.action_dim,):
        raise ValueError(f"the statistics' action entry has {action_bounds.q01.shape[0]} dims, the model predicts "
                         f"{model_config.action_dim}; use the statistics of the dataset this policy was trained on")
    size = model_config.dino.image_size

    def act(params, images: jax.Array, proprio: jax.Array) -> jax.Array:
        worlds, views = images.shape[:2]
        if views != model_config.num_images:
            raise ValueError(f"the env renders {views} cameras, the policy takes {model_config.num_images}")
        rows = lambda a: jnp.broadcast_to(jnp.asarray(a), (worlds,) + a.shape)
        batch = {"images": preprocess_images(images, size, center_crop),
                 "proprio": normalize(proprio.astype(jnp.float32), proprio_bounds),
                 "prompt_tokens": rows(prompt.prompt_tokens), "prompt_mask": rows(prompt.prompt_mask),
                 "text_tokens": rows(prompt.text_tokens), "text_mask": rows(prompt.text_mask)}
        normalized = model.apply({"params": params}, batch, train=False)
        return to_env_actions(normalized, action_bounds)

    return act
