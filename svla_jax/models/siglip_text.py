"""SigLIP text tower (HF SiglipTextModel, so400m-patch14-384: 27 layers, width 1152).

Reuses the ViT's TransformerBlock (fused qkv; the port fuses HF's q/k/v). Frozen in SemanticVLA:
the ID-Pruner reads its per-token outputs (after the final LayerNorm).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.layer_norm import LayerNorm
from svla_jax.models.lora import Dense
from svla_jax.models.vit import TransformerBlock


@dataclasses.dataclass(frozen=True)
class TextConfig:
    vocab_size: int = 32000
    max_len: int = 64
    width: int = 1152
    depth: int = 27
    num_heads: int = 16
    mlp_dim: int = 4304
    projection_dim: int = 1152
    norm_eps: float = 1e-6


def siglip_so400m_text() -> TextConfig:
    return TextConfig()


class SiglipTextTower(nn.Module):
    config: TextConfig
    dtype: Any = jnp.float32
    attention_impl: str | None = None
    bias_after_gemm: bool = False  # vit.TransformerBlock's

    @nn.compact
    def __call__(self, tokens: jax.Array, mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        """tokens int [B, M], mask bool [B, M] (True = real token) ->
        (per-token features [B, M, D] after the final LayerNorm, pooled [B, P] = head(last token))."""
        c = self.config
        if tokens.shape[1] > c.max_len:
            raise ValueError(f"text of {tokens.shape[1]} tokens exceeds the tower's max_len {c.max_len}")
        if jnp.issubdtype(tokens.dtype, jnp.floating):
            raise TypeError(f"text tokens must be integer ids, got {tokens.dtype}")
        embed = nn.Embed(c.vocab_size, c.width, name="token_embedding")
        pos = self.param("position_embedding", nn.initializers.normal(0.02), (c.max_len, c.width), jnp.float32)
        x = (embed(tokens) + pos[: tokens.shape[1]]).astype(self.dtype)
        attn_mask = None if mask is None else mask[:, None, None, :].astype(bool)
        for i in range(c.depth):
            x = TransformerBlock(c.num_heads, c.mlp_dim, gelu_approximate=True, norm_eps=c.norm_eps,
                                 dtype=self.dtype, attention_impl=self.attention_impl,
                                 bias_after_gemm=self.bias_after_gemm, name=f"layers_{i}")(
                                     x, mask=attn_mask)
        x = LayerNorm(epsilon=c.norm_eps, dtype=self.dtype, name="final_layer_norm")(x)
        pooled = Dense(c.projection_dim, dtype=self.dtype, name="head")(x[:, -1])
        return x, pooled
