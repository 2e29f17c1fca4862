"""svla_jax/models/deploy.py: the inference layout's packed vectors (fewer arrays per call), and the
latency benchmark's JAX part on a tiny config with both packings."""
import dataclasses
import json
import re

import flax.traverse_util as traverse_util
import jax
import jax.numpy as jnp
import numpy as np

from svla_jax.models import SemanticVLA
from svla_jax.models.deploy import inference_layout, pack_vectors

from model_helpers import tiny


def test_pack_vectors_round_trip_and_counts():
    tree = {"a": {"kernel": jnp.arange(6.0).reshape(2, 3), "bias": jnp.arange(3.0)},
            "scale": jnp.asarray(2.5), "ids": jnp.arange(4, dtype=jnp.int32), "h": jnp.ones(5, jnp.bfloat16)}
    packed, unpack = pack_vectors(tree)
    assert len(packed["matrices"]) == 1
    # every vector padded to whole 128-byte slots, so each starts aligned (cuBLASLt bias epilogues)
    assert {k: v.shape for k, v in packed["vectors"].items()} == {"float32": (64,), "int32": (32,), "bfloat16": (64,)}
    lowered = jax.jit(unpack).lower(packed).as_text()
    assert "[32:33]" in lowered and "[0:3]" in lowered  # 'scale' starts at the second 128-byte slot
    rebuilt = jax.jit(unpack)(packed)
    assert jax.tree.structure(rebuilt) == jax.tree.structure(tree)
    for ours, original in zip(jax.tree.leaves(rebuilt), jax.tree.leaves(tree)):
        assert ours.shape == original.shape and ours.dtype == original.dtype
        np.testing.assert_array_equal(np.asarray(ours, np.float32), np.asarray(original, np.float32))


def test_packed_policy_acts_like_the_unpacked_one():
    _, model_config, _, params, batch = tiny("semanticvla")
    config, inference_params = inference_layout(model_config, params)
    model = SemanticVLA(config)
    packed, unpack = pack_vectors(inference_params)
    n_before, n_after = len(jax.tree.leaves(inference_params)), len(jax.tree.leaves(packed))
    assert n_after < n_before / 2  # most of the policy's arrays are biases, norm and layer scales
    reference = jax.jit(lambda p, b: model.apply({"params": p}, b))(inference_params, batch)
    ours = jax.jit(lambda p, b: model.apply({"params": unpack(p)}, b))(packed, batch)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(reference), rtol=1e-6, atol=1e-6)


def test_bias_after_gemm_is_the_inference_layout_setting_and_keeps_the_actions():
    # training keeps the biases in cuBLAS's epilogues (fewer bytes per train step); the inference layout adds
    # them after an optimization barrier in every tower linear layer (no bias copies out of pack_vectors)
    _, model_config, _, params, batch = tiny("semanticvla")
    config, inference_params = inference_layout(model_config, params)
    assert config.bias_after_gemm and not model_config.bias_after_gemm
    barriers = lambda cfg: str(jax.make_jaxpr(lambda p, b: SemanticVLA(cfg).apply({"params": p}, b))(
        inference_params, batch)).count("optimization_barrier")
    # one per linear layer of the towers' blocks (qkv, proj, fc1, fc2), the Dense-Fusers and the ID-Pruner's
    # text projection: their biases in the parameter tree
    flat = traverse_util.flatten_dict(inference_params, sep="/")
    layer = re.compile(r"^((dino|siglip)/blocks_\d+|siglip_text/layers_\d+|dense_fuser_\d+/\w+|\w+_pruner/text_proj)/"
                       r"(attn/qkv|attn/proj|mlp/fc1|mlp/fc2|fc1|fc2)/bias$")
    assert barriers(config) == sum(1 for path in flat if layer.match(path)) > 0
    assert barriers(dataclasses.replace(config, bias_after_gemm=False)) == 0
    apply = lambda cfg: jax.jit(lambda p, b: SemanticVLA(cfg).apply({"params": p}, b))(inference_params, batch)
    np.testing.assert_array_equal(np.asarray(apply(config)),
                                  np.asarray(apply(dataclasses.replace(config, bias_after_gemm=False))))


def test_latency_bench_measures_both_packings(tmp_path):
    from bench import latency

    out = tmp_path / "latency.jsonl"
    latency.bench_jax("semanticvla:tiny", [1], runs=2, prompt_len=8, attention_impl=None, out=str(out),
                      layouts=("fused",), packings=(False, True))
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["vectors_packed"] for line in lines] == [False, True]
    assert all(line["projections"] == "fused" and line["latency_ms"] > 0 for line in lines)
    assert lines[1]["weight_arrays"] < lines[0]["weight_arrays"]
    assert lines[0]["attention_impl"] == "auto"  # the config's default (XLA's choice on this CPU)


def test_latency_bench_times_a_cached_instruction(tmp_path):
    from bench import latency

    out = tmp_path / "latency.jsonl"
    latency.bench_jax("semanticvla:tiny", [1], runs=2, prompt_len=8, attention_impl=None, out=str(out),
                      layouts=("fused",), packings=(True,), cache_instruction=True,
                      forward_options={"xla_gpu_command_buffer_scheduling_mode": "CONCURRENT"})
    [line] = [json.loads(line) for line in out.read_text().splitlines()]
    assert line["instruction_cached"] and line["vectors_packed"] and line["latency_ms"] > 0
    # the timed forward's own compile options (XLA rejects a bad value: INVALID_ARGUMENT)
    assert line["forward_xla_options"] == {"xla_gpu_command_buffer_scheduling_mode": "CONCURRENT"}


def test_latency_bench_records_the_int8_gemm_setting_in_effect(tmp_path):
    from bench import latency
    from svla_jax.models import int8_matmul

    out = tmp_path / "latency.jsonl"
    run = lambda: latency.bench_jax("semanticvla:tiny", [1], runs=1, prompt_len=8, attention_impl=None,
                                    out=str(out), int8=True, layouts=("fused",), int8_layers="llm")
    run()  # outside use(): the module's default, no tiling
    with int8_matmul.use("pallas", {(64, 192): int8_matmul.Tiling(16, 64, 32, split_k=2)}):
        run()
    default, chosen = [json.loads(line) for line in out.read_text().splitlines()]
    assert (default["int8_matmul"], default["int8_tilings"]) == (int8_matmul.DEFAULT_IMPLEMENTATION, None)
    assert chosen["int8_matmul"] == "pallas" and chosen["int8_tilings"] == {"64x192": [16, 64, 32, 4, 4, 2]}
    assert chosen["int8_layers"] == "llm" and chosen["latency_ms"] > 0
