"""What sits between the environment and the network at evaluation: jittable, pure, batched.

    act = make_act_fn(model, model_config, statistics_entry, prompt, center_crop=True)
    commands = act(params, images, proprio)        # inside the rollout's jit
    # worlds of several tasks (one program per suite): prompt rows [T, P], world_task int [W] in 0..T-1
    act = make_act_fn(model, model_config, statistics_entry, prompts, center_crop=True, world_task=world_task)

images  uint8   [W, V, R, R, 3]  the env's cameras (LIBERO's 180-degree flip already applied), R = render size
proprio float32 [W, 8]           the env's raw proprio (eef pos, axis-angle, gripper qpos)
returns float32 [W, K, 7]        LIBERO commands: arm deltas in data units, gripper -1 (open) / +1 (close)

The same transforms as training, in JAX so that they run inside one jitted rollout: resize to the
model's size (OpenCV's rule, as two small matrices: area averaging when shrinking by 2x or more,
bilinear otherwise) after the
centre crop that OpenVLA applies at evaluation to policies trained with random crops; bounds_q99
normalisation of proprio and un-normalisation of the arm actions, and the policy's gripper open
fraction g -> -sign(2g - 1): the data pipeline's own functions (svla_jax/data/normalization.py,
gripper.py) run on jax.numpy.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from svla_jax.data.gripper import open_fraction_to_gripper_command
from svla_jax.data.normalization import Bounds, normalize, unnormalize


@dataclasses.dataclass(frozen=True)
class Prompt:
    """Tokenised instructions: one task's (rows of length P and M, shared by all its worlds), or T tasks'
    ([T, P] and [T, M], each world reading its task's row through `world_task`)."""

    prompt_tokens: np.ndarray  # int32 [P] or [T, P] LLM ids of OpenVLA's prompt
    prompt_mask: np.ndarray  # bool [P] or [T, P]
    text_tokens: np.ndarray  # int32 [M] or [T, M] SigLIP text ids of the instruction
    text_mask: np.ndarray  # bool [M] or [T, M]

    def rows(self) -> dict[str, np.ndarray]:
        """The four fields as [T, length] arrays (T = 1 for one task)."""
        return {key: np.atleast_2d(np.asarray(getattr(self, key))) for key in PROMPT_FIELDS}


PROMPT_FIELDS = ("prompt_tokens", "prompt_mask", "text_tokens", "text_mask")


def _world_rows(prompt: Prompt, world_task) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """(prompt rows [T, ...], world_task int32 [W] or None) after checking that they fit each other."""
    rows = prompt.rows()
    tasks = rows["prompt_tokens"].shape[0]
    if world_task is None:
        if tasks != 1:
            raise ValueError(f"{tasks} prompts need world_task, the prompt row of every world")
        return rows, None
    world_task = np.asarray(world_task, np.int32)
    if world_task.ndim != 1 or world_task.min() < 0 or world_task.max() >= tasks:
        raise ValueError(f"world_task must be a 1-D array of prompt rows in [0, {tasks}), got {world_task}")
    return rows, world_task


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


def to_env_actions(normalized: jax.Array, action_bounds: Bounds) -> jax.Array:
    """float [..., 7] normalised policy output -> float32 [..., 7] LIBERO commands."""
    actions = unnormalize(normalized, action_bounds, xp=jnp)
    return jnp.concatenate([actions[..., :-1], open_fraction_to_gripper_command(actions[..., -1:], xp=jnp)],
                           axis=-1)


def make_act_fn(model, model_config, statistics: Mapping, prompt: Prompt, *, center_crop: bool,
                world_task=None) -> Callable:
    """(params, images uint8 [W, V, R, R, 3], proprio [W, 8]) -> LIBERO commands [W, K, 7].

    statistics: one dataset's OpenVLA-format entry ({'action': ..., 'proprio': ...}); world_task: int [W],
    the row of `prompt` that each world follows (None: one task's prompt for every world).
    """
    prompt_rows, world_task = _world_rows(prompt, world_task)
    action_bounds = Bounds.from_statistics(statistics["action"])
    proprio_bounds = Bounds.from_statistics(statistics["proprio"])
    if action_bounds.q01.shape != (model_config.action_dim,):
        raise ValueError(f"the statistics' action entry has {action_bounds.q01.shape[0]} dims, the model predicts "
                         f"{model_config.action_dim}; use the statistics of the dataset this policy was trained on")
    size = model_config.dino.image_size

    def act(params, images: jax.Array, proprio: jax.Array, instruction: Mapping | None = None) -> jax.Array:
        """instruction: make_instruction_fn's output for these worlds (None: encoded in this call)."""
        worlds, views = images.shape[:2]
        if views != model_config.num_images:
            raise ValueError(f"the env renders {views} cameras, the policy takes {model_config.num_images}")
        if world_task is None:
            rows = {key: jnp.broadcast_to(jnp.asarray(a), (worlds,) + a.shape[1:]) for key, a in prompt_rows.items()}
        elif world_task.shape[0] != worlds:
            raise ValueError(f"world_task has {world_task.shape[0]} worlds, the env renders {worlds}")
        else:
            rows = {key: jnp.asarray(a)[world_task] for key, a in prompt_rows.items()}
        batch = {"images": preprocess_images(images, size, center_crop),
                 "proprio": normalize(proprio, proprio_bounds, xp=jnp), **rows}
        normalized = model.apply({"params": params}, batch, train=False, instruction=instruction)
        return to_env_actions(normalized, action_bounds)

    return act


def make_instruction_fn(model, prompt: Prompt, world_task=None) -> Callable:
    """(params, worlds) -> the policy's `encode_instruction` output for that many worlds: the text tower
    and FiLM layers run once per distinct prompt (one per task), and each world gets its task's rows. The
    rollout calls it before its first query (svla_jax.evaluation.rollout's `prepare`)."""
    prompt_rows, world_task = _world_rows(prompt, world_task)

    def encode(params, worlds: int) -> dict:
        instruction = model.apply({"params": params}, {k: jnp.asarray(a) for k, a in prompt_rows.items()},
                                  method="encode_instruction")
        # rows are [task0 view0, task0 view1, task1 view0, ...]; worlds take their task's views, in order
        task = np.zeros(worlds, np.int32) if world_task is None else world_task
        if task.shape[0] != worlds:
            raise ValueError(f"world_task has {task.shape[0]} worlds, the rollout has {worlds}")

        def per_world(x):
            views = x.shape[0] // prompt_rows["prompt_tokens"].shape[0]
            return x[(task[:, None] * views + np.arange(views)).reshape(-1)]

        return jax.tree.map(per_world, instruction)

    return encode
