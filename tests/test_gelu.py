"""svla_jax/models/gelu.py: jax.nn.gelu's values, a float64 reference's derivative, and one residual for the
backward pass instead of two."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.models.gelu import gelu


def _reference_slope(x: np.ndarray, approximate: bool) -> np.ndarray:
    """d gelu / dx in float64: exact Phi(x) + x phi(x), or the tanh form's derivative."""
    if approximate:
        c, a = math.sqrt(2 / math.pi), 0.044715
        t = np.tanh(c * (x + a * x ** 3))
        return 0.5 * (1 + t) + 0.5 * x * (1 - t ** 2) * c * (1 + 3 * a * x ** 2)
    erf = np.vectorize(math.erf)
    return 0.5 * (1 + erf(x / math.sqrt(2))) + x * np.exp(-0.5 * x ** 2) / math.sqrt(2 * math.pi)


@pytest.mark.parametrize("approximate", [False, True])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_gelu_values_and_gradient(approximate, dtype):
    x = (4 * jax.random.normal(jax.random.PRNGKey(0), (3, 257))).astype(dtype)
    cotangent = jax.random.normal(jax.random.PRNGKey(1), x.shape).astype(dtype)
    np.testing.assert_array_equal(np.asarray(gelu(x, approximate), np.float32),
                                  np.asarray(jax.nn.gelu(x, approximate=approximate), np.float32))
    ours = jax.vjp(lambda t: gelu(t, approximate), x)[1](cotangent)[0]
    autodiff = jax.vjp(lambda t: jax.nn.gelu(t, approximate=approximate), x)[1](cotangent)[0]
    assert ours.dtype == autodiff.dtype == dtype
    want = np.asarray(cotangent, np.float64) * _reference_slope(np.asarray(x, np.float64), approximate)
    # ours takes the derivative in float32 and rounds once; autodiff's bf16 path rounds at several steps
    tolerance = 1e-6 if dtype == jnp.float32 else 8e-3  # relative to the largest gradient
    scale = np.abs(want).max()
    error = lambda grad: np.abs(np.asarray(grad, np.float64) - want).max()
    assert error(ours) <= tolerance * scale
    assert error(ours) <= error(autodiff) + 1e-6 * scale


@pytest.mark.parametrize("approximate", [False, True])
def test_gelu_keeps_only_its_input_for_the_backward_pass(approximate):
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 64), jnp.bfloat16)
    residuals = lambda fn: [leaf for leaf in jax.tree.leaves(jax.vjp(fn, x)[1]) if jnp.shape(leaf) == x.shape]
    assert len(residuals(lambda t: gelu(t, approximate))) == 1
    # jax.nn.gelu's own rule keeps more tensors of x's size: what the custom backward removes
    assert len(residuals(lambda t: jax.nn.gelu(t, approximate=approximate))) >= 2
