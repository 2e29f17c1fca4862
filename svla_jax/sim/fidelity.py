"""Same initial state, same actions: our MJX env against LIBERO's robosuite env on C MuJoCo."""
from __future__ import annotations

import time

import jax
import numpy as np

from svla_jax.sim.libero_reference import make_reference_env, reference_success, set_reference_state


def scripted_actions(n_steps: int) -> np.ndarray:
    """(n_steps, 7) deterministic motion touching every action channel.

    LIBERO's 10 wait steps (gripper open), then a Lissajous sweep in x/y, a descent and rise in z,
    a slow wrist rotation, and the gripper closing mid-way and reopening.
    """
    t = np.arange(n_steps, dtype=np.float64)
    a = np.zeros((n_steps, 7))
    moving = t >= 10
    a[:, 0] = 0.5 * np.sin(2 * np.pi * t / 40) * moving
    a[:, 1] = 0.5 * np.sin(2 * np.pi * t / 60) * moving
    a[:, 2] = np.where(t < 50, -0.3, 0.3) * moving
    a[:, 3] = 0.1 * np.sin(2 * np.pi * t / 70) * moving
    a[:, 5] = 0.2 * np.sin(2 * np.pi * t / 80) * moving
    a[:, 6] = np.where((t >= 40) & (t < 70), 1.0, -1.0)
    return a


def compare_with_robosuite(env, n_steps: int, init_index: int = 0) -> dict:
    """Roll out `scripted_actions(n_steps)` from init state `init_index` in `env` and in robosuite.

    Returns max end-effector and object position errors (m) over all steps, per-object final errors,
    both success values at the end, and wall times.
    """
    actions = scripted_actions(n_steps)
    ref = make_reference_env(env.scene.task)
    try:
        set_reference_state(ref, env.scene.init_states[init_index])
        sim, robot = ref.env.sim, ref.env.robots[0]
        site, bodies = env.robot.eef_site, env.meta["object_body_ids"]
        ref_eef, ref_obj = [], []
        t0 = time.perf_counter()
        for a in actions:
            ref.step(a)
            sim.forward()  # kinematics at the post-step state, as our State holds them
            ref_eef.append(np.array(sim.data.site_xpos[site]))
            ref_obj.append(np.array([sim.data.body_xpos[i] for i in bodies.values()]))
        ref_seconds = time.perf_counter() - t0
        ref_success = reference_success(ref)
        assert robot.controller.eef_name == env.mj_model.site(site).name
    finally:
        ref.close()

    step = jax.jit(env.step)
    state = jax.jit(env.reset)(init_index)
    eef, obj = [], []
    t0 = time.perf_counter()
    for a in actions:
        state = step(state, a.astype(np.float32))
        eef.append(np.asarray(state.data.site_xpos[site]))
        obj.append(np.asarray(state.data.xpos)[list(bodies.values())])
    ours_seconds = time.perf_counter() - t0
    eef_err = np.linalg.norm(np.array(eef) - np.array(ref_eef), axis=-1)
    obj_err = np.linalg.norm(np.array(obj) - np.array(ref_obj), axis=-1)  # (steps, objects)
    return {
        "task": env.scene.task.name, "suite": env.scene.task.suite, "steps": n_steps,
        "max_eef_error_m": float(eef_err.max()), "final_eef_error_m": float(eef_err[-1]),
        "max_object_error_m": float(obj_err.max()),
        "final_object_errors_m": {n: float(e) for n, e in zip(bodies, obj_err[-1])},
        "eef_travel_m": float(np.linalg.norm(np.array(ref_eef)[-1] - np.array(ref_eef)[0])),
        "success_ours": bool(np.asarray(env.success(state))), "success_robosuite": ref_success,
        "robosuite_seconds": ref_seconds, "ours_seconds_incl_compile": ours_seconds,
    }
