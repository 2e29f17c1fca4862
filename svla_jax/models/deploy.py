"""The inference layout of a trained policy: the same function with fewer, larger matmuls.

    model_config, params = to_inference(model_config, params)   # jitted; the trained arrays are donated
    model = SemanticVLA(model_config)

LoRA adapters are folded into their base kernels (`lora.merge_lora`: one matmul per linear layer instead
of three) and the LLM's q/k/v and gate/up projections are concatenated (`llama.fuse_projections`: three
GEMMs per layer instead of five). Evaluation (`python -m eval.main`) and the latency benchmark run this
layout; training keeps the separate, adapter-carrying one (PEFT's, which the porting tables map).

    packed, unpack = pack_vectors(params)                      # fewer arrays for each call to carry
    forward = jax.jit(lambda packed, batch: model.apply({"params": unpack(packed)}, batch))

Every array argument of a jitted call costs host time on each call (the full model has 1,395 weight
arrays; at batch 1 the host's part before the first kernel is 3-5 ms). `pack_vectors` concatenates
the 0-/1-D ones (biases, norm scales, layer scales: 856 of them, 1.8 M values) into one flat array per
dtype; `unpack` slices them back inside the jitted function, where XLA fuses each slice into its
consumer. The matrices stay separate arrays, so no GEMM reads a slice. A bias that XLA moves into a
cuBLAS GEMM's epilogue is the exception: the GEMM needs it in a buffer of its own, a copy kernel per
layer (231 of them in the full-size forward), so in this layout the towers' linear layers add their
biases in the elementwise kernel after the GEMM (`SemanticVLAConfig.bias_after_gemm`, which
`inference_config` sets; `python -m bench.gpu_kernels` counts the kernels). Each vector starts on a
128-byte boundary, as cuBLASLt requires of a GEMM's bias epilogue.

In a control loop the instruction is fixed for the episode: encode it once and pass it to every step.

    instruction = jax.jit(lambda p, b: model.apply({"params": unpack(p)}, b,
                                                   method=SemanticVLA.encode_instruction))(packed, batch)
    actions = jax.jit(lambda p, b, i: model.apply({"params": unpack(p)}, b, instruction=i))(packed, batch, instruction)

At batch 1 on a GPU, XLA's Triton GEMMs were slower than cuBLAS for the LLM's projections
(`XLA_FLAGS=--xla_gpu_enable_triton_gemm=false`). With the packing, the cached instruction and cuBLAS,
one H200 ran the full-size call in 11.4 ms, against 17.2 ms without them (docs/BENCHMARKS.md,
"Packed vectors and cuBLAS GEMMs at batch 1").
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp

from svla_jax.models.llama import fuse_projections
from svla_jax.models.lora import merge_lora
from svla_jax.models.policy import SemanticVLAConfig


def inference_config(model_config: SemanticVLAConfig, fuse: bool = True) -> SemanticVLAConfig:
    """The config that applies `inference_layout`'s params (the towers' biases added after their GEMMs:
    `SemanticVLAConfig.bias_after_gemm`, for `pack_vectors`)."""
    model_config = dataclasses.replace(model_config.without_lora(), bias_after_gemm=True)
    return model_config.with_fused_projections() if fuse else model_config


def inference_layout(model_config: SemanticVLAConfig, params: Any, fuse: bool = True
                     ) -> tuple[SemanticVLAConfig, dict]:
    """(config, params as trained) -> (config, params) for inference; jittable in params. A tree whose
    LLM is already fused is passed through as is."""
    params = dict(params)
    if model_config.lora.enabled:
        params = merge_lora(params, model_config.lora)
    if fuse and not model_config.llm.fused_projections:
        params["llm"] = fuse_projections(params["llm"])
    return inference_config(model_config, fuse), params


def to_inference(model_config: SemanticVLAConfig, params: Any, fuse: bool = True) -> tuple[SemanticVLAConfig, dict]:
    """`inference_layout` as one jitted call with `params` donated, so the trained layout is freed as the
    new one is written (a full-size model need not fit twice); `params` must not be used afterwards."""
    with warnings.catch_warnings():
        # merged kernels reuse their donated buffers; the fused ones have new shapes, and XLA says so
        warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
        params = jax.jit(lambda p: inference_layout(model_config, p, fuse)[1], donate_argnums=0)(params)
    return inference_config(model_config, fuse), params


VECTOR_ALIGN_BYTES = 128  # the offset of every vector in pack_vectors' flat arrays is a multiple of this


def pack_vectors(params: Any) -> tuple[dict, Callable[[dict], Any]]:
    """params -> (packed, unpack). packed = {"matrices": [the >= 2-D leaves], "vectors": {dtype name: flat
    [n]}}; unpack(packed) rebuilds a tree equal to params (static slices: call it inside the jitted
    function that consumes the tree)."""
    leaves, treedef = jax.tree.flatten(params)
    slots, matrices, vectors, sizes = [], [], {}, {}
    for leaf in leaves:
        if jnp.ndim(leaf) <= 1:
            dtype = jnp.dtype(leaf.dtype)
            offset, size = sizes.get(dtype.name, 0), math.prod(jnp.shape(leaf))
            slots.append((dtype.name, offset, tuple(jnp.shape(leaf))))
            # each vector starts VECTOR_ALIGN_BYTES-aligned: a slice that cuBLASLt reads as a GEMM's bias
            # epilogue must be ("the requested functionality is not supported" otherwise, H200)
            padding = -size % max(VECTOR_ALIGN_BYTES // dtype.itemsize, 1)
            vectors.setdefault(dtype.name, []).append(jnp.pad(jnp.ravel(leaf), (0, padding)) if padding else leaf)
            sizes[dtype.name] = offset + size + padding
        else:
            slots.append(len(matrices))
            matrices.append(leaf)
    flat = jax.jit(lambda groups: {name: jnp.concatenate([jnp.ravel(v) for v in group])
                                   for name, group in groups.items()})(vectors)

    def unpack(packed: dict) -> Any:
        rebuilt = []
        for slot in slots:
            if isinstance(slot, int):
                rebuilt.append(packed["matrices"][slot])
            else:
                name, offset, shape = slot
                size = math.prod(shape)
                rebuilt.append(jax.lax.slice(packed["vectors"][name], (offset,), (offset + size,)).reshape(shape))
        return jax.tree.unflatten(treedef, rebuilt)

    return {"matrices": matrices, "vectors": flat}, unpack
