"""CLI: statistics of the RAW stored `action` and `observation/state` of RLDS datasets.

    python -m svla_jax.data.stats --data-dir D --datasets libero_spatial_no_noops,libero_goal_no_noops

prints, for the 'train' split of each dataset, one JSON object (mixture names such as libero_4_task_suites expand), one per line:

    {"dataset": ..., "version": ..., "path": ..., "episodes": E, "steps": N,
     "action": {"q01": [7], "q99": [7], "mean": [7], "std": [7]},
     "state":  {"q01": [8], "q99": [8], "mean": [8], "std": [8]}}

The values are those stored, before the gripper transform or any normalisation. They come from the
same fingerprint-keyed cache as the pipeline's statistics (computed on first use).
"""
from __future__ import annotations

import argparse
import json
import sys

from svla_jax.data.errors import DataError
from svla_jax.data.mixture import expand_datasets

_PRINTED = ("q01", "q99", "mean", "std")


def raw_statistics_record(summary: dict) -> dict:
    """The printed record of one dataset from a statistics.dataset_statistics result."""
    return {
        "dataset": summary["dataset"],
        "version": summary["version"],
        "path": summary["path"],
        "episodes": summary["episodes"],
        "steps": summary["steps"],
        **{key: {k: summary["raw"][key][k] for k in _PRINTED} for key in ("action", "state")},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m svla_jax.data.stats", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", required=True, help="directory holding <name>/<version>/ datasets")
    parser.add_argument("--datasets", required=True, help="comma-separated dataset or mixture names")
    parser.add_argument("--cache-dir", default=None, help="statistics cache (default $SVLA_JAX_CACHE or ~/.cache/svla_jax)")
    args = parser.parse_args(argv)
    from svla_jax.data.rlds import locate_dataset  # noqa: PLC0415  (TensorFlow after argument parsing)
    from svla_jax.data.statistics import dataset_statistics  # noqa: PLC0415

    try:
        names = expand_datasets([n.strip() for n in args.datasets.split(",") if n.strip()])
        locations = [locate_dataset(args.data_dir, name) for name in names]
        for location in locations:
            summary = dataset_statistics(location, cache_dir=args.cache_dir)
            print(json.dumps(raw_statistics_record(summary)), flush=True)
    except DataError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
