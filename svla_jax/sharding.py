"""Device mesh and parameter sharding: a ('data', 'fsdp') mesh and big_vision-style regex rules.

config.mesh fields:
  data          size of the 'data' axis (pure data parallelism); -1: all devices left after fsdp
  fsdp          size of the 'fsdp' axis (batch split too, and large arrays sharded over it); -1: the rest
  min_fsdp_size arrays with at least this many elements are sharded over 'fsdp' by default (2**18)
  rules         [[regex, action], ...] on leaf paths ('trainable/llm/layers_0/mlp/up_proj/kernel',
                'opt_state/0/mu/...'), first match wins; action 'fsdp' (shard the largest dim that
                'fsdp' divides), 'replicate', or a PartitionSpec as a list ([None, 'fsdp']).
                Leaves no rule matches fall back to: 'fsdp' when size >= min_fsdp_size, else replicate.

The batch is split over ('data', 'fsdp') jointly (svla_jax.data.placement), so every device computes
B / (data * fsdp) samples; FSDP gathers a sharded weight where a layer uses it.
"""
from __future__ import annotations

import re
from typing import Any, Mapping, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from svla_jax.config_loader import ConfigError

AXES = ("data", "fsdp")
DEFAULT_MIN_FSDP_SIZE = 2**18
AUTO = (jax.sharding.AxisType.Auto,) * 2  # shardings of intermediates left to XLA


def _get(mesh_config, name, default):
    if mesh_config is None:
        return default
    value = mesh_config.get(name, default) if hasattr(mesh_config, "get") else getattr(mesh_config, name, default)
    return default if value is None else value


def mesh_shape(mesh_config, num_devices: int) -> tuple[int, int]:
    """(data, fsdp) sizes for `num_devices`, resolving one -1; an error names the sizes that do not fit."""
    data, fsdp = int(_get(mesh_config, "data", -1)), int(_get(mesh_config, "fsdp", 1))
    if data == -1 and fsdp == -1:
        raise ConfigError("mesh.data and mesh.fsdp are both -1; set at least one of them to a size")
    for name, size in (("data", data), ("fsdp", fsdp)):
        if size == 0 or size < -1:
            raise ConfigError(f"mesh.{name} = {size}; use a positive size or -1 (all remaining devices)")
    if data == -1 or fsdp == -1:
        known = fsdp if data == -1 else data
        if num_devices % known:
            raise ConfigError(f"{num_devices} devices do not split into mesh axes of size {known}; "
                              f"set mesh.data * mesh.fsdp to a divisor of {num_devices}")
        data, fsdp = (num_devices // known, fsdp) if data == -1 else (data, num_devices // known)
    if data * fsdp > num_devices:
        raise ConfigError(f"mesh.data * mesh.fsdp = {data} * {fsdp} = {data * fsdp} exceeds the {num_devices} devices; "
                          f"shrink them or use -1 for one axis")
    return data, fsdp


def make_mesh(mesh_config=None, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """Mesh with axes ('data', 'fsdp') sized by `mesh_config` over `devices` (default: all devices).

    With fewer axis slots than devices (e.g. data=1, fsdp=1 on 8) the first data * fsdp devices are used.
    """
    devices = list(jax.devices() if devices is None else devices)
    data, fsdp = mesh_shape(mesh_config, len(devices))
    if data * fsdp == len(devices) and devices == list(jax.devices()):
        return jax.make_mesh((data, fsdp), AXES, axis_types=AUTO)
    return Mesh(np.asarray(devices[:data * fsdp]).reshape(data, fsdp), AXES, axis_types=AUTO)


def _path_name(path) -> str:
    parts = []
    for key in path:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return "/".join(parts)


def fsdp_spec(shape: Sequence[int], fsdp_size: int) -> PartitionSpec:
    """Shard the largest dim that `fsdp_size` divides over 'fsdp'; replicate if none does."""
    if fsdp_size <= 1 or not shape:
        return PartitionSpec()
    for dim in sorted(range(len(shape)), key=lambda d: -shape[d]):
        if shape[dim] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[dim] = "fsdp"
            return PartitionSpec(*spec)
    return PartitionSpec()


def leaf_spec(name: str, shape: Sequence[int], mesh: Mesh, rules: Sequence, min_fsdp_size: int) -> PartitionSpec:
    fsdp_size = mesh.shape["fsdp"]
    for pattern, action in rules:
        if re.search(pattern, name):
            break
    else:
        action = "fsdp" if int(np.prod(shape, dtype=np.int64)) >= min_fsdp_size else "replicate"
    if action == "fsdp":
        return fsdp_spec(shape, fsdp_size)
    if action == "replicate":
        return PartitionSpec()
    if isinstance(action, (list, tuple)):
        spec = PartitionSpec(*action)
        if len(spec) > len(shape):
            raise ValueError(f"sharding rule {pattern!r} gives {spec} to {name} of shape {tuple(shape)}: too many dims")
        for dim, axis in zip(shape, spec):
            size = 1 if axis is None else int(np.prod([mesh.shape[a] for a in (axis if isinstance(axis, tuple) else (axis,))]))
            if dim % size:
                raise ValueError(f"sharding rule {pattern!r} splits a dim of {dim} of {name} {tuple(shape)} "
                                 f"over mesh axes {axis} of size {size}; use 'fsdp' or 'replicate' for it")
        return spec
    raise ValueError(f"sharding rule action {action!r} for {pattern!r} is not 'fsdp', 'replicate' or a list "
                     f"like [None, 'fsdp']")


def tree_shardings(tree: Any, mesh: Mesh, mesh_config=None) -> Any:
    """NamedShardings for every leaf of `tree` (arrays or ShapeDtypeStructs), by path rules and size."""
    rules = [tuple(r) for r in _get(mesh_config, "rules", [])]
    for rule in rules:
        if len(rule) != 2:
            raise ValueError(f"mesh.rules entry {rule!r} is not [regex, action]")
        re.compile(rule[0])
    min_size = int(_get(mesh_config, "min_fsdp_size", DEFAULT_MIN_FSDP_SIZE))
    return jax.tree_util.tree_map_with_path(
        lambda path, leaf: NamedSharding(mesh, leaf_spec(_path_name(path), np.shape(leaf), mesh, rules, min_size)),
        tree)


def global_arrays(tree: Any, shardings: Any) -> Any:
    """Host-local arrays holding the same values on every process (e.g. an initialiser run with the
    same key everywhere) -> global jax.Arrays with `shardings` (a matching tree of NamedShardings).
    Leaf by leaf, so at most one local leaf is held twice; a leaf already placed as asked is kept as is."""
    leaves, treedef = jax.tree.flatten(tree)
    targets = treedef.flatten_up_to(shardings)
    placed = []
    for i, target in enumerate(targets):
        local, leaves[i] = leaves[i], None
        if isinstance(local, jax.Array) and local.sharding.is_equivalent_to(target, local.ndim):
            placed.append(local)  # already where it belongs (one device): no copy
        else:
            placed.append(jax.make_array_from_callback(np.shape(local), target, lambda index, v=local: v[index]))
        del local
    return jax.tree.unflatten(treedef, placed)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """dim 0 split over ('data', 'fsdp') jointly, as svla_jax.data.placement places batches."""
    return NamedSharding(mesh, PartitionSpec(AXES))


def describe(shardings: Any, tree: Any) -> Mapping[str, int]:
    """{'sharded': n, 'replicated': m} leaf counts (for the start-up log)."""
    counts = {"sharded": 0, "replicated": 0}
    for sharding in jax.tree.leaves(shardings, is_leaf=lambda x: isinstance(x, NamedSharding)):
        counts["sharded" if any(a is not None for a in sharding.spec) else "replicated"] += 1
    return counts
