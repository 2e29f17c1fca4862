"""Attention-mask semantics, checked through the Llama decoder on random input embeddings."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.models.llama import Llama, LlamaConfig
from svla_jax.models.masks import attention_mask, positions_from_valid

CONFIG = LlamaConfig(vocab_size=64, width=32, depth=2, num_heads=4, num_kv_heads=2, mlp_dim=64)
LENGTH, ACTION_START, PERTURBED = 12, 6, 8  # tokens 6..11 are the action block (+EOS)


def run(mode, embeds):
    llm = Llama(CONFIG)
    valid = jnp.ones((1, LENGTH), bool)
    mask = attention_mask(valid, mode, block_start=ACTION_START)
    positions = positions_from_valid(valid)
    variables = llm.init(jax.random.PRNGKey(0), embeds, mask, positions)
    return np.asarray(llm.apply(variables, embeds, mask, positions))[0]


def perturbed_pair(mode):
    embeds = jax.random.normal(jax.random.PRNGKey(1), (1, LENGTH, CONFIG.width))
    changed = embeds.at[0, PERTURBED].add(jax.random.normal(jax.random.PRNGKey(2), (CONFIG.width,)))
    return run(mode, embeds), run(mode, changed)


def changed_rows(before, after):
    return {i for i in range(LENGTH) if np.abs(before[i] - after[i]).max() > 1e-6}


def test_hybrid_action_block_is_bidirectional_and_hidden_from_prefix():
    before, after = perturbed_pair("hybrid")
    changed = changed_rows(before, after)
    assert changed == set(range(ACTION_START, LENGTH)), changed
    np.testing.assert_array_equal(before[:ACTION_START], after[:ACTION_START])


def test_causal_changes_nothing_before_the_token():
    before, after = perturbed_pair("causal")
    np.testing.assert_array_equal(before[:PERTURBED], after[:PERTURBED])
    assert changed_rows(before, after) == set(range(PERTURBED, LENGTH))


def test_bidirectional_changes_everything():
    before, after = perturbed_pair("bidirectional")
    assert changed_rows(before, after) == set(range(LENGTH))


def test_mask_matrices():
    valid = jnp.array([[1, 1, 0, 1, 1, 1]], bool)
    hybrid = np.asarray(attention_mask(valid, "hybrid", block_start=4))[0, 0]
    expected = np.array([
        [1, 0, 0, 0, 0, 0],
        [1, 1, 0, 0, 0, 0],
        [1, 1, 0, 0, 0, 0],
        [1, 1, 0, 1, 0, 0],
        [1, 1, 0, 1, 1, 1],
        [1, 1, 0, 1, 1, 1],
    ], bool)
    np.testing.assert_array_equal(hybrid, expected)
    np.testing.assert_array_equal(np.asarray(positions_from_valid(valid))[0], [0, 1, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="block_start"):
        attention_mask(valid, "hybrid")
    with pytest.raises(ValueError, match="not one of"):
        attention_mask(valid, "sideways")


def test_padding_is_invisible():
    """A right-padded prompt gives the same hidden states on real tokens as the unpadded sequence."""
    llm = Llama(CONFIG)
    embeds = jax.random.normal(jax.random.PRNGKey(3), (1, 8, CONFIG.width))
    valid_full = jnp.ones((1, 8), bool)
    mask_full = attention_mask(valid_full, "hybrid", block_start=5)
    variables = llm.init(jax.random.PRNGKey(0), embeds, mask_full, positions_from_valid(valid_full))
    reference = llm.apply(variables, embeds, mask_full, positions_from_valid(valid_full))
    # insert two pad tokens before the action block (index 5): same result on the real tokens
    padded = jnp.concatenate([embeds[:, :5], jnp.full((1, 2, CONFIG.width), 7.0), embeds[:, 5:]], axis=1)
    valid = jnp.array([[1, 1, 1, 1, 1, 0, 0, 1, 1, 1]], bool)
    out = llm.apply(variables, padded, attention_mask(valid, "hybrid", block_start=7), positions_from_valid(valid))
    np.testing.assert_allclose(np.asarray(out)[0, np.asarray(valid[0])], np.asarray(reference)[0], atol=1e-5)
