"""Fidelity of svla_jax.sim against LIBERO's robosuite env: one task per suite, scripted motion.

    python -m bench.sim_fidelity --steps 100 --out sim_fidelity.json

Solver settings of the MJX env (robosuite keeps the scene's own): `--solver default|fast|safe` (Env's
SOLVER_PRESETS), and `--iterations`, `--ls-iterations`, `--tolerance` overriding the preset; each of
the three takes a comma list, and every combination is compared against one robosuite rollout per
suite (the sweep behind docs/SIM.md's "Solver settings"):

    python -m bench.sim_fidelity --steps 100 --suites spatial --iterations 100,20,10,5,2
"""
from __future__ import annotations

import argparse
import itertools
import json
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")


def number_list(kind):
    """argparse type: a comma list of `kind` values."""
    return lambda text: [kind(v) for v in text.split(",")]


def solver_grid(args) -> list[dict]:
    """Env solver kwargs for every combination of the --iterations / --ls-iterations / --tolerance lists."""
    keys = ("solver_iterations", "ls_iterations", "tolerance")
    lists = [args.iterations or [None], args.ls_iterations or [None], args.tolerance or [None]]
    return [dict(solver=args.solver, **dict(zip(keys, combo))) for combo in itertools.product(*lists)]


def add_solver_args(parser) -> None:
    parser.add_argument("--solver", default="default", help="Env solver preset (svla_jax.sim.env.SOLVER_PRESETS)")
    parser.add_argument("--iterations", type=number_list(int), default=None,
                        help="solver iteration cap(s), comma list (default: the preset's / scene's)")
    parser.add_argument("--ls-iterations", type=number_list(int), default=None, help="line-search iteration cap(s)")
    parser.add_argument("--tolerance", type=number_list(float), default=None, help="solver tolerance(s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--suites", nargs="+", default=["spatial", "object", "goal", "10"])
    parser.add_argument("--task-id", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the JSON report here too (rewritten after each result)")
    add_solver_args(parser)
    args = parser.parse_args()

    from svla_jax.sim import load_scene
    from svla_jax.sim.env import Env
    from svla_jax.sim.fidelity import compare_with_robosuite, reference_rollout

    reports = []
    for suite in args.suites:
        scene = load_scene(suite, args.task_id)
        reference = None
        for kwargs in solver_grid(args):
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
