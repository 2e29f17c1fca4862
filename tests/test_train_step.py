"""The train step: a (2, 4) mesh equals 1 device, pmap equals jit, gradient accumulation equals the
full batch, only trainable leaves change and carry optimizer state; sharding rules."""
import functools

import flax.traverse_util as traverse_util
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec

from svla_jax import sharding
from svla_jax.config_loader import load_config
from svla_jax.models.policy import example_batch
from svla_jax.trainable import trainable_mask
from train import loop
from train.step import pmap_train_step, replicate, shard_for_pmap

from model_helpers import config_path


def _config(**overrides):
    return load_config(config_path("semanticvla"), [f"{k}={v}" for k, v in overrides.items()])


def _run(config, mesh, steps=2):
    setup = loop.build(config, mesh)
    state = setup.init(jax.random.PRNGKey(0))
    batch = example_batch(setup.model_config, 8, config.prompt_len, config.text_len, key=jax.random.PRNGKey(1))
    batch = jax.device_get(batch)
    losses = []
    for _ in range(steps):
        state, metrics = setup.step(state, batch, jax.random.PRNGKey(2))
        losses.append(float(metrics["loss"]))
    return setup, jax.device_get(state), losses


def _flat(tree):
    return traverse_util.flatten_dict(tree)


def _assert_trees_close(a, b, atol):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for path in fa:
        np.testing.assert_allclose(np.asarray(fa[path], np.float32), np.asarray(fb[path], np.float32), atol=atol,
                                   rtol=0, err_msg="/".join(path))


@functools.lru_cache(maxsize=None)
def reference_run(noise: bool = True):
    """(setup, state, losses) of 2 steps on 1 device; shared with test_train_multiprocess."""
    config = _config() if noise else _config(**{"model.similarity_noise_std": 0.0})
    return _run(config, sharding.make_mesh({"data": 1, "fsdp": 1}))


@pytest.fixture(scope="module")
def one_device():
    return reference_run(True)


def test_mesh_2x4_equals_one_device(one_device):
    config = _config()
    mesh = sharding.make_mesh({"data": 2, "fsdp": 4})
    setup, state, losses = _run(config, mesh)
    counts = sharding.describe(setup.shardings, setup.abstract_state)
    assert counts["sharded"] > 0 and counts["replicated"] > 0  # both kinds of leaf occur in the tiny model
    _, reference, reference_losses = one_device
    np.testing.assert_allclose(losses, reference_losses, atol=1e-5, rtol=0)
    assert losses[1] != losses[0]  # the second step saw updated parameters
    _assert_trees_close(state.trainable, reference.trainable, 1e-5)


def test_only_trainable_leaves_change_and_have_optimizer_state(one_device):
    setup, state, _ = one_device
    fresh = jax.device_get(setup.init(jax.random.PRNGKey(0)))
    mask = _flat(trainable_mask(state.params, setup.model_config))
    assert set(_flat(state.trainable)) == {p for p, m in mask.items() if m}
    assert set(_flat(state.frozen)) == {p for p, m in mask.items() if not m}
    _assert_trees_close(state.frozen, fresh.frozen, 0.0)  # bit-identical
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state.trainable))
    changed = [p for p, x in _flat(state.trainable).items() if not np.array_equal(x, _flat(fresh.trainable)[p])]
    assert len(changed) > len(_flat(state.trainable)) // 2
    n_trainable = sum(x.size for x in jax.tree.leaves(state.trainable))
    moments = sum(x.size for x in jax.tree.leaves(state.opt_state) if x.ndim > 0)
    assert moments == 2 * n_trainable  # Adam's mu and nu, for trainable leaves only
    assert int(state.step) == 2


def test_pmap_equals_jit():
    config = _config(**{"model.similarity_noise_std": 0.0})  # per-device noise draws would differ from global ones
    setup, reference, reference_losses = reference_run(noise=False)
    devices = jax.local_devices()[:4]
    step = pmap_train_step(setup.model, setup.optimizer, setup.schedule)
    state = replicate(jax.device_get(setup.init(jax.random.PRNGKey(0))), devices)
    batch = example_batch(setup.model_config, 8, config.prompt_len, config.text_len, key=jax.random.PRNGKey(1))
    batch = shard_for_pmap(jax.device_get(batch), len(devices))
    losses = []
    for _ in range(2):
        state, metrics = step(state, batch, jax.random.PRNGKey(2))
        losses.append(float(metrics["loss"][0]))
    np.testing.assert_allclose(losses, reference_losses, atol=1e-5, rtol=0)
    _assert_trees_close(jax.tree.map(lambda x: x[0], jax.device_get(state.trainable)), reference.trainable, 1e-5)


def test_gradient_accumulation_equals_full_batch():
    base = {"model.similarity_noise_std": 0.0}
    mesh = sharding.make_mesh({"data": 1, "fsdp": 1})
    _, full, full_losses = reference_run(noise=False)
    _, accumulated, accumulated_losses = _run(_config(**base, **{"train.accum_steps": 2}), mesh)
    np.testing.assert_allclose(accumulated_losses, full_losses, atol=1e-5, rtol=0)
    _assert_trees_close(accumulated.trainable, full.trainable, 1e-5)


def test_sharding_rules():
    mesh = sharding.make_mesh({"data": 2, "fsdp": 4})
    tree = {"big": jax.ShapeDtypeStruct((6, 4096), jnp.float32), "odd": jax.ShapeDtypeStruct((1023, 1025), jnp.float32),
            "small": jax.ShapeDtypeStruct((8, 8), jnp.float32), "forced": jax.ShapeDtypeStruct((8, 8), jnp.float32),
            "pinned": jax.ShapeDtypeStruct((8, 4096), jnp.float32), "scalar": jax.ShapeDtypeStruct((), jnp.int32)}
    cfg = {"min_fsdp_size": 4096, "rules": [["^forced$", "fsdp"], ["^pinned$", "replicate"]]}
    specs = {k: v.spec for k, v in sharding.tree_shardings(tree, mesh, cfg).items()}
    assert specs == {"big": PartitionSpec(None, "fsdp"), "odd": PartitionSpec(), "small": PartitionSpec(),
                     "forced": PartitionSpec("fsdp", None), "pinned": PartitionSpec(), "scalar": PartitionSpec()}
    with pytest.raises(ValueError, match="splits a dim of 6"):
        sharding.tree_shardings(tree, mesh, {"rules": [["^big$", ["fsdp", None]]]})
    with pytest.raises(ValueError, match="exceeds the 8 devices"):
        sharding.make_mesh({"data": 4, "fsdp": 4})
    assert sharding.mesh_shape({"data": -1, "fsdp": 2}, 8) == (4, 2)


def test_global_arrays_places_local_values_with_the_asked_shardings():
    from svla_jax import sharding

    mesh = sharding.make_mesh({"data": 2, "fsdp": 4})
    tree = {"w": jnp.arange(64.0).reshape(8, 8), "b": jnp.arange(3.0)}
    wanted = {"w": jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("fsdp", None)),
              "b": sharding.replicated(mesh)}
    placed = sharding.global_arrays(tree, wanted)
    for name in tree:
        assert placed[name].sharding.is_equivalent_to(wanted[name], tree[name].ndim)
        np.testing.assert_array_equal(np.asarray(placed[name]), np.asarray(tree[name]))
    one = jax.sharding.SingleDeviceSharding(tree["b"].devices().pop())
    assert sharding.global_arrays({"b": tree["b"]}, {"b": one})["b"] is tree["b"]  # no copy
