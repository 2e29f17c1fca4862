"""LIBERO (spatial, object, goal, 10) as pure-functional MuJoCo MJX environments (impl='warp').

    env = make_env("spatial", 0)               # builds / loads the scene cache
    state = env.reset(0)                       # packaged initial state 0 (or a PRNG key)
    state = env.step(state, action)            # (7,) LIBERO delta-EEF command, 20 Hz
    env.observe(state)["proprio"], env.success(state)

See docs/SIM.md.
"""
from __future__ import annotations

from svla_jax.sim.env import ACTION_DIM, Env, State, check_actions
from svla_jax.sim.scene import default_cache_dir, load_scene
from svla_jax.sim.tasks import MAX_STEPS, SUITES, get_task, list_tasks

__all__ = ["ACTION_DIM", "Env", "State", "MAX_STEPS", "SUITES", "check_actions", "default_cache_dir",
           "get_task", "list_tasks", "make_env"]


def make_env(suite: str, task_id: int | str, image_size: int = 256, cache_dir=None, num_worlds: int = 1,
             cameras=("agentview", "robot0_eye_in_hand"), **env_kwargs) -> Env:
    """The MJX env of LIBERO task `task_id` (index or name) of `suite`.

    image_size / cameras configure `env.render(state)` (uint8 [num_worlds, cameras, H, W, 3], LIBERO's
    180-degree flip applied); num_worlds is the batch size that reset/step will be vmapped over
    (MJX-warp sizes its contact buffer, and the renderer its buffers, for all worlds at once).
    """
    return Env(load_scene(suite, task_id, cache_dir), num_worlds=num_worlds, image_size=image_size,
               cameras=cameras, **env_kwargs)
