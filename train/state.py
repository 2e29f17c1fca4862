"""The train state: a pytree of (step, fp32 trainable master params, frozen params, optimizer state).

Params are split by `svla_jax.trainable.trainable_mask` (SPEC section 2's LoRA and freeze rules):
optimizer state exists only for the trainable leaves, which are kept in float32 (the master copy; the
model casts them to its compute dtype, model.dtype, inside each layer). Frozen leaves may be stored in
a lower precision (train.frozen_dtype, e.g. bfloat16 for the 7B base weights: half the memory, and the
same numbers the bf16 compute would see). Both halves are nested dicts with the paths of the full
param tree; `merge_params(state.trainable, state.frozen)` rebuilds it.
"""
from __future__ import annotations

from typing import Any

import flax.struct
import flax.traverse_util as traverse_util
import jax
import jax.numpy as jnp
import optax

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


class TrainState(flax.struct.PyTreeNode):
    step: jax.Array          # int32 []: optimizer steps done (the next batch is the data pipeline's batch(step))
    trainable: Any           # {path...: float32 array}: master copy of the trained leaves
    frozen: Any              # {path...: array}: leaves that never change
    opt_state: optax.OptState  # over `trainable` only

    @property
    def params(self) -> dict:
        return merge_params(self.trainable, self.frozen)


def split_params(params: Any, mask: Any) -> tuple[dict, dict]:
    """(trainable, frozen): two nested dicts whose leaves partition `params` by the bool tree `mask`."""
    flat = traverse_util.flatten_dict(dict(params))
    flat_mask = traverse_util.flatten_dict(dict(mask))
    if flat.keys() != flat_mask.keys():
        raise ValueError("the trainable mask does not have the param tree's paths")
    trainable = {p: v for p, v in flat.items() if flat_mask[p]}
    frozen = {p: v for p, v in flat.items() if not flat_mask[p]}
    return traverse_util.unflatten_dict(trainable), traverse_util.unflatten_dict(frozen)


def merge_params(trainable: Any, frozen: Any) -> dict:
    flat = traverse_util.flatten_dict(dict(frozen))
    flat.update(traverse_util.flatten_dict(dict(trainable)))
    return traverse_util.unflatten_dict(flat)


def resolve_dtype(name: str | None, default: str):
    name = name or default
    if name not in DTYPES:
        raise ValueError(f"dtype {name!r} is not one of {sorted(DTYPES)}")
    return DTYPES[name]


def create_state(params: Any, mask: Any, optimizer: optax.GradientTransformation, frozen_dtype=None) -> TrainState:
    """A fresh state at step 0: trainable leaves as float32 masters, floating frozen leaves cast to `frozen_dtype`."""
    trainable, frozen = split_params(params, mask)
    trainable = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), trainable)
    if frozen_dtype is not None:
        frozen = jax.tree.map(lambda x: jnp.asarray(x, frozen_dtype) if jnp.issubdtype(x.dtype, jnp.floating)
                              else jnp.asarray(x), frozen)
    return TrainState(step=jnp.zeros((), jnp.int32), trainable=trainable, frozen=frozen,
                      opt_state=optimizer.init(trainable))
