"""Weight-only int8: a NumPy reference for one layer, and the policy's action error against fp32."""
import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.models import SemanticVLA
from svla_jax.models.lora import Dense, merge_lora
from svla_jax.models.quantize import quantize_int8, weight_bytes

from model_helpers import tiny


def test_dense_int8_matches_numpy_dequantisation():
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 16))
    dense = Dense(8)
    params = dense.init(jax.random.PRNGKey(1), x)["params"]
    quantized = quantize_int8({"layer": params}, pattern="^layer/")["layer"]
    assert quantized["kernel"].dtype == jnp.int8 and quantized["kernel_scale"].shape == (8,)
    kernel = np.asarray(params["kernel"])
    scale = np.abs(kernel).max(axis=0) / 127.0
    reference = np.asarray(x) @ (np.round(kernel / scale) * scale) + np.asarray(params["bias"])
    np.testing.assert_allclose(np.asarray(dense.apply({"params": quantized}, x)), reference, atol=1e-5)
    # int8 rounding error is at most half a step per weight
    assert np.abs(np.round(kernel / scale) * scale - kernel).max() <= scale.max() / 2 + 1e-7


def test_policy_int8_action_error():
    _, model_config, model, params, batch = tiny("semanticvla")
    with pytest.raises(ValueError, match="merge_lora"):
        quantize_int8(params)
    merged = merge_lora(params, model_config.lora)
    base = SemanticVLA(model_config.without_lora())
    quantized = quantize_int8(merged)
    assert weight_bytes(quantized) < weight_bytes(merged)
    n_int8 = sum(v.dtype == jnp.int8 for v in flax.traverse_util.flatten_dict(quantized).values())
    assert n_int8 > 0
    forward = jax.jit(lambda p, b: base.apply({"params": p}, b))
    reference, ours = np.asarray(forward(merged, batch)), np.asarray(forward(quantized, batch))
    error = np.abs(ours - reference)
    # normalised actions in about [-1, 1]: int8 per-channel weights keep them within a few 1e-2
    assert 0 < error.mean() < 2e-2 and error.max() < 1e-1, (error.mean(), error.max())
