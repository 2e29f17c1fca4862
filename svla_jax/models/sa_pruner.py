"""SA-Pruner: spatial aggregation tokens with FiLM instruction conditioning (SPEC section 1).

`num_agg` learnable tokens (init N(0, 1), no positional embedding) are appended after every other
token of the tower and attend with them in every block; FiLM in every block modulates the residual
stream between attention and MLP with (gamma, beta) = (scale(l), shift(l)), l = mean of the LLM's
input embeddings of the prompt. Only the aggregation tokens leave the tower.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.lora import Dense


class FiLM(nn.Module):
    """cond [B, D_llm] -> (gamma [B, D], beta [B, D]). x * (1 + gamma) + beta is applied by the block."""

    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, cond: jax.Array) -> tuple[jax.Array, jax.Array]:
        gamma = Dense(self.width, dtype=self.dtype, name="scale")(cond)
        beta = Dense(self.width, dtype=self.dtype, name="shift")(cond)
        return gamma, beta


def apply_film(x: jax.Array, gamma: jax.Array, beta: jax.Array) -> jax.Array:
    """x [B, T, D], gamma/beta [B, D] -> x * (1 + gamma) + beta."""
    return x * (1 + gamma[:, None, :].astype(x.dtype)) + beta[:, None, :].astype(x.dtype)


class SAPruner(nn.Module):
    num_agg: int
    width: int
    depth: int  # one FiLM per tower block
    use_film: bool = True
    dtype: Any = jnp.float32

    def setup(self):
        self.agg_tokens = self.param("agg_tokens", nn.initializers.normal(1.0), (1, self.num_agg, self.width),
                                     jnp.float32)
        if self.use_film:
            self.film = [FiLM(self.width, self.dtype) for _ in range(self.depth)]

    def append(self, tokens: jax.Array) -> jax.Array:
        """[B, T, D] -> [B, T + num_agg, D]."""
        agg = jnp.broadcast_to(self.agg_tokens, (tokens.shape[0], self.num_agg, self.width)).astype(tokens.dtype)
        return jnp.concatenate([tokens, agg], axis=1)

    def film_params(self, block: int, cond: jax.Array) -> tuple[jax.Array, jax.Array] | None:
        return self.film[block](cond) if self.use_film else None

    def extract(self, tokens: jax.Array) -> jax.Array:
        """[B, T + num_agg, D] -> aggregation tokens [B, num_agg, D]."""
        return tokens[:, -self.num_agg:]
