"""Per-dataset statistics of actions and proprio: computed once, cached by dataset fingerprint, saved with runs.

Two kinds, from one pass over a dataset's actions and states:

- raw: mean / std / min / max / q01 / q99 of the stored `action` [7] and `observation/state` [8]
  (what `python -m svla_jax.data.stats` prints);
- normalisation: OpenVLA's `dataset_statistics.json` entry, what bounds_q99 normalisation uses and
  what is stored with checkpoints:

      {"action":  {"mean", "std", "max", "min", "q01", "q99": [7], "mask": [True]*6 + [False]},
       "proprio": {"mean", "std", "max", "min", "q01", "q99": [8]},
       "num_transitions": N, "num_trajectories": E}

  The action statistics are of the actions AFTER the gripper transform (`gripper.py`), as OpenVLA
  computes them; mask False on the gripper, which is not normalised. q01 / q99 are np.quantile with
  linear interpolation; std is the population std.

`dataset_statistics(location)` returns both, from a JSON cache `<cache_dir>/<name>-<version>-<fp>.json`
where fp is a fingerprint of the dataset files (metadata contents, shard names and sizes, and the first
and last 64 KiB of every shard), so a rewritten dataset is never served stale statistics.
`save_statistics` / `load_statistics` write / read `dataset_statistics.json` in a directory
(a checkpoint), in OpenVLA's format: a checkpoint ported from OpenVLA-OFT loads as is.
"""
from __future__ import annotations

import hashlib
import json
import os
import pathlib
from typing import Mapping

import numpy as np

from svla_jax.atomic_file import atomic_path
from svla_jax.data.errors import StatisticsError
from svla_jax.data.step_dims import ACTION_DIM, STATE_DIM
from svla_jax.data.gripper import gripper_to_open_fraction

STATISTICS_FILE = "dataset_statistics.json"
_CACHE_FORMAT = 1  # bump when the cached content changes meaning
_SUMMARY_KEYS = ("mean", "std", "max", "min", "q01", "q99")
_FINGERPRINT_BYTES = 64 * 1024


def summarize(values: np.ndarray) -> dict[str, list[float]]:
    """mean, std, max, min, q01, q99 over axis 0 of float [N, D], as lists of D floats."""
    x = np.asarray(values, np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise StatisticsError(f"statistics need a non-empty [N, D] array, got shape {x.shape}")
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "max": x.max(0).tolist(),
        "min": x.min(0).tolist(),
        "q01": np.quantile(x, 0.01, axis=0).tolist(),
        "q99": np.quantile(x, 0.99, axis=0).tolist(),
    }


def action_normalization_mask() -> list[bool]:
    """[7]: True on the 6 arm dims (bounds_q99-normalised), False on the gripper (left as is)."""
    return [True] * (ACTION_DIM - 1) + [False]


def normalization_statistics(raw_actions: np.ndarray, states: np.ndarray, num_episodes: int) -> dict:
    """OpenVLA's dataset_statistics entry from stored actions [N, 7] and states [N, 8]."""
    return {
        "action": {**summarize(gripper_to_open_fraction(raw_actions)), "mask": action_normalization_mask()},
        "proprio": summarize(states),
        "num_transitions": int(len(raw_actions)),
        "num_trajectories": int(num_episodes),
    }


def check_statistics_entry(entry: Mapping, dataset: str) -> None:
    """Raise StatisticsError unless `entry` is a well-formed normalisation entry for `dataset`."""
    for key, dim in (("action", ACTION_DIM), ("proprio", STATE_DIM)):
        if key not in entry:
            raise StatisticsError(f"statistics of {dataset!r} lack '{key}'; they have {sorted(entry)}")
        for field in _SUMMARY_KEYS:
            values = entry[key].get(field)
            if values is None or len(values) != dim:
                raise StatisticsError(
                    f"statistics of {dataset!r}: '{key}/{field}' should be {dim} numbers, got {values!r}"
                )
    if len(entry["action"].get("mask", action_normalization_mask())) != ACTION_DIM:
        raise StatisticsError(f"statistics of {dataset!r}: 'action/mask' should be {ACTION_DIM} booleans")


def dataset_fingerprint(dataset_dir: str | os.PathLike) -> str:
    """sha256 hex of a dataset directory's metadata, shard names and sizes, and shard heads and tails."""
    root = pathlib.Path(dataset_dir)
    digest = hashlib.sha256(f"svla-stats-{_CACHE_FORMAT}".encode())
    for path in sorted(root.iterdir()):
        if not path.is_file() or path.name.startswith("."):
            continue
        size = path.stat().st_size
        digest.update(f"{path.name}\0{size}\0".encode())
        with open(path, "rb") as handle:
            if path.suffix == ".json":
                digest.update(handle.read())
            else:
                digest.update(handle.read(_FINGERPRINT_BYTES))
                if size > _FINGERPRINT_BYTES:
                    handle.seek(max(_FINGERPRINT_BYTES, size - _FINGERPRINT_BYTES))
                    digest.update(handle.read())
    return digest.hexdigest()


def default_cache_dir() -> pathlib.Path:
    """$SVLA_JAX_CACHE/dataset_statistics, else ~/.cache/svla_jax/dataset_statistics."""
    base = os.environ.get("SVLA_JAX_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "svla_jax")
    return pathlib.Path(base) / "dataset_statistics"


def _write_json_atomically(path: pathlib.Path, content: dict) -> None:
    with atomic_path(path) as temp, open(temp, "w") as handle:
        json.dump(content, handle, indent=1)


def dataset_statistics(location, *, cache_dir: str | os.PathLike | None = None, table=None) -> dict:
    """Raw and normalisation statistics of a whole dataset, from the cache or computed (then cached).

    Args:
      location: rlds.DatasetLocation.
      cache_dir: where the JSON cache lives (default `default_cache_dir()`).
      table: an rlds.EpisodeTable holding ALL of the dataset's episodes, to compute from instead of
        reading the files again (pass it only when process_count == 1).
    Returns:
      {"dataset", "version", "path", "fingerprint", "episodes", "steps", "instructions" (sorted, distinct),
       "raw": {"action": summary, "state": summary}, "normalization": OpenVLA entry}
    """
    fingerprint = dataset_fingerprint(location.path)
    cache_path = pathlib.Path(cache_dir or default_cache_dir()) / f"{location.name}-{location.version}-{fingerprint[:16]}.json"
    if cache_path.is_file():
        try:
            cached = json.loads(cache_path.read_text())
        except (OSError, ValueError):
            cached = None  # an unreadable cache entry is recomputed and overwritten below
        if cached is not None and cached.get("fingerprint") == fingerprint:
            return cached
    if table is None:
        from svla_jax.data.rlds import read_episodes  # noqa: PLC0415  (TensorFlow only when reading)

        table = read_episodes(location, with_images=False)
    stats = {
        "dataset": location.name,
        "version": location.version,
        "path": str(location.path),
        "fingerprint": fingerprint,
        "episodes": table.num_episodes,
        "steps": table.num_steps,
        "instructions": sorted(table.instructions),
        "raw": {"action": summarize(table.actions), "state": summarize(table.states)},
        "normalization": normalization_statistics(table.actions, table.states, table.num_episodes),
    }
    _write_json_atomically(cache_path, stats)
    return stats


def save_statistics(statistics: Mapping[str, Mapping], directory: str | os.PathLike) -> pathlib.Path:
    """Write {dataset name: normalisation entry} to `<directory>/dataset_statistics.json`; returns the path."""
    for name, entry in statistics.items():
        check_statistics_entry(entry, name)
    path = pathlib.Path(directory) / STATISTICS_FILE
    _write_json_atomically(path, {name: dict(entry) for name, entry in statistics.items()})
    return path


def load_statistics(directory: str | os.PathLike) -> dict[str, dict]:
    """Read `<directory>/dataset_statistics.json` (ours or OpenVLA-OFT's) -> {dataset name: entry}."""
    path = pathlib.Path(directory) / STATISTICS_FILE
    if not path.is_file():
        raise StatisticsError(f"{path} does not exist; save_statistics(stats, {str(directory)!r}) writes it")
    try:
        statistics = json.loads(path.read_text())
    except ValueError as error:
        raise StatisticsError(f"{path} is not valid JSON: {error}") from error
    for name, entry in statistics.items():
        check_statistics_entry(entry, name)
    return statistics
