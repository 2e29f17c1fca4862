"""The scripted expert in robosuite's LIBERO (C MuJoCo, CPU): success per episode, without MJX.

    python -m bench.expert_robosuite --suite object --tasks 0,1 --init-states 0-5 [--out F]

The same `svla_jax.sim.expert.act` that svla_jax.sim.demos runs vmapped in MJX, here on C MuJoCo's data of
LIBERO's own env, one episode at a time: each from a packaged initial state, 10 wait steps, then the expert
until the BDDL goal holds or the suite's step limit. Episode i of a task draws the perturbations that
svla_jax.sim.demos gives its world i (seed 0), so the two simulators run the same expert episodes. Prints one
JSON line per episode and a summary per task; a quick check of an expert change on the CPU (about 20 ms per
control step after the objects settle).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
import types

import numpy as np


def _indices(spec: str) -> list[int]:
    out = []
    for part in spec.split(","):
        low, _, high = part.partition("-")
        out += list(range(int(low), int(high or low) + 1))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.expert_robosuite", description=__doc__.split("\n")[0])
    p.add_argument("--suite", required=True)
    p.add_argument("--tasks", default="all", help="task ids, e.g. 0,3 or 0-9, or all")
    p.add_argument("--init-states", default="0-5", help="packaged initial states, e.g. 0-5 or 3,17")
    p.add_argument("--seed", type=int, default=0, help="svla_jax.sim.demos' --seed")
    p.add_argument("--out", help="append the JSON lines to this file too")
    args = p.parse_args(argv)

    import jax

    from svla_jax.sim import MAX_STEPS, expert
    from svla_jax.sim.libero_reference import make_reference_env, reference_success, set_reference_state
    from svla_jax.sim.scene import load_scene
    from svla_jax.sim.tasks import get_task, suite_key, suite_tasks

    suite = suite_key(args.suite)
    tasks = [t.task_id for t in suite_tasks(suite)] if args.tasks == "all" else _indices(args.tasks)
    lines = []
    for task_id in tasks:
        scene = load_scene(suite, task_id)
        try:
            plan = expert.plan_task(scene)
        except expert.UnsupportedTaskError as error:
            print(json.dumps({"suite": suite, "task_id": task_id, "skipped": str(error)}), flush=True)
            continue

        @jax.jit
        def step(memory, fields):
            return expert.act(plan, memory, expert.read_scene(plan, types.SimpleNamespace(**fields)))

        keys = jax.random.split(jax.random.fold_in(jax.random.key(args.seed), task_id), scene.init_states.shape[0])
        env = make_reference_env(get_task(suite, task_id))
        data = env.env.sim.data._data
        successes = 0
        try:
            first_init = _indices(args.init_states)[0]
            for init in _indices(args.init_states):
                t0 = time.perf_counter()
                if init != first_init:  # robosuite ends an episode at its horizon: reset first, as LIBERO's eval does
                    with contextlib.redirect_stdout(io.StringIO()):
                        env.reset()
                set_reference_state(env, scene.init_states[init])
                for _ in range(10):
                    env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
                memory, steps, success = expert.init_memory(plan, keys[init]), 0, False
                while steps < MAX_STEPS[suite] and not success:
                    fields = {name: np.array(getattr(data, name)) for name in
                              ("xpos", "xquat", "site_xpos", "site_xmat", "qpos", "geom_xpos", "geom_xmat")}
                    action, memory = step(memory, fields)
                    env.step(np.asarray(action, np.float64))
                    steps += 1
                    success = reference_success(env)
                successes += success
                line = {"suite": suite, "task_id": task_id, "init_state_index": init, "success": bool(success),
                        "steps": steps, "missed_grasps": int(memory.retries), "seconds": time.perf_counter() - t0}
                lines.append(line)
                print(json.dumps(line), flush=True)
        finally:
            env.close()
        print(json.dumps({"suite": suite, "task_id": task_id, "summary": True, "successes": successes,
                          "episodes": len(_indices(args.init_states))}), flush=True)
    if args.out:
        with open(args.out, "a") as handle:
            handle.writelines(json.dumps(line) + "\n" for line in lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
