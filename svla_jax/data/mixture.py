"""Dataset mixtures: names that stand for several datasets, and the probability of drawing from each.

`libero_4_task_suites` is the four LIBERO suites (OpenVLA's mixture of that name). A dataset list may
mix plain names and mixture names; mixtures expand in place.

Sampling probabilities (`sampling_probabilities`):
- weights None: proportional to each dataset's number of steps, i.e. every stored step of the mixture
  equally likely (OpenVLA's balanced interleave with equal weights, its setting for LIBERO);
- weights given (one per expanded dataset, >= 0, not all 0): exactly weights / sum(weights).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from svla_jax.data.errors import DataConfigError

LIBERO_SUITES = (
    "libero_spatial_no_noops",
    "libero_object_no_noops",
    "libero_goal_no_noops",
    "libero_10_no_noops",
)
MIXTURES: dict[str, tuple[str, ...]] = {"libero_4_task_suites": LIBERO_SUITES}


def expand_datasets(names: Sequence[str]) -> tuple[str, ...]:
    """Dataset names with mixture names replaced by their members; an error on repeats."""
    expanded: list[str] = []
    for name in names:
        expanded.extend(MIXTURES.get(name, (name,)))
    repeated = sorted({n for n in expanded if expanded.count(n) > 1})
    if repeated:
        raise DataConfigError(f"data.datasets lists {repeated} more than once (after expanding mixtures): {list(names)}")
    if not expanded:
        raise DataConfigError("data.datasets is empty; name at least one dataset or mixture, e.g. 'libero_4_task_suites'")
    return tuple(expanded)


def sampling_probabilities(weights: Sequence[float] | None, num_steps: Sequence[int], names: Sequence[str]) -> np.ndarray:
    """float64 [D] probability of drawing each dataset (see the module docstring)."""
    sizes = np.asarray(num_steps, np.float64)
    if weights is None:
        return sizes / sizes.sum()
    w = np.asarray(weights, np.float64)
    if w.shape != sizes.shape:
        raise DataConfigError(
            f"data.weights has {w.size} entries but data.datasets expands to {len(sizes)}: {list(names)}"
        )
    if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise DataConfigError(f"data.weights must be finite, >= 0 and not all 0, got {list(weights)}")
    return w / w.sum()
