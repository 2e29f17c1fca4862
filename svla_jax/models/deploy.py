"""The inference layout of a trained policy: the same function with fewer, larger matmuls.

    model_config, params = to_inference(model_config, params)   # jitted; the trained arrays are donated
    model = SemanticVLA(model_config)

LoRA adapters are folded into their base kernels (`lora.merge_lora`: one matmul per linear layer instead
of three) and the LLM's q/k/v and gate/up projections are concatenated (`llama.fuse_projections`: three
GEMMs per layer instead of five). Evaluation (`python -m eval.main`) and the latency benchmark run this
layout; training keeps the separate, adapter-carrying one (PEFT's, which the porting tables map).
"""
from __future__ import annotations

import warnings
from typing import Any

import jax

from svla_jax.models.llama import fuse_projections
from svla_jax.models.lora import merge_lora
from svla_jax.models.policy import SemanticVLAConfig


def inference_config(model_config: SemanticVLAConfig, fuse: bool = True) -> SemanticVLAConfig:
    """The config that applies `inference_layout`'s params."""
    model_config = model_config.without_lora()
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
