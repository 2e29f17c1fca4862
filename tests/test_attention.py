"""svla_jax.models.attention: the masked paths against a NumPy softmax, and the cuDNN call's bias layout
(cuDNN itself needs a GPU; the call is intercepted to check what it would receive)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.models import attention


def _reference(q, k, v, mask):
    group = q.shape[2] // k.shape[2]
    k, v = np.repeat(k, group, axis=2), np.repeat(v, group, axis=2)
    logits = np.einsum("btnh,bsnh->bnts", q, k) / np.sqrt(q.shape[-1])
    logits = np.where(np.broadcast_to(mask, logits.shape), logits, -np.inf)
    weights = np.exp(logits - logits.max(-1, keepdims=True))
    weights /= weights.sum(-1, keepdims=True)
    return np.einsum("bnts,bsnh->btnh", weights, v)


@pytest.mark.parametrize("mask_shape", [(2, 1, 1, 7), (2, 1, 5, 7), (1, 1, 5, 7)])
def test_masked_attention_matches_numpy(mask_shape):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 5, 4, 8)).astype(np.float32)
    k = rng.normal(size=(2, 7, 2, 8)).astype(np.float32)
    v = rng.normal(size=(2, 7, 2, 8)).astype(np.float32)
    mask = rng.random(mask_shape) > 0.3
    mask[..., 0] = True  # every query attends to something
    out = attention.dot_product_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(out), _reference(q, k, v, mask), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mask_shape", [(3, 1, 1, 7), (3, 1, 5, 7), (5, 7)])
def test_cudnn_gets_a_full_extent_bias(monkeypatch, mask_shape):
    seen = {}

    def fake(query, key, value, bias=None, mask=None, implementation=None):
        seen.update(bias=bias, mask=mask, implementation=implementation)
        return query

    monkeypatch.setattr(jax.nn, "dot_product_attention", fake)
    q = jnp.zeros((3, 5, 4, 8), jnp.bfloat16)
    kv = jnp.zeros((3, 7, 4, 8), jnp.bfloat16)
    mask = np.ones(mask_shape, bool)
    mask[..., -1] = False
    attention.dot_product_attention(q, kv, kv, jnp.asarray(mask), "cudnn")
    bias = seen["bias"]
    assert seen["implementation"] == "cudnn" and seen["mask"] is None
    # 5 queries x 7 keys padded to 6 x 8 (even lengths for cuDNN's backward pass)
    assert bias.ndim == 4 and bias.shape[2:] == (6, 8) and bias.dtype == jnp.bfloat16
    assert bias.shape[0] in (1, 3) and bias.shape[1] == 1
    assert np.all(np.asarray(bias[..., :5, :-2], np.float32) == 0)
    assert np.all(np.asarray(bias[..., -2:], np.float32) < -1e30)  # the masked key and the padding key


def test_cudnn_padding_to_even_lengths_keeps_values_and_gradients(monkeypatch):
    # the cuDNN branch's padding and bias, computed by XLA's kernel instead (cuDNN needs a GPU)
    real = jax.nn.dot_product_attention

    def xla_instead(query, key, value, bias=None, mask=None, implementation=None):
        assert implementation == "cudnn" and query.shape[1] % 2 == 0 and key.shape[1] % 2 == 0
        return real(query, key, value, bias=bias, mask=mask, implementation="xla")

    rng = np.random.default_rng(1)
    q = jnp.asarray(rng.normal(size=(2, 5, 4, 8)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(2, 7, 2, 8)), jnp.float32)
    v = jnp.asarray(rng.normal(size=(2, 7, 2, 8)), jnp.float32)
    mask = rng.random((2, 1, 5, 7)) > 0.3
    mask[..., 0] = True
    mask = jnp.asarray(mask)
    loss = lambda impl: lambda q, k, v: jnp.sum(attention.dot_product_attention(q, k, v, mask, impl) ** 2)
    expected, expected_grads = jax.value_and_grad(loss("xla"), argnums=(0, 1, 2))(q, k, v)
    monkeypatch.setattr(jax.nn, "dot_product_attention", xla_instead)
    out = attention.dot_product_attention(q, k, v, mask, "cudnn")
    assert out.shape == (2, 5, 4, 8)
    value, grads = jax.value_and_grad(loss("cudnn"), argnums=(0, 1, 2))(q, k, v)
    np.testing.assert_allclose(float(value), float(expected), rtol=1e-5)
    for ours, reference in zip(grads, expected_grads):
        np.testing.assert_allclose(np.asarray(ours), np.asarray(reference), rtol=1e-4, atol=1e-5)


def test_cudnn_without_mask_pads_odd_lengths_keeps_values_and_gradients(monkeypatch):
    # DINOv2's 293 tokens in training: padded to 294, the padding key excluded by a key length
    real = jax.nn.dot_product_attention
    seen = {}

    def xla_instead(query, key, value, bias=None, mask=None, key_value_seq_lengths=None, implementation=None):
        assert implementation == "cudnn" and bias is None and mask is None
        seen.update(shape=(query.shape[1], key.shape[1]), kv_lengths=np.asarray(key_value_seq_lengths))
        return real(query, key, value, key_value_seq_lengths=key_value_seq_lengths, implementation="xla")

    rng = np.random.default_rng(2)
    q = jnp.asarray(rng.normal(size=(3, 7, 4, 8)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 7, 2, 8)), jnp.float32)
    v = jnp.asarray(rng.normal(size=(3, 7, 2, 8)), jnp.float32)
    loss = lambda impl: lambda q, k, v: jnp.sum(jnp.sin(attention.dot_product_attention(q, k, v, None, impl)))
    expected, expected_grads = jax.value_and_grad(loss("xla"), argnums=(0, 1, 2))(q, k, v)
    np.testing.assert_allclose(np.asarray(attention.dot_product_attention(q, k, v)),
                               _reference(*map(np.asarray, (q, k, v)), np.ones((1, 1, 7, 7), bool)), rtol=1e-5, atol=1e-5)
    monkeypatch.setattr(jax.nn, "dot_product_attention", xla_instead)
    value, grads = jax.value_and_grad(loss("cudnn"), argnums=(0, 1, 2))(q, k, v)
    assert seen["shape"] == (8, 8) and seen["kv_lengths"].tolist() == [7, 7, 7]
    np.testing.assert_allclose(float(value), float(expected), rtol=1e-5)
    for ours, reference in zip(grads, expected_grads):
        assert ours.shape == reference.shape
        np.testing.assert_allclose(np.asarray(ours), np.asarray(reference), rtol=1e-4, atol=1e-5)


def test_auto_takes_cudnn_only_on_a_gpu_in_half_precision(monkeypatch):
    assert attention.resolve_implementation("auto", jnp.bfloat16) is None  # this backend: CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert attention.resolve_implementation("auto", jnp.bfloat16) == "cudnn"
    assert attention.resolve_implementation("auto", jnp.float16) == "cudnn"
    assert attention.resolve_implementation("auto", jnp.float32) is None  # cuDNN's flash kernels: half only
    assert attention.resolve_implementation("xla", jnp.bfloat16) == "xla"
    with pytest.raises(ValueError, match="'flash' is not one of"):
        attention.resolve_implementation("flash", jnp.bfloat16)


def test_configs_default_to_auto_and_reject_an_unknown_attention_impl():
    from svla_jax.config_loader import load_config
    from svla_jax.models.policy import SemanticVLAConfig
    from tests.model_helpers import config_path

    assert SemanticVLAConfig.from_dict(load_config(config_path("semanticvla")).model).attention_impl == "auto"
    config = load_config(config_path("semanticvla"), ["--config.model.attention_impl=flash"])
    with pytest.raises(ValueError, match="attention_impl='flash' is not one of"):
        SemanticVLAConfig.from_dict(config.model)


def test_kv_length_excludes_padding_keys_on_every_path(monkeypatch):
    # a sequence padded once for a whole tower: keys from kv_length on are never attended to
    rng = np.random.default_rng(3)
    q = jnp.asarray(rng.normal(size=(2, 8, 4, 8)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(2, 8, 2, 8)), jnp.float32)
    v = jnp.asarray(rng.normal(size=(2, 8, 2, 8)), jnp.float32)
    keep = np.arange(8) < 5
    expected = _reference(*map(np.asarray, (q, k, v)), keep[None, None, None, :])
    np.testing.assert_allclose(np.asarray(attention.dot_product_attention(q, k, v, kv_length=5)), expected,
                               rtol=1e-5, atol=1e-5)
    causal = np.tril(np.ones((8, 8), bool))[None, None]
    np.testing.assert_allclose(
        np.asarray(attention.dot_product_attention(q, k, v, jnp.asarray(causal), kv_length=5)),
        _reference(*map(np.asarray, (q, k, v)), causal & keep), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="kv_length 9 is outside 1..8"):
        attention.dot_product_attention(q, k, v, kv_length=9)

    real, seen = jax.nn.dot_product_attention, {}

    def xla_instead(query, key, value, bias=None, mask=None, key_value_seq_lengths=None, implementation=None):
        assert implementation == "cudnn" and mask is None
        seen.update(bias=bias, kv_lengths=key_value_seq_lengths)
        return real(query, key, value, bias=bias, key_value_seq_lengths=key_value_seq_lengths, implementation="xla")

    monkeypatch.setattr(jax.nn, "dot_product_attention", xla_instead)
    # no mask: cuDNN's own key-length padding mask, no bias tensor
    out = attention.dot_product_attention(q, k, v, None, "cudnn", kv_length=5)
    assert seen["bias"] is None and np.asarray(seen["kv_lengths"]).tolist() == [5, 5]
    np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-5, atol=1e-5)
    # with a mask: the padding keys are folded into the bias
    out = attention.dot_product_attention(q, k, v, jnp.asarray(causal), "cudnn", kv_length=5)
    assert seen["kv_lengths"] is None and np.all(np.asarray(seen["bias"])[..., 5:] < -1e30)
    np.testing.assert_allclose(np.asarray(out), _reference(*map(np.asarray, (q, k, v)), causal & keep),
                               rtol=1e-5, atol=1e-5)
