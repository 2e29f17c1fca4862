"""The fused inference layout (qkv_proj, gate_up_proj) against the separate layout it was made from."""
import dataclasses

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.models import SemanticVLA
from svla_jax.models.llama import Llama, LlamaConfig, fuse_projections
from svla_jax.models.lora import LoRAConfig, merge_lora
from svla_jax.models.quantize import quantize_int8

from model_helpers import tiny


def _count(tree) -> int:
    return len(flax.traverse_util.flatten_dict(dict(tree)))


def test_llama_fused_equals_separate_with_grouped_kv_heads():
    config = LlamaConfig(vocab_size=40, width=32, depth=2, num_heads=4, num_kv_heads=2, mlp_dim=48)
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 7, 32))
    mask = jnp.tril(jnp.ones((7, 7), bool))[None, None].repeat(2, 0)
    positions = jnp.broadcast_to(jnp.arange(7), (2, 7))
    separate = Llama(config)
    params = separate.init(jax.random.PRNGKey(1), x, mask, positions)["params"]
    fused_params = fuse_projections(params)
    # q 32 + k 16 + v 16 outputs; gate 48 + up 48
    assert fused_params["layers_0"]["self_attn"]["qkv_proj"]["kernel"].shape == (32, 64)
    assert fused_params["layers_1"]["mlp"]["gate_up_proj"]["kernel"].shape == (32, 96)
    assert _count(params) - _count(fused_params) == 3 * config.depth
    fused = Llama(dataclasses.replace(config, fused_projections=True))
    # the fused model's own init has the same tree as the converted params
    assert jax.tree.structure(fused.init(jax.random.PRNGKey(1), x, mask, positions)["params"]) == \
        jax.tree.structure(fused_params)
    np.testing.assert_allclose(np.asarray(fused.apply({"params": fused_params}, x, mask, positions)),
                               np.asarray(separate.apply({"params": params}, x, mask, positions)), atol=1e-5)
    with pytest.raises(ValueError, match="already fused"):
        fuse_projections(fused_params)


def test_policy_fused_merged_int8():
    _, model_config, _, params, batch = tiny("semanticvla")
    with pytest.raises(ValueError, match="merge_lora"):
        fuse_projections(params["llm"])
    with pytest.raises(ValueError, match="fused_projections"):
        model_config.with_fused_projections()  # its LoRA targets the LLM's projections
    merged = merge_lora(params, model_config.lora)
    fused = {**merged, "llm": fuse_projections(merged["llm"])}
    base = SemanticVLA(model_config.without_lora())
    fused_model = SemanticVLA(model_config.without_lora().with_fused_projections())
    reference = np.asarray(jax.jit(lambda p, b: base.apply({"params": p}, b))(merged, batch))
    ours = np.asarray(jax.jit(lambda p, b: fused_model.apply({"params": p}, b))(fused, batch))
    np.testing.assert_allclose(ours, reference, atol=1e-5)
    # int8 per output channel commutes with concatenation along the output axis
    quantized_then_fused = quantize_int8(merged)
    quantized_then_fused = {**quantized_then_fused, "llm": fuse_projections(quantized_then_fused["llm"])}
    fused_then_quantized = quantize_int8(fused)
    for a, b in zip(jax.tree.leaves(quantized_then_fused), jax.tree.leaves(fused_then_quantized)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_config_rejects_lora_on_fused_projections():
    _, model_config, *_ = tiny("semanticvla")
    with pytest.raises(ValueError, match="merge_lora and fuse_projections"):
        dataclasses.replace(model_config, llm=dataclasses.replace(model_config.llm, fused_projections=True))
    # adapters elsewhere (the towers only) are fine
    towers_only = LoRAConfig(rank=4, alpha=8.0, targets=r"^(dino|siglip)/")
    dataclasses.replace(model_config, lora=towers_only).with_fused_projections()
