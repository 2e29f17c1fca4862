"""Projectors into the LLM's width.

- FusedProjector: OpenVLA's fused-backbone projector (fc1 in -> 4*in, GELU, fc2 -> D_llm, GELU,
  fc3 -> D_llm). The Sparse-Fuser feeds it the channel-wise concatenation of the two towers' kept
  tokens (OpenVLA-OFT: of all patches).
- MLPProjector: fc1 in -> D_llm, GELU, fc2 -> D_llm; used for the VL tokens and for proprio.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.gelu import gelu
from svla_jax.models.lora import Dense


class FusedProjector(nn.Module):
    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """[..., in] -> [..., width]."""
        x = gelu(Dense(4 * x.shape[-1], dtype=self.dtype, name="fc1")(x))
        x = gelu(Dense(self.width, dtype=self.dtype, name="fc2")(x))
        return Dense(self.width, dtype=self.dtype, name="fc3")(x)


class MLPProjector(nn.Module):
    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """[..., in] -> [..., width]."""
        x = gelu(Dense(self.width, dtype=self.dtype, name="fc1")(x))
        return Dense(self.width, dtype=self.dtype, name="fc2")(x)


def sparse_fuse(dino_tokens: jax.Array, siglip_tokens: jax.Array) -> jax.Array:
    """Sparse-Fuser input: kept tokens of both towers side by side, [B, n, Dd] + [B, n, Ds] -> [B, n, Dd+Ds]."""
    if dino_tokens.shape[1] != siglip_tokens.shape[1]:
        raise ValueError(f"the Sparse-Fuser pairs tokens one-to-one, but DINOv2 kept {dino_tokens.shape[1]} and "
                         f"SigLIP {siglip_tokens.shape[1]}")
    return jnp.concatenate([dino_tokens, siglip_tokens.astype(dino_tokens.dtype)], axis=-1)
