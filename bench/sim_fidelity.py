"""Fidelity of svla_jax.sim against LIBERO's robosuite env: one task per suite, scripted motion.

    python -m bench.sim_fidelity --steps 100 --out sim_fidelity.json

Solver settings of the MJX env (robosuite keeps the scene's own): `--solver default|fast|safe` (Env's
SOLVER_PRESETS), and `--iterations`, `--ls-iterations`, `--tolerance` overriding the preset; each
takes a comma list (bench/solver_sweep.py), and every combination is compared against one robosuite
rollout per suite (the sweep behind docs/SIM.md's "Solver settings"):

    python -m bench.sim_fidelity --steps 100 --suites spatial --iterations 100,20,10,5,2
"""
from __future__ import annotations

import argparse
import json

from bench.solver_sweep import add_solver_args, solver_grid
from svla_jax.sim import cpu_flags  # imports jax but starts no backend

cpu_flags.apply()  # MJX on the CPU, before JAX starts a backend


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--suites", nargs="+", default=["spatial", "object", "goal", "10"])
    parser.add_argument("--task-id", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the JSON report here too (rewritten after each result)")
    add_solver_args(parser)
    args = parser.parse_args()
    solvers = solver_grid(parser, args)

    from svla_jax.sim import load_scene
    from svla_jax.sim.env import Env
    from svla_jax.sim.fidelity import compare_with_robosuite, reference_rollout

    reports = []
    for suite in args.suites:
        scene = load_scene(suite, args.task_id)
        reference = None
        for kwargs in solvers:
            env = Env(scene, image_size=256, **kwargs)
            if reference is None:
                reference = reference_rollout(env, args.steps)
            report = compare_with_robosuite(env, args.steps, reference=reference)
            reports.append(report)
            print(json.dumps(report), flush=True)
            if args.out:
                with open(args.out, "w") as f:
                    json.dump(reports, f, indent=1)


if __name__ == "__main__":
    main()
