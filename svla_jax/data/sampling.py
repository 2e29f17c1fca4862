"""Which steps a batch holds: index-based sampling, a pure function of (seed, step, process).

The batch of training step s on process p is drawn from a numpy Generator seeded by
SeedSequence([seed, s, p]): first the dataset of each sample (by the mixture probabilities), then a
uniformly random step of that dataset (among the steps of p's shard), then the augmentation draws.
Nothing depends on earlier steps, so an iterator created at step s yields exactly what an
uninterrupted one yields from step s, and two iterators with the same seed agree. Sampling is i.i.d.
with replacement, like OpenVLA's shuffled, repeated, interleaved datasets (there are no epochs).
"""
from __future__ import annotations

import dataclasses

import numpy as np


def step_generator(seed: int, step: int, process_index: int) -> np.random.Generator:
    """The Generator of one (seed, step, process); independent streams for distinct triples."""
    if seed < 0 or step < 0 or process_index < 0:
        raise ValueError(f"seed, step and process index must be >= 0, got {seed}, {step}, {process_index}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, step, process_index])))


@dataclasses.dataclass(frozen=True)
class SamplePlan:
    """The steps of one host-local batch of B samples: dataset [B] int64 and row within it [B] int64."""

    dataset: np.ndarray
    row: np.ndarray


def draw_plan(rng: np.random.Generator, probabilities: np.ndarray, num_rows: np.ndarray, batch: int) -> SamplePlan:
    """B datasets by `probabilities` [D], then a uniform row of each among `num_rows` [D]."""
    dataset = rng.choice(len(probabilities), size=batch, p=probabilities).astype(np.int64)
    uniform = rng.random(batch)
    row = np.minimum((uniform * num_rows[dataset]).astype(np.int64), num_rows[dataset] - 1)
    return SamplePlan(dataset=dataset, row=row)
