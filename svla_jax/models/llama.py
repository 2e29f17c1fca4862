"""Llama-2 decoder in HF transformers' layout (`embed_tokens`, `layers_{i}/{self_attn/{q,k,v,o}_proj,
mlp/{gate,up,down}_proj, input_layernorm, post_attention_layernorm}`, `norm`, `lm_head`).

RoPE (rotate-half convention, as HF), RMSNorm, optional grouped KV heads. The decoder takes input
embeddings and a boolean mask from `masks.attention_mask`, since the policy builds its own multimodal
sequence. `remat` rematerialises each layer in the backward pass, keeping what `remat_policy`
(a jax.checkpoint_policies name) saves.

`LlamaConfig.fused_projections` is an inference layout: q/k/v as one `qkv_proj` and gate/up as one
`gate_up_proj` (kernels concatenated along the output axis, as vLLM serves Llama), so a batch-1
forward runs 3 GEMMs per layer instead of 5, each reading one larger weight, and passes 96 fewer
arrays into the jitted call. `fuse_projections` converts merged (adapter-free) weights to it.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.attention import dot_product_attention
from svla_jax.models.lora import NO_LORA, Dense, LoRAConfig


@dataclasses.dataclass(frozen=True)
class LlamaConfig:
    vocab_size: int = 32064
    width: int = 4096
    depth: int = 32
    num_heads: int = 32
    num_kv_heads: int = 32
    mlp_dim: int = 11008
    rope_theta: float = 10000.0
    norm_eps: float = 1e-5
    fused_projections: bool = False  # qkv_proj / gate_up_proj (inference layout; see fuse_projections)

    def __post_init__(self):
        if self.width % self.num_heads or self.num_heads % self.num_kv_heads:
            raise ValueError(f"width {self.width}, num_heads {self.num_heads}, num_kv_heads "
                             f"{self.num_kv_heads}: need width % heads == 0 and heads % kv_heads == 0")

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads


def llama2_7b(vocab_size: int = 32064) -> LlamaConfig:
    """OpenVLA's Llama-2-7B (vocabulary padded to 32064)."""
    return LlamaConfig(vocab_size=vocab_size)


class RMSNorm(nn.Module):
    eps: float = 1e-5
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        weight = self.param("weight", nn.initializers.ones, (x.shape[-1],), jnp.float32)
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return weight.astype(self.dtype) * normed.astype(self.dtype)


def apply_rope(x: jax.Array, positions: jax.Array, theta: float) -> jax.Array:
    """x [B, T, N, H], positions int [B, T] -> x rotated (HF rotate_half convention)."""
    head_dim = x.shape[-1]
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    freqs = positions.astype(jnp.float32)[..., None] * inv_freq  # [B, T, H/2]
    angles = jnp.concatenate([freqs, freqs], axis=-1)[:, :, None, :]
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    rotated = jnp.concatenate([-x2, x1], axis=-1)
    return (x.astype(jnp.float32) * jnp.cos(angles) + rotated * jnp.sin(angles)).astype(x.dtype)


class LlamaAttention(nn.Module):
    config: LlamaConfig
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x, mask, positions):
        c = self.config
        batch, length, _ = x.shape
        dense = lambda features, name: Dense(features, use_bias=False, lora=self.lora, dtype=self.dtype, name=name)
        q_width, kv_width = c.num_heads * c.head_dim, c.num_kv_heads * c.head_dim
        if c.fused_projections:
            qkv = dense(q_width + 2 * kv_width, "qkv_proj")(x)
            q, k, v = jnp.split(qkv, [q_width, q_width + kv_width], axis=-1)
        else:
            q, k, v = (dense(q_width, "q_proj")(x), dense(kv_width, "k_proj")(x), dense(kv_width, "v_proj")(x))
        q = q.reshape(batch, length, c.num_heads, c.head_dim)
        k = k.reshape(batch, length, c.num_kv_heads, c.head_dim)
        v = v.reshape(batch, length, c.num_kv_heads, c.head_dim)
        q, k = apply_rope(q, positions, c.rope_theta), apply_rope(k, positions, c.rope_theta)
        out = dot_product_attention(q, k, v, mask, self.attention_impl)
        return dense(c.width, "o_proj")(out.reshape(batch, length, c.num_heads * c.head_dim))


class LlamaMLP(nn.Module):
    config: LlamaConfig
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        dense = lambda features, name: Dense(features, use_bias=False, lora=self.lora, dtype=self.dtype, name=name)
        if self.config.fused_projections:
            gate, up = jnp.split(dense(2 * self.config.mlp_dim, "gate_up_proj")(x), 2, axis=-1)
        else:
            gate = dense(self.config.mlp_dim, "gate_proj")(x)
            up = dense(self.config.mlp_dim, "up_proj")(x)
        return dense(self.config.width, "down_proj")(nn.silu(gate) * up)


class LlamaLayer(nn.Module):
    config: LlamaConfig
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32
    attention_impl: str | None = None

    @nn.compact
    def __call__(self, x, mask, positions):
        c = self.config
        attn = LlamaAttention(c, self.lora, self.dtype, self.attention_impl, name="self_attn")
        x = x + attn(RMSNorm(c.norm_eps, self.dtype, name="input_layernorm")(x), mask, positions)
        mlp = LlamaMLP(c, self.lora, self.dtype, name="mlp")
        return x + mlp(RMSNorm(c.norm_eps, self.dtype, name="post_attention_layernorm")(x))


class Llama(nn.Module):
    config: LlamaConfig
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32
    attention_impl: str | None = None
    remat: bool = False
    remat_policy: str = "nothing_saveable"  # a name in jax.checkpoint_policies

    def setup(self):
        c = self.config
        layer = LlamaLayer
        if self.remat:
            policy = getattr(jax.checkpoint_policies, self.remat_policy, None)
            if policy is None or not callable(policy):
                raise ValueError(f"remat_policy {self.remat_policy!r} is not in jax.checkpoint_policies; try "
                                 "'nothing_saveable', 'dots_saveable' or 'dots_with_no_batch_dims_saveable'")
            layer = nn.remat(LlamaLayer, policy=policy)
        self.embed_tokens = nn.Embed(c.vocab_size, c.width, embedding_init=nn.initializers.normal(0.02))
        self.layers = [layer(c, self.lora, self.dtype, self.attention_impl) for _ in range(c.depth)]
        self.norm = RMSNorm(c.norm_eps, self.dtype)
        self.lm_head = Dense(c.vocab_size, use_bias=False, lora=self.lora, dtype=self.dtype)

    def embed(self, token_ids: jax.Array) -> jax.Array:
        """int [B, T] -> [B, T, D] in the compute dtype."""
        return self.embed_tokens(token_ids).astype(self.dtype)

    def __call__(self, inputs_embeds: jax.Array, mask: jax.Array, positions: jax.Array) -> jax.Array:
        """inputs_embeds [B, T, D], mask bool [B, 1, T, T], positions int [B, T] -> final hidden [B, T, D]."""
        x = inputs_embeds.astype(self.dtype)
        for layer in self.layers:
            x = layer(x, mask, positions)
        hidden = self.norm(x)
        if self.is_initializing():  # create the embedding and LM head too, so the tree matches checkpoints
            self.embed(jnp.zeros((1, 1), jnp.int32))
            self.logits(hidden)
        return hidden

    def logits(self, hidden: jax.Array) -> jax.Array:
        """[B, T, D] -> [B, T, vocab]."""
        return self.lm_head(hidden)


# fused name -> the separate projections it concatenates, in output order
FUSED_PROJECTIONS = {("self_attn", "qkv_proj"): ("q_proj", "k_proj", "v_proj"),
                     ("mlp", "gate_up_proj"): ("gate_proj", "up_proj")}


def fuse_projections(llm_params: Any) -> dict:
    """Llama params (separate q/k/v, gate/up) -> the `fused_projections=True` layout.

    Each `kernel` [in, out_i] (and an int8 `kernel_scale` [out_i], see quantize.py) is concatenated
    along the output axis. Adapters must be merged first (`lora.merge_lora`): an adapter on q_proj is
    not an adapter on the fused matrix.
    """
    layers = {}
    for name, layer in dict(llm_params).items():
        if not name.startswith("layers_"):
            layers[name] = layer
            continue
        layer = {block: dict(sub) for block, sub in dict(layer).items()}
        for (block, fused), parts in FUSED_PROJECTIONS.items():
            if fused in layer[block]:
                raise ValueError(f"llm/{name}/{block} is already fused ({fused}); pass the separate layout")
            leaves = [dict(layer[block].pop(part)) for part in parts]
            if any(key.startswith("lora_") for leaf in leaves for key in leaf):
                raise ValueError(f"llm/{name}/{block} carries LoRA adapters: call lora.merge_lora(params, lora) "
                                 "before fuse_projections")
            layer[block][fused] = {key: jnp.concatenate([leaf[key] for leaf in leaves], axis=-1)
                                   for key in leaves[0]}
        layers[name] = layer
    return layers
