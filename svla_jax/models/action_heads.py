"""Action heads on the LLM's hidden states of the action placeholders.

MLPResNet (OpenVLA-OFT's): LN -> fc1 -> ReLU -> blocks x [LN, Linear, ReLU, + residual] -> LN -> fc2.
- 'sa_coupler' (SemanticVLA): three MLPResNets, translation (3), rotation (3), gripper (1); each sees
  all placeholder tokens of its step concatenated ([tokens_per_step * D]).
- 'single' (OpenVLA-OFT, SA-Coupler off): one MLPResNet from the step's tokens to all 7 dims.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.layer_norm import LayerNorm
from svla_jax.models.lora import Dense

HEAD_KINDS = ("sa_coupler", "single")
SA_COUPLER_SPLIT = (("trans", 3), ("rot", 3), ("grip", 1))


class ResidualBlock(nn.Module):
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        h = LayerNorm(dtype=self.dtype, epsilon=1e-5, name="ln")(x)
        return x + nn.relu(Dense(x.shape[-1], dtype=self.dtype, name="fc")(h))


class MLPResNet(nn.Module):
    hidden: int
    out: int
    num_blocks: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = LayerNorm(dtype=self.dtype, epsilon=1e-5, name="layer_norm1")(x)
        x = nn.relu(Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        for i in range(self.num_blocks):
            x = ResidualBlock(self.dtype, name=f"mlp_resnet_blocks_{i}")(x)
        x = LayerNorm(dtype=self.dtype, epsilon=1e-5, name="layer_norm2")(x)
        return Dense(self.out, dtype=self.dtype, name="fc2")(x)


class ActionHead(nn.Module):
    kind: str
    action_dim: int = 7
    hidden: int = 4096
    num_blocks: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, step_tokens: jax.Array) -> jax.Array:
        """step_tokens [B, K, tokens_per_step * D] -> actions [B, K, action_dim] (fp32)."""
        if self.kind == "sa_coupler":
            if sum(d for _, d in SA_COUPLER_SPLIT) != self.action_dim:
                raise ValueError(f"the SA-Coupler heads produce 7 dims, not action_dim={self.action_dim}")
            parts = [MLPResNet(self.hidden, dims, self.num_blocks, self.dtype, name=name)(step_tokens)
                     for name, dims in SA_COUPLER_SPLIT]
            actions = jnp.concatenate(parts, axis=-1)
        elif self.kind == "single":
            actions = MLPResNet(self.hidden, self.action_dim, self.num_blocks, self.dtype, name="model")(step_tokens)
        else:
            raise ValueError(f"action head {self.kind!r} is not one of {HEAD_KINDS}")
        return actions.astype(jnp.float32)


def l1_loss(predicted: jax.Array, target: jax.Array) -> jax.Array:
    """Mean absolute error over [B, K, 7] normalised actions."""
    if predicted.shape != target.shape:
        raise ValueError(f"predicted actions {predicted.shape} and targets {target.shape} differ in shape")
    return jnp.mean(jnp.abs(predicted - target.astype(predicted.dtype)))
