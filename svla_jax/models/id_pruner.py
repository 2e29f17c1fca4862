"""ID-Pruner: instruction-driven pruning of a tower's patches (SPEC section 1).

S = cos-sim(patches [N, Dv], projected text tokens [M, Dv]); padded text columns are -1 (not -inf:
bf16-safe); training adds N(0, noise_std^2) to S.
- LV filtering: score_i = mean_j S_ij; keep the top `num_lv` patches, in ascending spatial order.
- VL mapping: per text token j, softmax_i(S_ij) (temperature 1) weights the patches into one token;
  score_j = mean_i S_ij; keep the top `num_vl` such tokens, in ascending text order.
Selection is hard (top-k, no straight-through). Output: VL tokens [num_vl, Dv], LV tokens [num_lv, Dv].
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.vit import Mlp

PAD_SIMILARITY = -1.0


def topk_sorted(scores: jax.Array, k: int) -> jax.Array:
    """scores [..., N] -> indices [..., k] of the k largest, sorted ascending (keeps spatial order)."""
    if k > scores.shape[-1]:
        raise ValueError(f"cannot keep {k} of {scores.shape[-1]} tokens: lower the token count or the "
                         f"sparsification ratio")
    _, indices = jax.lax.top_k(scores, k)
    return jnp.sort(indices, axis=-1)


def gather_tokens(tokens: jax.Array, indices: jax.Array) -> jax.Array:
    """tokens [B, N, D], indices [B, k] -> [B, k, D]."""
    return jnp.take_along_axis(tokens, indices[..., None], axis=1)


def similarity(patches: jax.Array, text: jax.Array, text_mask: jax.Array) -> jax.Array:
    """patches [B, N, D], text [B, M, D], text_mask bool [B, M] -> cosine similarity S [B, N, M] (fp32)."""
    p = patches.astype(jnp.float32)
    t = text.astype(jnp.float32)
    p = p / jnp.maximum(jnp.linalg.norm(p, axis=-1, keepdims=True), 1e-6)
    t = t / jnp.maximum(jnp.linalg.norm(t, axis=-1, keepdims=True), 1e-6)
    sim = jnp.einsum("bnd,bmd->bnm", p, t)
    return jnp.where(text_mask[:, None, :], sim, PAD_SIMILARITY)


def select(patches: jax.Array, sim: jax.Array, num_lv: int, num_vl: int) -> dict[str, jax.Array]:
    """Hard selection from S [B, N, M]: {'vl_tokens' [B, num_vl, D], 'lv_tokens' [B, num_lv, D],
    'lv_indices' [B, num_lv], 'vl_indices' [B, num_vl]}."""
    lv_indices = topk_sorted(jnp.mean(sim, axis=2), num_lv)
    lv_tokens = gather_tokens(patches, lv_indices)
    vl_indices = topk_sorted(jnp.mean(sim, axis=1), num_vl)
    weights = jax.nn.softmax(jnp.take_along_axis(sim, vl_indices[:, None, :], axis=2), axis=1)  # [B, N, vl]
    vl_tokens = jnp.einsum("bnk,bnd->bkd", weights.astype(patches.dtype), patches)
    return dict(vl_tokens=vl_tokens, lv_tokens=lv_tokens, lv_indices=lv_indices, vl_indices=vl_indices)


class IDPruner(nn.Module):
    """Trainable text projection (MLP text_width -> text_width -> tower width, GELU) + selection."""

    num_lv: int
    num_vl: int
    noise_std: float = 0.1
    dtype: Any = jnp.float32
    bias_after_gemm: bool = False  # vit.TransformerBlock's

    @nn.compact
    def __call__(self, patches: jax.Array, text: jax.Array, text_mask: jax.Array, train: bool = False):
        """patches [B, N, Dv], text (frozen SigLIP text features) [B, M, Dt], text_mask [B, M]."""
        projected = Mlp(text.shape[-1], patches.shape[-1], dtype=self.dtype, bias_after_gemm=self.bias_after_gemm,
                        name="text_proj")(text)
        sim = similarity(patches, projected, text_mask)
        if train and self.noise_std > 0:
            noise = self.noise_std * jax.random.normal(self.make_rng("noise"), sim.shape, sim.dtype)
            sim = jnp.where(text_mask[:, None, :], sim + noise, PAD_SIMILARITY)
        return select(patches, sim, self.num_lv, self.num_vl)
