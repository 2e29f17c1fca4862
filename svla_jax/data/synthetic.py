"""Synthetic LIBERO-like episodes, for tests and the data benchmark.

`synthetic_episode(rng, steps, image_size, instruction)` draws one `write.Episode`: a smooth random
walk of arm actions in [-1, 1] with a gripper that switches between -1 (open) and +1 (close) as LIBERO
stores it, a state that integrates the actions, and rendered images (a shaded background, a few
coloured shapes that move with the step, mild sensor noise) whose JPEG size at 256 px (~15-20 KB)
is close to that of LIBERO's rendered frames, so that decode timings are representative.
"""
from __future__ import annotations

import cv2
import numpy as np

from svla_jax.data.features import ACTION_DIM, JOINT_STATE_DIM, STATE_DIM
from svla_jax.data.write import Episode

INSTRUCTIONS = (
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "put the cream cheese in the bowl",
    "open the middle drawer of the cabinet",
    "turn on the stove and put the moka pot on it",
)


def _render(rng: np.random.Generator, steps: int, size: int, seed_colors: np.ndarray) -> np.ndarray:
    """uint8 [steps, size, size, 3]: shaded background, three moving shapes, noise."""
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32) / size
    background = (seed_colors[0] * (0.6 + 0.4 * ys[..., None]) + seed_colors[1] * (0.4 * xs[..., None]))
    frames = np.empty((steps, size, size, 3), np.uint8)
    centres = rng.uniform(0.2, 0.8, (3, 2))
    velocity = rng.uniform(-0.01, 0.01, (3, 2))
    for t in range(steps):
        frame = np.clip(background, 0, 255).astype(np.uint8)
        for k, (cy, cx) in enumerate(np.clip(centres + velocity * t, 0.05, 0.95)):
            colour = tuple(int(c) for c in seed_colors[2 + k])
            centre = (int(cx * size), int(cy * size))
            if k == 0:
                cv2.circle(frame, centre, max(2, size // 9), colour, -1, lineType=cv2.LINE_AA)
            else:
                half = max(2, size // (10 + 2 * k))
                cv2.rectangle(frame, (centre[0] - half, centre[1] - half), (centre[0] + half, centre[1] + half), colour, -1)
        noise = rng.normal(0.0, 2.5, frame.shape)
        frames[t] = np.clip(frame + noise, 0, 255).astype(np.uint8)
    return frames


def synthetic_episode(
    rng: np.random.Generator, steps: int, image_size: int = 256, instruction: str | None = None, file_path: str = ""
) -> Episode:
    """One random Episode of `steps` steps with images of `image_size` x `image_size`."""
    colours = rng.uniform(40, 230, (5, 3)).astype(np.float32)
    arm = np.cumsum(rng.normal(0.0, 0.15, (steps, 6)), axis=0)
    arm = np.tanh(arm).astype(np.float32)
    switch = rng.integers(1, max(2, steps), size=1)[0]
    gripper = np.where(np.arange(steps) < switch, -1.0, 1.0).astype(np.float32)
    action = np.concatenate([arm, gripper[:, None]], axis=1)
    assert action.shape[1] == ACTION_DIM
    eef = np.cumsum(action[:, :6] * 0.01, axis=0)
    qpos = np.stack([0.04 - 0.03 * (gripper > 0), -0.04 + 0.03 * (gripper > 0)], axis=1)
    state = np.concatenate([eef, qpos], axis=1).astype(np.float32)
    assert state.shape[1] == STATE_DIM
    joint_state = np.cumsum(rng.normal(0.0, 0.02, (steps, JOINT_STATE_DIM)), axis=0).astype(np.float32)
    return Episode(
        image=_render(rng, steps, image_size, colours),
        wrist_image=_render(rng, steps, image_size, colours[::-1]),
        state=state,
        joint_state=joint_state,
        action=action,
        instruction=instruction if instruction is not None else INSTRUCTIONS[int(rng.integers(len(INSTRUCTIONS)))],
        file_path=file_path,
    )


def synthetic_episodes(seed: int, num_episodes: int, steps: tuple[int, int], image_size: int = 256):
    """`num_episodes` Episodes with lengths uniform in [steps[0], steps[1]], drawn from `seed`."""
    rng = np.random.default_rng(seed)
    for index in range(num_episodes):
        length = int(rng.integers(steps[0], steps[1] + 1))
        yield synthetic_episode(rng, length, image_size, file_path=f"synthetic/seed{seed}/episode{index}")
