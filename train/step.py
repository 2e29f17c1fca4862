"""The pure train step, and its two parallel forms: jit over a ('data', 'fsdp') mesh, and pmap over 'data'.

    step_fn = make_train_step(model, optimizer, schedule, accum_steps)
    state, metrics = step_fn(state, batch, rng)     # pure: state, batch (global [B, ...]), rng key

Batch layout is the model's (svla_jax.models.policy), B = the global batch. The loss is the L1 of
the policy's normalised actions; with accum_steps = A > 1 the batch is cut into A micro-batches of
B / A samples (sample i goes to micro-batch i % A, so every device keeps its own samples) and the
gradients are averaged over a lax.scan, which equals one step on the whole batch. metrics: loss (mean
L1 over the batch), learning_rate (of this update), grad_norm (global L2 norm of the gradient).
Randomness (the ID-Pruner's similarity noise) comes from fold_in(rng, step) and, per micro-batch,
fold_in(that, i): a run is reproducible from (rng, step).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from svla_jax.config_loader import ConfigError
from svla_jax.models.policy import SemanticVLA, loss_fn
from svla_jax.sharding import batch_sharding, replicated
from train.state import TrainState, merge_params

Metrics = dict[str, jax.Array]


def microbatches(batch: dict[str, jax.Array], accum_steps: int) -> dict[str, jax.Array]:
    """{k: [B, ...]} -> {k: [A, B / A, ...]} with micro-batch i = samples i, i + A, i + 2A, ..."""
    out = {}
    for key, value in batch.items():
        size = value.shape[0]
        if size % accum_steps:
            raise ValueError(f"batch of {size} ('{key}') does not split into train.accum_steps = {accum_steps} "
                             f"micro-batches; make the global batch a multiple of {accum_steps}")
        out[key] = jnp.swapaxes(value.reshape((size // accum_steps, accum_steps) + value.shape[1:]), 0, 1)
    return out


def make_train_step(model: SemanticVLA, optimizer: optax.GradientTransformation, schedule: optax.Schedule,
                    accum_steps: int = 1, axis_name: str | None = None
                    ) -> Callable[[TrainState, dict, jax.Array], tuple[TrainState, Metrics]]:
    """train_step(state, batch, rng) -> (state, metrics). With `axis_name` (inside pmap / shard_map) the
    loss and gradients are averaged over that axis, each device holding an equal share of the batch."""
    if accum_steps < 1:
        raise ConfigError(f"train.accum_steps must be >= 1, got {accum_steps}")

    def train_step(state: TrainState, batch: dict, rng: jax.Array) -> tuple[TrainState, Metrics]:
        rng = jax.random.fold_in(rng, state.step)

        def micro_loss(trainable, micro, key):
            params = merge_params(trainable, state.frozen)
            return loss_fn(model, params, micro, train=True, rngs={"noise": key})

        grad_fn = jax.value_and_grad(micro_loss)
        if accum_steps == 1:
            loss, grads = grad_fn(state.trainable, batch, rng)
        else:
            def body(carry, inputs):
                index, micro = inputs
                loss_sum, grad_sum = carry
                loss, grads = grad_fn(state.trainable, micro, jax.random.fold_in(rng, index))
                return (loss_sum + loss, jax.tree.map(jnp.add, grad_sum, grads)), None

            zeros = jax.tree.map(jnp.zeros_like, state.trainable)
            (loss, grads), _ = jax.lax.scan(body, (jnp.zeros((), jnp.float32), zeros),
                                            (jnp.arange(accum_steps), microbatches(batch, accum_steps)))
            loss = loss / accum_steps
            grads = jax.tree.map(lambda g: g / accum_steps, grads)
        if axis_name is not None:
            loss, grads = jax.lax.pmean((loss, grads), axis_name)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
        trainable = optax.apply_updates(state.trainable, updates)
        metrics = dict(loss=loss, learning_rate=jnp.asarray(schedule(state.step), jnp.float32),
                       grad_norm=optax.tree.norm(grads))
        return state.replace(step=state.step + 1, trainable=trainable, opt_state=opt_state), metrics

    return train_step


def jit_train_step(train_step: Callable, mesh: jax.sharding.Mesh, state_shardings: Any) -> Callable:
    """jit with the state's shardings in and out (donated), the batch split over ('data', 'fsdp')."""
    return jax.jit(train_step, in_shardings=(state_shardings, batch_sharding(mesh), replicated(mesh)),
                   out_shardings=(state_shardings, replicated(mesh)), donate_argnums=0)


def pmap_train_step(model: SemanticVLA, optimizer: optax.GradientTransformation, schedule: optax.Schedule,
                    accum_steps: int = 1, axis_name: str = "data") -> Callable:
    """The same step under jax.pmap: state replicated (leading device axis), batch [devices, B / devices, ...]."""
    step = make_train_step(model, optimizer, schedule, accum_steps, axis_name=axis_name)
    return jax.pmap(step, axis_name=axis_name, in_axes=(0, 0, None), donate_argnums=0)


def shard_for_pmap(batch: dict, num_devices: int) -> dict:
    """{k: [B, ...]} -> {k: [num_devices, B / num_devices, ...]} (contiguous blocks, as the mesh splits it)."""
    out = {}
    for key, value in batch.items():
        if value.shape[0] % num_devices:
            raise ValueError(f"batch of {value.shape[0]} ('{key}') does not split over {num_devices} devices")
        out[key] = value.reshape((num_devices, value.shape[0] // num_devices) + value.shape[1:])
    return out


def replicate(tree: Any, devices) -> Any:
    """Each leaf [...] -> [len(devices), ...] with one copy per device (pmap's layout of replicated state)."""
    return jax.device_put(jax.tree.map(lambda x: np.stack([np.asarray(x)] * len(devices)), tree),
                          jax.sharding.NamedSharding(jax.sharding.Mesh(np.asarray(devices), ("pmap",)),
                                                     jax.sharding.PartitionSpec("pmap")))
