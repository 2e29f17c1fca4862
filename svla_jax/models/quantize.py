"""Weight-only int8 for inference: Dense kernels stored as int8 with one fp32 scale per output channel.

`quantize_int8(params)` turns each selected `kernel` [in, out] into `kernel` int8 plus `kernel_scale`
[out] = max_i |kernel[i, o]| / 127 (symmetric, round to nearest). `Dense` sees `kernel_scale` and
computes (x @ int8 kernel) * scale, so the same model applies either tree; the int8 weights halve what
a batch-1 forward reads from memory. Adapters must be merged first (`lora.merge_lora`).
"""
from __future__ import annotations

import re
from typing import Any

import flax.traverse_util as traverse_util
import jax.numpy as jnp

# The big matrices: every linear layer of the LLM's and both ViTs' blocks (not embeddings, heads,
# projectors or norms, whose bytes are a small share and whose precision matters more).
DEFAULT_PATTERN = r"^(llm/layers_\d+|dino/blocks_\d+|siglip/blocks_\d+|siglip_text/layers_\d+)/"
# The LLM's layers alone: at batch 1 only the LLM's GEMMs are weight-bound (about 128 rows); the towers
# multiply 2 x 256 rows per image pair, compute-bound, where int8 weights save little time.
LLM_PATTERN = r"^llm/layers_\d+/"


def quantize_int8(params: Any, pattern: str = DEFAULT_PATTERN) -> dict:
    """params (no lora_a / lora_b left) -> the same tree with matching Dense kernels in int8."""
    regex = re.compile(pattern)
    flat = traverse_util.flatten_dict(dict(params))
    if any(path[-1].startswith("lora_") for path in flat):
        raise ValueError("quantize_int8 needs merged weights: call lora.merge_lora(params, lora) first")
    out = {}
    for path, value in flat.items():
        name = "/".join(path)
        if path[-1] == "kernel" and value.ndim == 2 and regex.search(name):
            kernel = jnp.asarray(value, jnp.float32)
            scale = jnp.maximum(jnp.max(jnp.abs(kernel), axis=0), 1e-12) / 127.0
            out[path] = jnp.clip(jnp.round(kernel / scale), -127, 127).astype(jnp.int8)
            out[path[:-1] + ("kernel_scale",)] = scale
        else:
            out[path] = value
    return traverse_util.unflatten_dict(out)


def weight_bytes(params: Any) -> int:
    return int(sum(v.size * v.dtype.itemsize for v in traverse_util.flatten_dict(dict(params)).values()))
