"""Random weights of a model's shapes for benchmarks, without compiling the model's initialiser.

A full-size SemanticVLA has ~2,300 parameter leaves. One jitted program that draws all of them (the
model's own `init`, or a single jit over every leaf) holds ~2,300 separate RNG fusions and takes
minutes to compile (measured: over 7 minutes on an H100, 283 s on the 2-core CPU with the 'rbg'
generator). The leaves come in ~60 distinct shapes, so one small jitted generator per (shape, dtype)
compiles in seconds and is reused across the LLM's and the towers' layers.
"""
from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp


@functools.lru_cache(maxsize=None)
def _normal(shape: tuple[int, ...], dtype: Any, scale: float):
    return jax.jit(lambda key: (scale * jax.random.normal(key, shape, jnp.float32)).astype(dtype))


def random_params(abstract: Any, key: jax.Array | None = None, scale: float = 0.02) -> Any:
    """A tree of ShapeDtypeStructs (e.g. from jax.eval_shape of the initialiser) -> the same tree of
    N(0, scale^2) arrays of those shapes and dtypes, on the default device."""
    leaves, treedef = jax.tree.flatten(abstract)
    keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, len(leaves))
    arrays = [_normal(tuple(leaf.shape), jnp.dtype(leaf.dtype), scale)(k) for k, leaf in zip(keys, leaves)]
    return jax.block_until_ready(jax.tree.unflatten(treedef, arrays))
