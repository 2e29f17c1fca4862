"""LIBERO's gripper convention, at load time and at execution time (SPEC sections 3 and 4).

LIBERO stores the gripper action as -1 (open) .. +1 (close). At load time OpenVLA clips it to [0, 1] and
inverts it, so the policy predicts an "open fraction": 1 = open, 0 = closed. At execution the policy's
value g becomes LIBERO's command again: 2g - 1, sign, times -1.
"""
from __future__ import annotations

import numpy as np


def gripper_to_open_fraction(actions: np.ndarray) -> np.ndarray:
    """float [..., 7] stored actions -> copy with the last dim 1 - clip(g, 0, 1) (1 = open)."""
    out = np.array(actions, dtype=np.float32, copy=True)
    out[..., -1] = 1.0 - np.clip(out[..., -1], 0.0, 1.0)
    return out


def open_fraction_to_gripper_command(open_fraction: np.ndarray, xp=np) -> np.ndarray:
    """float [...] policy gripper values (1 = open) -> LIBERO commands -1 (open) / +1 (close).

    -sign(2g - 1); g = 0.5 exactly maps to 0 (no change), as np.sign does in OpenVLA's eval.
    `xp`: the array module (numpy, or jax.numpy inside a jitted evaluation).
    """
    return -xp.sign(2.0 * xp.asarray(open_fraction, xp.float32) - 1.0)
