"""Sharded placement of host batches on a mesh of 8 fake CPU devices (tests/conftest.py sets them up)."""
import jax
import numpy as np
import pytest
from jax.sharding import Mesh, PartitionSpec

from svla_jax.data.errors import DataConfigError
from svla_jax.data.placement import batch_sharding, place_on_mesh


def _batch(b=16):
    rng = np.random.default_rng(0)
    return {
        "images": rng.integers(0, 255, (b, 2, 8, 8, 3), dtype=np.uint8),
        "proprio": rng.normal(size=(b, 8)).astype(np.float32),
        "prompt_tokens": rng.integers(0, 50, (b, 12)).astype(np.int32),
        "prompt_mask": rng.random((b, 12)) > 0.3,
        "actions": rng.normal(size=(b, 4, 7)).astype(np.float32),
    }


def _mesh(shape, names):
    return Mesh(np.array(jax.devices()[: int(np.prod(shape))]).reshape(shape), names)


def test_batch_is_split_over_data_and_fsdp():
    assert jax.device_count() == 8
    mesh = _mesh((2, 4), ("data", "fsdp"))
    batch = _batch(16)
    placed = place_on_mesh(batch, mesh)
    for name, array in placed.items():
        assert array.shape == batch[name].shape and array.dtype == batch[name].dtype
        assert array.sharding.spec == PartitionSpec(("data", "fsdp"))
        np.testing.assert_array_equal(np.asarray(array), batch[name])
        shards = sorted(array.addressable_shards, key=lambda s: s.index[0].start)
        assert len(shards) == 8 and len({s.device for s in shards}) == 8
        for k, shard in enumerate(shards):  # each device holds its own 2 consecutive samples
            assert shard.data.shape[0] == 2
            np.testing.assert_array_equal(np.asarray(shard.data), batch[name][2 * k: 2 * k + 2])


def test_other_mesh_axes_replicate_the_batch():
    mesh = _mesh((2, 2, 2), ("data", "fsdp", "tensor"))
    placed = place_on_mesh(_batch(8), mesh)
    shards = placed["actions"].addressable_shards
    assert len(shards) == 8 and all(s.data.shape[0] == 2 for s in shards)
    assert len({s.index[0].start for s in shards}) == 4  # 4 distinct slices, each on 2 devices


def test_sharded_batch_feeds_a_jitted_step():
    mesh = _mesh((4, 2), ("data", "fsdp"))
    placed = place_on_mesh(_batch(16), mesh)
    total = jax.jit(lambda b: b["actions"].sum() + b["proprio"].sum())(placed)
    np.testing.assert_allclose(float(total), _batch(16)["actions"].sum() + _batch(16)["proprio"].sum(), rtol=1e-5)


def test_placement_errors_name_the_fix():
    with pytest.raises(DataConfigError, match=r"lack batch axes \['fsdp'\]"):
        batch_sharding(_mesh((8,), ("data",)))
    assert batch_sharding(_mesh((8,), ("data",)), batch_axes=("data",)).spec == PartitionSpec(("data",))
    with pytest.raises(DataConfigError, match="multiple of 8"):
        place_on_mesh(_batch(12), _mesh((2, 4), ("data", "fsdp")))
