"""Dense-Fuser: patch-level exchange between the DINOv2 and SigLIP towers at chosen block pairs.

At each fusion point the two towers' patch tokens are concatenated channel-wise ([N, Dd + Ds]);
for each tower an MLP (Dd+Ds -> Dd+Ds, GELU, -> its own width) is added residually to that tower's
patch tokens only (class, register and aggregation tokens are untouched).
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.vit import Mlp


class DenseFusion(nn.Module):
    dtype: Any = jnp.float32
    bias_after_gemm: bool = False  # vit.TransformerBlock's

    @nn.compact
    def __call__(self, dino_patches: jax.Array, siglip_patches: jax.Array) -> tuple[jax.Array, jax.Array]:
        """dino_patches [B, N, Dd], siglip_patches [B, N, Ds] -> the same shapes, fused."""
        both = jnp.concatenate([dino_patches, siglip_patches.astype(dino_patches.dtype)], axis=-1)
        wide = both.shape[-1]
        mlp = lambda out, name: Mlp(wide, out, dtype=self.dtype, bias_after_gemm=self.bias_after_gemm, name=name)
        dino_delta = mlp(dino_patches.shape[-1], "dino")(both)
        siglip_delta = mlp(siglip_patches.shape[-1], "siglip")(both)
        return dino_patches + dino_delta, siglip_patches + siglip_delta
