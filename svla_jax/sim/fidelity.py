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


def reference_rollout(env, n_steps: int, init_index: int = 0) -> dict:
    """robosuite (C MuJoCo, the scene's own solver settings) on `scripted_actions(n_steps)` from init
    state `init_index` of `env`'s task: per-step eef site and object body positions, final success.

    Independent of `env`'s solver settings, so one reference serves several envs of the same task
    (`compare_with_robosuite(..., reference=...)`).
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
    return {"task": env.scene.task.name, "steps": n_steps, "init_index": init_index, "eef": np.array(ref_eef),
            "objects": np.array(ref_obj), "success": ref_success, "seconds": ref_seconds}


def compare_with_robosuite(env, n_steps: int, init_index: int = 0, reference: dict | None = None) -> dict:
    """Roll out `scripted_actions(n_steps)` from init state `init_index` in `env` and in robosuite.

    Returns max end-effector and object position errors (m) over all steps, per-object final errors,
    both success values at the end, wall times, `env.solver` (the MJX solver settings in use) and the
    MJX solver's iteration count (`solver_niter`: max and mean over the control steps of the count in
    each step's last substep). `reference`: a `reference_rollout` of the same task, steps and init
    state, to skip re-running robosuite.
    """
    if reference is None:
        reference = reference_rollout(env, n_steps, init_index)
    elif (reference["task"], reference["steps"], reference["init_index"]) != (env.scene.task.name, n_steps, init_index):
        raise ValueError(f"reference is for {reference['task']} ({reference['steps']} steps from init state "
                         f"{reference['init_index']}), not {env.scene.task.name} ({n_steps} from {init_index})")
    actions = scripted_actions(n_steps)
    site, bodies = env.robot.eef_site, env.meta["object_body_ids"]
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(init_index)
    eef, obj, niter = [], [], []
    t0 = time.perf_counter()
    for a in actions:
        state = step(state, a.astype(np.float32))
        eef.append(np.asarray(state.data.site_xpos[site]))
        obj.append(np.asarray(state.data.xpos)[list(bodies.values())])
        niter.append(int(np.max(np.asarray(state.data._impl.solver_niter))))
    ours_seconds = time.perf_counter() - t0
    eef_err = np.linalg.norm(np.array(eef) - reference["eef"], axis=-1)
    obj_err = np.linalg.norm(np.array(obj) - reference["objects"], axis=-1)  # (steps, objects)
    return {
        "task": env.scene.task.name, "suite": env.scene.task.suite, "steps": n_steps,
        "max_eef_error_m": float(eef_err.max()), "final_eef_error_m": float(eef_err[-1]),
        "max_object_error_m": float(obj_err.max()),
        "final_object_errors_m": {n: float(e) for n, e in zip(bodies, obj_err[-1])},
        "eef_travel_m": float(np.linalg.norm(reference["eef"][-1] - reference["eef"][0])),
        "success_ours": bool(np.asarray(env.success(state))), "success_robosuite": reference["success"],
        "solver": dict(env.solver), "solver_niter_max": int(max(niter)), "solver_niter_mean": float(np.mean(niter)),
        "robosuite_seconds": reference["seconds"], "ours_seconds_incl_compile": ours_seconds,
    }


def robosuite_replay(env_or_task, init_state: np.ndarray, actions: np.ndarray, wait_steps: int = 10,
                     hold_steps: int = 0) -> dict:
    """Replays a recorded action sequence in LIBERO's robosuite env (C MuJoCo) from a packaged initial state:
    `wait_steps` of LIBERO's no-op first, as the demonstrations (svla_jax.sim.demos) and the evaluation do,
    then the actions, then `hold_steps` of holding still (arm command 0, the last gripper command): a success
    that comes a step or two after the recorded one is the same outcome.

    Returns {'success': the BDDL goal held after some step, 'success_step': the first such step (1-based, after
    the wait; -1 if never), 'steps': len(actions)}. `env_or_task`: a reference env (make_reference_env; reused
    across calls) or a tasks.TaskInfo (one is built and closed here).
    """
    own = not hasattr(env_or_task, "step")
    ref = make_reference_env(env_or_task) if own else env_or_task
    try:
        set_reference_state(ref, init_state)
        for _ in range(wait_steps):
            ref.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        first = -1
        actions = np.asarray(actions, np.float64)
        hold = np.zeros((hold_steps, actions.shape[1]))
        hold[:, -1] = actions[-1, -1] if len(actions) else -1.0
        for t, action in enumerate(np.concatenate([actions, hold])):
            ref.step(action)
            if first < 0 and reference_success(ref):
                first = t + 1
    finally:
        if own:
            ref.close()
    return {"success": first > 0, "success_step": first, "steps": int(len(actions))}
