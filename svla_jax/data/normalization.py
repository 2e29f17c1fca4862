"""bounds_q99 normalisation of actions and proprio (OpenVLA's NormalizationType.BOUNDS_Q99).

    normalise:    y = clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)   on dims where mask is True,
                  y = x                                                   where mask is False (gripper),
                  y = 0                                                   on dims with min == max;
    un-normalise: x = (y + 1) / 2 (q99 - q01 + 1e-8) + q01                where mask is True, else y.

Actions use the mask of their statistics ([True]*6 + [False]: the gripper, already a 0..1 open
fraction, is not normalised); proprio has no mask (all 8 dims normalised), as in OpenVLA-OFT.
The statistics entries are those of `statistics.py` (OpenVLA's dataset_statistics.json format).
"""
from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

_EPS = 1e-8


@dataclasses.dataclass(frozen=True)
class Bounds:
    """Per-dim normalisation bounds, all float32 / bool [D]."""

    q01: np.ndarray
    q99: np.ndarray
    mask: np.ndarray  # True: normalise this dim
    constant: np.ndarray  # True: min == max in the data, output 0

    @classmethod
    def from_statistics(cls, summary: Mapping) -> "Bounds":
        """From one {"q01", "q99", "min", "max"[, "mask"]} entry (e.g. stats["action"])."""
        q01 = np.asarray(summary["q01"], np.float32)
        return cls(
            q01=q01,
            q99=np.asarray(summary["q99"], np.float32),
            mask=np.asarray(summary.get("mask", [True] * len(q01)), bool),
            constant=np.asarray(summary["min"], np.float32) == np.asarray(summary["max"], np.float32),
        )


def normalize(x: np.ndarray, bounds: Bounds, xp=np) -> np.ndarray:
    """float [..., D] -> float32 [..., D] bounds_q99-normalised. `xp`: the array module (numpy, or
    jax.numpy inside a jitted evaluation)."""
    x = xp.asarray(x, xp.float32)
    scaled = xp.clip(2.0 * (x - bounds.q01) / (bounds.q99 - bounds.q01 + _EPS) - 1.0, -1.0, 1.0)
    y = xp.where(bounds.mask, scaled, x)
    return xp.where(bounds.constant, xp.float32(0.0), y).astype(xp.float32)


def unnormalize(y: np.ndarray, bounds: Bounds, xp=np) -> np.ndarray:
    """float [..., D] normalised -> float32 [..., D] in data units (exact inverse inside [q01, q99])."""
    y = xp.asarray(y, xp.float32)
    x = 0.5 * (y + 1.0) * (bounds.q99 - bounds.q01 + _EPS) + bounds.q01
    return xp.where(bounds.mask, x, y).astype(xp.float32)
