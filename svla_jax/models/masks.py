"""LLM attention masks: causal, causal with a bidirectional action block, fully bidirectional.

- 'causal': every token sees itself and what precedes it.
- 'hybrid' (SemanticVLA): causal, except that the tokens from `block_start` on (the action
  placeholders and EOS) see one another in both directions; the prefix never sees them.
- 'bidirectional' (OpenVLA-OFT): every token sees every token.
Padding (valid == False) is never attended to. True = may attend.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

MODES = ("causal", "hybrid", "bidirectional")


def attention_mask(valid: jax.Array, mode: str, block_start: int | None = None) -> jax.Array:
    """valid bool [B, T] -> mask bool [B, 1, T, T] (query rows, key columns)."""
    if mode not in MODES:
        raise ValueError(f"attention mode {mode!r} is not one of {MODES}")
    length = valid.shape[1]
    query = jnp.arange(length)[:, None]
    key = jnp.arange(length)[None, :]
    if mode == "bidirectional":
        structure = jnp.ones((length, length), bool)
    else:
        structure = key <= query
        if mode == "hybrid":
            if block_start is None:
                raise ValueError("the hybrid mask needs block_start, the index of the first action token")
            structure = structure | ((query >= block_start) & (key >= block_start))
    return structure[None, None] & valid[:, None, None, :].astype(bool)


def positions_from_valid(valid: jax.Array) -> jax.Array:
    """RoPE positions that skip padding, so a padded sequence equals its unpadded self: [B, T] int32."""
    return jnp.maximum(jnp.cumsum(valid.astype(jnp.int32), axis=1) - 1, 0)
