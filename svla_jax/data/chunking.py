"""K-step action chunks: the actions at t .. t+K-1, padded with the episode's last action at its end."""
from __future__ import annotations

import numpy as np


def chunk_rows(rows: np.ndarray, episode_last_rows: np.ndarray, chunk_size: int) -> np.ndarray:
    """Rows of the K actions of each sample's chunk.

    Args:
      rows: int [B] table row of each sample's step t.
      episode_last_rows: int [B] table row of the last step of that sample's episode.
      chunk_size: K.
    Returns:
      int64 [B, K]: min(t + k, last) for k in 0..K-1.
    """
    rows = np.asarray(rows, np.int64)
    offsets = np.arange(chunk_size, dtype=np.int64)
    return np.minimum(rows[:, None] + offsets[None, :], np.asarray(episode_last_rows, np.int64)[:, None])
