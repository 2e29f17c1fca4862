"""Cross-simulator check of the expert demonstrations: their recorded actions replayed in robosuite's LIBERO.

    python -m bench.sim_replay --data DATA_DIR --suite spatial [--episodes-per-task 2] [--hold-steps 10] [--out F]

Reads the unfiltered demonstrations (`libero_<suite>`, written by `python -m svla_jax.sim.demos --keep-noops`:
every episode ended at its first successful step in MJX, and its episode_metadata names the task and the
initial state), replays each one's actions in LIBERO's own robosuite env on C MuJoCo from the same packaged
initial state after the same 10 wait steps, and counts the episodes whose BDDL goal robosuite also reaches (by
the recorded length plus --hold-steps of holding still). Prints one JSON line per episode and a summary line
per suite: episodes, agreements, the agreement rate, robosuite's success steps against ours.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.sim_replay", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="TFDS data directory holding libero_<suite> (demos --keep-noops)")
    p.add_argument("--suite", required=True)
    p.add_argument("--episodes-per-task", type=int, default=2, help="first N episodes of each task")
    p.add_argument("--hold-steps", type=int, default=10)
    p.add_argument("--out", help="append the JSON lines to this file too")
    args = p.parse_args(argv)

    from svla_jax.data.rlds import locate_dataset, read_episodes
    from svla_jax.sim.demos import dataset_name
    from svla_jax.sim.fidelity import robosuite_replay
    from svla_jax.sim.libero_reference import make_reference_env
    from svla_jax.sim.scene import load_scene
    from svla_jax.sim.tasks import get_task, suite_key

    suite = suite_key(args.suite)
    table = read_episodes(locate_dataset(args.data, dataset_name(suite, keep_noops=True)), with_images=False)
    tasks, inits = table.episode_metadata["task_index"], table.episode_metadata["init_state_index"]
    lines, agreed = [], 0
    for task_id in sorted(set(tasks.tolist())):
        episodes = np.flatnonzero(tasks == task_id)[:args.episodes_per_task]
        scene, env = load_scene(suite, int(task_id)), make_reference_env(get_task(suite, int(task_id)))
        try:
            for e in episodes:
                start, length = int(table.episode_starts[e]), int(table.episode_lengths[e])
                t0 = time.perf_counter()
                result = robosuite_replay(env, scene.init_states[int(inits[e])], table.actions[start:start + length],
                                          hold_steps=args.hold_steps)
                line = {"suite": suite, "task_id": int(task_id), "init_state_index": int(inits[e]),
                        "mjx_success_step": length, "robosuite_success": result["success"],
                        "robosuite_success_step": result["success_step"], "seconds": time.perf_counter() - t0}
                agreed += result["success"]
                lines.append(line)
                print(json.dumps(line), flush=True)
        finally:
            env.close()
    summary = {"suite": suite, "summary": True, "episodes": len(lines), "agree": agreed,
               "agreement": agreed / max(1, len(lines)), "hold_steps": args.hold_steps}
    print(json.dumps(summary), flush=True)
    if args.out:
        with open(args.out, "a") as handle:
            for line in lines + [summary]:
                handle.write(json.dumps(line) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
