"""GELU whose backward pass recomputes its derivative from the input alone.

    y = gelu(x, approximate)     # = jax.nn.gelu(x, approximate), x [...] -> [...]

Differentiated by JAX, jax.nn.gelu keeps two residuals of x's size for the backward pass, x and the erfc
(or tanh) term, and in a train step XLA's forward GELU kernel writes both. Here the backward pass
recomputes the term from x in float32, so the forward writes one residual fewer and the backward reads
one fewer: one [tokens, mlp_dim] tensor each way per tower MLP (docs/BENCHMARKS.md, "Fewer bytes per
train step"). The forward values are jax.nn.gelu's.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

_TANH_COEFF = 0.044715


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def gelu(x: jax.Array, approximate: bool = False) -> jax.Array:
    return jax.nn.gelu(x, approximate=approximate)


def _gelu_fwd(x, approximate):
    return gelu(x, approximate), x


def _gelu_bwd(approximate, x, d_y):
    x32 = x.astype(jnp.float32)
    if approximate:  # d/dx of x/2 (1 + tanh(c (x + a x^3)))
        c = math.sqrt(2.0 / math.pi)
        inner = c * (x32 + _TANH_COEFF * x32 ** 3)
        sech2 = 1.0 / jnp.square(jnp.cosh(inner))  # 1 - tanh^2 without its cancellation where tanh -> +-1
        slope = 0.5 * (1.0 + jnp.tanh(inner)) + 0.5 * x32 * sech2 * c * (1.0 + 3.0 * _TANH_COEFF * x32 * x32)
    else:  # Phi(x) + x phi(x)
        slope = 0.5 * jax.lax.erfc(-x32 * math.sqrt(0.5)) + x32 * jnp.exp(-0.5 * x32 * x32) / math.sqrt(2.0 * math.pi)
    return ((d_y.astype(jnp.float32) * slope).astype(d_y.dtype),)


gelu.defvjp(_gelu_fwd, _gelu_bwd)
