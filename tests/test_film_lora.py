"""FiLM identity; LoRA: a fresh adapter equals the base model, merged equals unmerged."""
import flax
import jax
import jax.numpy as jnp
import numpy as np

from svla_jax.models import SemanticVLA
from svla_jax.models.lora import Dense, LoRAConfig, merge_lora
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
