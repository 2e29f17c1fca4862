"""Build the MJX scene cache of LIBERO suites: `python -m svla_jax.sim.build_cache --suite spatial`."""
from __future__ import annotations

import argparse

from tqdm import tqdm

from svla_jax.sim.scene import build_scene, default_cache_dir
from svla_jax.sim.tasks import SUITES, list_tasks, suite_key


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--suite", nargs="+", required=True, help=f"one or more of {', '.join(SUITES)}, or 'all'")
    parser.add_argument("--tasks", type=int, nargs="*", default=None, help="task ids (default: all of the suite)")
    parser.add_argument("--cache-dir", default=None, help=f"default: {default_cache_dir()} ($SVLA_SIM_CACHE)")
    args = parser.parse_args(argv)
    suites = list(SUITES) if args.suite == ["all"] else [suite_key(s) for s in args.suite]
    jobs = [(s, t) for s in suites for t in (args.tasks if args.tasks is not None else range(len(list_tasks(s))))]
    for suite, task_id in tqdm(jobs, desc="building LIBERO scenes", unit="task"):
        build_scene(suite, task_id, args.cache_dir)
    print(f"cached {len(jobs)} task(s) under {args.cache_dir or default_cache_dir()}")


if __name__ == "__main__":
    main()
