"""Scaled dot-product attention shared by every transformer in the model.

One place decides the kernel: `implementation=None` lets XLA pick (fused on GPU where it can),
'cudnn' forces cuDNN flash attention (bf16/fp16 on GPU), 'xla' the plain einsum path, and 'auto'
(the configs' default) takes cuDNN on a GPU for bf16/fp16 inputs and None otherwise (on an H100 the
full-size train step runs faster with it and 12 GiB smaller: docs/BENCHMARKS.md, "Train step").
Logits and softmax are computed in fp32 whatever the input dtype.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


IMPLEMENTATIONS = (None, "xla", "cudnn", "auto")


def resolve_implementation(implementation: str | None, dtype) -> str | None:
    """'auto' -> 'cudnn' on a GPU for half-precision inputs, else None; other values unchanged."""
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"attention implementation {implementation!r} is not one of {IMPLEMENTATIONS}")
    if implementation == "auto":
        half = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
        return "cudnn" if half and jax.default_backend() == "gpu" else None
    return implementation


def dot_product_attention(
    query: jax.Array,
    key: jax.Array,
    value: jax.Array,
    mask: jax.Array | None = None,
    implementation: str | None = None,
    kv_length: int | None = None,
) -> jax.Array:
    """query [B, T, N, H], key/value [B, S, K, H] (K divides N: grouped KV heads), mask bool
    broadcastable to [B, N, T, S] (True = attend) -> [B, T, N, H].

    kv_length: keys from this index on are padding (a sequence padded once for the whole tower, see
    `SemanticVLAConfig.sequence_multiple`) and are never attended to; None: all S keys are real.
    """
    if query.shape[2] % key.shape[2]:
        raise ValueError(f"{query.shape[2]} query heads are not a multiple of {key.shape[2]} KV heads")
    if kv_length is not None and not 0 < kv_length <= key.shape[1]:
        raise ValueError(f"kv_length {kv_length} is outside 1..{key.shape[1]} (the key sequence length)")
    real_keys = key.shape[1] if kv_length is None else int(kv_length)
    implementation = resolve_implementation(implementation, query.dtype)
    if implementation == "cudnn":
        # cuDNN's training kernels take only even sequence lengths (jax 0.11; "Unsupported sequence length
        # Q 293, KV 293": DINOv2's 261 tokens + 32 SA-Pruner tokens): pad one query row (dropped after)
        # and one key (masked out)
        length, num_keys = query.shape[1], key.shape[1]
        pad_q, pad_kv = length % 2, num_keys % 2
        if pad_q:
            query = jnp.pad(query, ((0, 0), (0, 1), (0, 0), (0, 0)))
        if pad_kv:
            key, value = (jnp.pad(x, ((0, 0), (0, 1), (0, 0), (0, 0))) for x in (key, value))
        if mask is not None:
            # cuDNN takes an additive bias rather than an arbitrary boolean mask, and only one with the full
            # [T, S] extent (a key-padding mask [B, 1, 1, S] is rejected); batch and heads may stay broadcast.
            mask = jnp.asarray(_with_key_padding(mask, real_keys, num_keys))
            mask = mask.reshape((1,) * (4 - mask.ndim) + mask.shape)
            mask = jnp.broadcast_to(mask, mask.shape[:2] + (length, num_keys))
            mask = jnp.pad(mask, ((0, 0), (0, 0), (0, pad_q), (0, pad_kv)))
            bias = jnp.where(mask, 0.0, jnp.finfo(query.dtype).min / 2).astype(query.dtype)
            out = jax.nn.dot_product_attention(query, key, value, bias=bias, implementation="cudnn")
        elif pad_kv or real_keys < num_keys:  # padding keys excluded by a key length (cuDNN's padding
            # mask: no bias to read)
            kv_lengths = jnp.full((query.shape[0],), real_keys, jnp.int32)
            out = jax.nn.dot_product_attention(query, key, value, key_value_seq_lengths=kv_lengths,
                                               implementation="cudnn")
        else:
            out = jax.nn.dot_product_attention(query, key, value, implementation="cudnn")
        return out[:, :length]
    if real_keys < key.shape[1]:
        mask = _with_key_padding(mask, real_keys, key.shape[1])
    return jax.nn.dot_product_attention(query, key, value, mask=mask, implementation=implementation)


def _with_key_padding(mask: jax.Array | None, real_keys: int, num_keys: int) -> jax.Array | None:
    """mask (or None) AND 'key index < real_keys', broadcastable to [B, N, T, S]; None if nothing is padding."""
    if real_keys >= num_keys:
        return mask
    keep = (jnp.arange(num_keys) < real_keys)[None, None, None, :]
    return keep if mask is None else jnp.logical_and(mask, keep)
