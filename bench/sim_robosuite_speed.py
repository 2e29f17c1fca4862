"""Baseline for bench/sim_speed.py: one LIBERO robosuite process (C MuJoCo) stepping a task, with its cameras.

    MUJOCO_GL=egl python -m bench.sim_robosuite_speed --suite spatial --task 0 --image-size 128 --steps 50

LIBERO's OffScreenRenderEnv renders agentview and robot0_eye_in_hand at every step (as in its
evaluation); `--no-render` builds it without an OpenGL context for the physics-only figure.
Random actions in [-1, 1], from LIBERO init state 0. Prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import time


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--no-render", action="store_true")
    args = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")

    import numpy as np

    from svla_jax.sim.libero_reference import make_reference_env, set_reference_state
    from svla_jax.sim.scene import load_scene
    from svla_jax.sim.tasks import get_task

    render = not args.no_render
    scene = load_scene(args.suite, args.task)
    env = make_reference_env(get_task(args.suite, args.task), render=render, image_size=args.image_size)
    try:
        set_reference_state(env, scene.init_states[0])
        actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, 7))
        env.step(actions[0])  # first step outside the timing
        t0 = time.perf_counter()
        for a in actions[1:]:
            obs, *_ = env.step(a)
        seconds = time.perf_counter() - t0
        if render:
            assert obs["agentview_image"].shape == (args.image_size, args.image_size, 3)
    finally:
        env.close()
    n = args.steps - 1
    print(json.dumps({"suite": args.suite, "task": args.task, "render": render,
                      "image_size": args.image_size if render else None, "steps": n, "seconds": seconds,
                      "env_steps_per_s": n / seconds, "ms_per_control_step": 1e3 * seconds / n,
                      "mujoco_gl": os.environ["MUJOCO_GL"]}))


if __name__ == "__main__":
    main()
