"""Command-line solver sweeps shared by bench/sim_fidelity.py and bench/sim_speed.py.

`--solver` (Env's SOLVER_PRESETS) and `--iterations`, `--ls-iterations`, `--tolerance`, `--jacobian`,
`--sleep`, `--ccd-iterations` (overriding the preset) each take a comma list; `solver_grid(args)` gives Env
keyword arguments for every combination.
"""
from __future__ import annotations

import argparse
import itertools


def comma_list(kind):
    """argparse type: a comma list of `kind` values."""
    return lambda text: [kind(v) for v in text.split(",")]


def add_solver_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--solver", type=comma_list(str), default=["default"],
                        help="Env solver preset(s), comma list (svla_jax.sim.env.SOLVER_PRESETS)")
    parser.add_argument("--iterations", type=comma_list(int), default=None,
                        help="solver iteration cap(s), comma list (default: the preset's / scene's)")
    parser.add_argument("--ls-iterations", type=comma_list(int), default=None, help="line-search iteration cap(s)")
    parser.add_argument("--tolerance", type=comma_list(float), default=None, help="solver tolerance(s)")
    parser.add_argument("--jacobian", type=comma_list(str), default=None,
                        help="constraint Jacobian layout(s): auto, dense, sparse (svla_jax.sim.env.JACOBIAN_LAYOUTS)")
    parser.add_argument("--sleep", type=comma_list(str), default=None,
                        help="MuJoCo island sleeping, comma list of off/on (default: the scene's, off in LIBERO)")
    parser.add_argument("--ccd-iterations", type=comma_list(int), default=None,
                        help="GJK/EPA iteration cap(s) in convex collision, comma list (default: the scene's, 35)")


def solver_grid(parser: argparse.ArgumentParser, args) -> list[dict]:
    """Env solver kwargs for every (preset, iterations, ls_iterations, tolerance, jacobian, sleep, ccd_iterations)
    combination."""
    from svla_jax.sim.env import JACOBIAN_LAYOUTS, SOLVER_PRESETS

    if not set(args.solver) <= set(SOLVER_PRESETS):
        parser.error(f"--solver: each of {','.join(args.solver)!r} must be one of {tuple(SOLVER_PRESETS)}")
    jacobians = args.jacobian or [None]
    if not set(jacobians) <= set(JACOBIAN_LAYOUTS) | {None}:
        parser.error(f"--jacobian: each of {','.join(jacobians)!r} must be one of {tuple(JACOBIAN_LAYOUTS)}")
    sleeps = args.sleep or [None]
    if not set(sleeps) <= {"on", "off", None}:
        parser.error(f"--sleep: each of {','.join(sleeps)!r} must be on or off")
    sleeps = [None if value is None else value == "on" for value in sleeps]
    lists = [args.iterations or [None], args.ls_iterations or [None], args.tolerance or [None], jacobians, sleeps,
             args.ccd_iterations or [None]]
    return [{"solver": preset, "solver_iterations": it, "ls_iterations": ls, "tolerance": tol, "jacobian": jac,
             "sleep": sleep, "ccd_iterations": ccd}
            for preset in args.solver for it, ls, tol, jac, sleep, ccd in itertools.product(*lists)]
