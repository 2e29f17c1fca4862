"""Fidelity of svla_jax.sim against LIBERO's robosuite env: one task per suite, scripted motion.

    python -m bench.sim_fidelity --steps 100 --out sim_fidelity.json
"""
from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--suites", nargs="+", default=["spatial", "object", "goal", "10"])
    parser.add_argument("--task-id", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the JSON report here too")
    args = parser.parse_args()

    from svla_jax.sim import make_env
    from svla_jax.sim.fidelity import compare_with_robosuite

    reports = []
    for suite in args.suites:
        report = compare_with_robosuite(make_env(suite, args.task_id), args.steps)
        reports.append(report)
        print(json.dumps(report), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(reports, f, indent=1)


if __name__ == "__main__":
    main()
