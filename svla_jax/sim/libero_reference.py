"""LIBERO's own robosuite environment for a task: the source of our scenes and the fidelity reference.

Built exactly as LIBERO's `OffScreenRenderEnv` builds it (robosuite's packaged OSC_POSE config,
20 Hz control, Panda, no initialization noise), on C MuJoCo.
"""
from __future__ import annotations

import contextlib
import io

import numpy as np

from svla_jax.sim.tasks import TaskInfo


def make_reference_env(task: TaskInfo, render: bool = False, image_size: int = 128):
    """LIBERO's robosuite environment for `task`, reset once (as LIBERO's evaluation loop does).

    render=False builds it without an OpenGL context (physics is identical either way).
    """
    from libero.libero.envs import OffScreenRenderEnv
    from libero.libero.envs.env_wrapper import ControlEnv

    # OffScreenRenderEnv always opens an OpenGL context; ControlEnv (its base) only when asked.
    env_class = OffScreenRenderEnv if render else ControlEnv
    with contextlib.redirect_stdout(io.StringIO()):
        env = env_class(
            bddl_file_name=task.bddl_path, camera_heights=image_size, camera_widths=image_size,
            has_offscreen_renderer=render, use_camera_obs=render,
        )
        env.seed(0)
        env.reset()
    return env


def set_reference_state(env, flat_state: np.ndarray) -> None:
    """Put `env` in a packaged initial state [time, qpos, qvel], as LIBERO's `set_init_state` does."""
    with contextlib.redirect_stdout(io.StringIO()):
        env.set_init_state(np.asarray(flat_state, np.float64))


def reference_success(env) -> bool:
    """LIBERO's BDDL goal check on the current physical state (kinematics refreshed first)."""
    env.env.sim.forward()
    return bool(env.check_success())
