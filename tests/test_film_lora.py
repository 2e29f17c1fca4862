"""FiLM identity; LoRA: a fresh adapter equals the base model, merged equals unmerged; the adapter's
hand-written backward pass against autodiff and a float64 NumPy reference."""
import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.models import SemanticVLA
from svla_jax.models.lora import Dense, LoRAConfig, low_rank_product, low_rank_update, merge_lora
from svla_jax.models.sa_pruner import FiLM, apply_film
from svla_jax.models.vit import TransformerBlock

from model_helpers import tiny


def test_film_with_zero_gamma_and_beta_is_identity():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 16))
    zeros = jnp.zeros((2, 16))
    np.testing.assert_array_equal(np.asarray(apply_film(x, zeros, zeros)), np.asarray(x))
    film = FiLM(16)
    cond = jax.random.normal(jax.random.PRNGKey(1), (2, 32))
    params = jax.tree.map(jnp.zeros_like, film.init(jax.random.PRNGKey(2), cond))
    gamma, beta = film.apply(params, cond)
    block = TransformerBlock(num_heads=2, mlp_dim=32, layer_scale=True)
    block_params = block.init(jax.random.PRNGKey(3), x)
    np.testing.assert_array_equal(np.asarray(block.apply(block_params, x, film=(gamma, beta))),
                                  np.asarray(block.apply(block_params, x)))
    # and a nonzero FiLM does change the block's output
    gamma = gamma + 0.5
    assert np.abs(np.asarray(block.apply(block_params, x, film=(gamma, beta)) - block.apply(block_params, x))).max() > 1e-3


def _randomise_lora_b(params, key):
    flat = flax.traverse_util.flatten_dict(params)
    keys = jax.random.split(key, len(flat))
    for k, path in zip(keys, sorted(flat)):
        if path[-1] == "lora_b":
            flat[path] = 0.1 * jax.random.normal(k, flat[path].shape)
    return flax.traverse_util.unflatten_dict(flat)


class _TwoLayers(flax.linen.Module):
    lora: LoRAConfig

    @flax.linen.compact
    def __call__(self, x):
        return Dense(4, lora=self.lora, name="skip")(Dense(4, lora=self.lora, name="keep")(x))


def test_dense_lora_targets_by_regex():
    lora = LoRAConfig(rank=2, alpha=4.0, targets=r"^keep$")
    params = _TwoLayers(lora).init(jax.random.PRNGKey(0), jnp.ones((1, 3)))["params"]
    assert params["keep"]["lora_a"].shape == (3, 2) and params["keep"]["lora_b"].shape == (2, 4)
    assert not np.asarray(params["keep"]["lora_b"]).any()
    assert set(params["skip"]) == {"kernel", "bias"}


def test_fresh_lora_equals_base_and_merged_equals_unmerged():
    _, model_config, model, params, batch = tiny("semanticvla")
    assert model_config.lora.enabled
    flat = flax.traverse_util.flatten_dict(params)
    lora_paths = [p for p in flat if p[-1] == "lora_a"]
    assert {p[0] for p in lora_paths} == {"llm", "dino", "siglip"}
    base_model = SemanticVLA(model_config.without_lora())
    base_params = merge_lora(params, model_config.lora)  # lora_b == 0: merging adds nothing
    assert not any(p[-1].startswith("lora") for p in flax.traverse_util.flatten_dict(base_params))
    forward = lambda m: jax.jit(lambda p, b: m.apply({"params": p}, b))
    # Two different XLA programs in fp32: equal up to summation order (~1e-6 on outputs of ~0.5).
    np.testing.assert_allclose(np.asarray(forward(model)(params, batch)),
                               np.asarray(forward(base_model)(base_params, batch)), atol=1e-5)

    trained = _randomise_lora_b(params, jax.random.PRNGKey(5))
    unmerged = np.asarray(forward(model)(trained, batch))
    merged = np.asarray(forward(base_model)(merge_lora(trained, model_config.lora), batch))
    np.testing.assert_allclose(merged, unmerged, atol=2e-5)
    assert np.abs(unmerged - np.asarray(forward(model)(params, batch))).max() > 1e-3  # the adapters do act


def _low_rank_inputs(dtype):
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    x = jax.random.normal(keys[0], (2, 5, 12)).astype(dtype)
    lora_a = jax.random.normal(keys[1], (12, 4))
    lora_b = jax.random.normal(keys[2], (4, 7))
    cotangent = jax.random.normal(keys[3], (2, 5, 7)).astype(dtype)
    return x, lora_a, lora_b, cotangent


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_low_rank_update_backward_equals_autodiff(dtype):
    dtype = jnp.dtype(dtype)
    x, lora_a, lora_b, cotangent = _low_rank_inputs(dtype)
    ours = jax.vjp(lambda *a: low_rank_update(*a, 2.0, dtype), x, lora_a, lora_b)
    plain = jax.vjp(lambda *a: low_rank_product(*a, 2.0, dtype), x, lora_a, lora_b)
    np.testing.assert_array_equal(np.asarray(ours[0], np.float32), np.asarray(plain[0], np.float32))
    # float64 NumPy reference of the gradients
    x64, a64, b64, ct64 = (np.asarray(t, np.float64) for t in (x, lora_a, lora_b, cotangent))
    if dtype == jnp.bfloat16:  # both paths multiply bf16-rounded factors
        a64, b64 = (np.asarray(jnp.asarray(t, jnp.bfloat16), np.float64) for t in (a64, b64))
    low64 = x64 @ a64
    d_low64 = 2.0 * ct64 @ b64.T
    reference = (d_low64 @ a64.T, np.einsum("bti,btr->ir", x64, d_low64), 2.0 * np.einsum("btr,bto->ro", low64, ct64))
    tolerance = 1e-5 if dtype == jnp.float32 else 3e-2  # relative to each gradient's largest value
    for name, got, want, autodiff in zip(("x", "lora_a", "lora_b"), ours[1](cotangent), reference,
                                         plain[1](cotangent)):
        assert got.dtype == autodiff.dtype and got.shape == want.shape, name
        scale = np.abs(want).max()
        assert np.abs(np.asarray(got, np.float64) - want).max() <= tolerance * scale, name
        assert np.abs(np.asarray(autodiff, np.float64) - want).max() <= tolerance * scale, name


def test_low_rank_update_backward_writes_adapter_gradients_without_transposes():
    # the reason for the hand-written backward: autodiff's adapter gradients come out as [r, in] /
    # [out, r] in bf16, then a transpose and a convert each; ours are float32 GEMM outputs as stored
    x, lora_a, lora_b, cotangent = _low_rank_inputs(jnp.bfloat16)

    def backward_eqns(fn):
        backward = lambda *a: jax.vjp(lambda *b: fn(*b, 2.0, jnp.dtype(jnp.bfloat16)), *a)[1](cotangent)
        return jax.make_jaxpr(backward)(x, lora_a, lora_b).jaxpr.eqns

    assert "transpose" in [eqn.primitive.name for eqn in backward_eqns(low_rank_product)]
    ours = backward_eqns(low_rank_update)
    names = [eqn.primitive.name for eqn in ours]
    assert "transpose" not in names, names
    f32_dots = [eqn for eqn in ours if eqn.primitive.name == "dot_general" and eqn.outvars[0].aval.dtype == jnp.float32]
    assert sorted(eqn.outvars[0].aval.shape for eqn in f32_dots) == [(4, 7), (12, 4)]


def test_low_rank_update_separate_gemms_barriers():
    # separate_gemms keeps XLA from merging the adapter's GEMMs into the base layer's (x @ lora_a with
    # x @ kernel, d_y @ lora_b^T with d_y @ kernel^T): one barrier in each pass, the same values and gradients
    x, lora_a, lora_b, cotangent = _low_rank_inputs(jnp.float32)
    dtype = jnp.dtype(jnp.float32)
    kernel = jax.random.normal(jax.random.PRNGKey(9), (12, 7))
    layer = lambda separate: lambda x, a, b: x @ kernel + low_rank_update(x, a, b, 2.0, dtype, separate)
    outputs = {separate: jax.vjp(layer(separate), x, lora_a, lora_b) for separate in (True, False)}
    np.testing.assert_array_equal(np.asarray(outputs[True][0]), np.asarray(outputs[False][0]))
    for got, want in zip(outputs[True][1](cotangent), outputs[False][1](cotangent)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    barriers = lambda separate, backward: str(jax.make_jaxpr(
        lambda *a: (lambda out, vjp: vjp(cotangent) if backward else out)(*jax.vjp(layer(separate), *a)))(
            x, lora_a, lora_b)).count("optimization_barrier")
    assert (barriers(True, False), barriers(False, False)) == (1, 0)  # the forward pass's, on x
    assert (barriers(True, True), barriers(False, True)) == (2, 0)  # and the backward's, on d_y
