"""The ported checkpoint on disk, and overlaying it onto a freshly initialised policy.

Layout of DIR:
  DIR/params/            Orbax PyTree checkpoint (StandardCheckpointer) of {sub-model: flax params subtree},
                         leaves stored in the source dtype (bf16 stays bf16; merge_into casts to the target's)
  DIR/port_config.json   {"format", "source", "fills": [...], "configs": {sub-model: sizes}, "dtypes",
                         "ignored_keys": {key: reason}, "unfilled": [...], "notes": [...], "lora": ... }
"""
from __future__ import annotations

import contextlib
import inspect
import json
import pathlib
import re
from typing import Any, Mapping, Sequence

import flax
import jax
import numpy as np

PARAMS_DIR = "params"
CONFIG_FILE = "port_config.json"
# Ported leaves the policy's param tree does not have, by design: the policy takes DINOv2 features
# before the final LayerNorm, so `dino/norm` exists only in the plain tower (kept for --verify).
POLICY_UNUSED = (r"dino/norm/.*",)
WRITE_CHUNK_BYTES = 64 * 2**20  # zarr chunk size: bounds the per-write encode buffers


def save_ported(out: str | pathlib.Path, flat: dict[str, np.ndarray], meta: dict) -> pathlib.Path:
    """flat {'dino/blocks_0/attn/qkv/kernel': array} -> DIR/params (Orbax) + DIR/port_config.json."""
    import orbax.checkpoint as ocp

    out = pathlib.Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    if (out / PARAMS_DIR).exists():
        raise FileExistsError(f"{out / PARAMS_DIR} already exists; choose an empty --out directory")
    tree = flax.traverse_util.unflatten_dict({tuple(k.split("/")): v for k, v in flat.items()})
    save_args = jax.tree.map(lambda _: ocp.SaveArgs(chunk_byte_size=WRITE_CHUNK_BYTES), tree)
    # Memory: Orbax's numpy handler deep-copies every host array before an async write, and OCDBT buffers
    # the written chunks; either doubles the resident set of a 15 GB port. The arrays here are private
    # and never modified, so they are written in place, into a plain zarr (non-OCDBT) PyTree checkpoint.
    handler = ocp.StandardCheckpointHandler(use_ocdbt=False)
    with _numpy_written_in_place():
        ocp.Checkpointer(handler).save(out / PARAMS_DIR, args=ocp.args.StandardSave(tree, save_args=save_args))
    (out / CONFIG_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True))
    return out


@contextlib.contextmanager
def _numpy_written_in_place():
    from orbax.checkpoint import type_handlers

    if "deepcopy_host_arrays" not in inspect.signature(type_handlers.NumpyHandler).parameters:
        # an older Orbax (0.12.4 has no such option) copies every host array before writing: it still
        # saves correctly, with the copy's memory
        yield
        return
    previous = type_handlers.get_type_handler(np.ndarray)
    type_handlers.register_type_handler(np.ndarray, type_handlers.NumpyHandler(deepcopy_host_arrays=False),
                                        override=True)
    try:
        yield
    finally:
        type_handlers.register_type_handler(np.ndarray, previous, override=True)


def load_ported(directory: str | pathlib.Path) -> tuple[dict, dict]:
    """DIR -> (params {sub-model: subtree of numpy arrays}, meta from port_config.json)."""
    import orbax.checkpoint as ocp

    directory = pathlib.Path(directory).absolute()
    if not (directory / CONFIG_FILE).exists() or not (directory / PARAMS_DIR).exists():
        raise FileNotFoundError(f"{directory} is not a ported checkpoint (needs {PARAMS_DIR}/ and {CONFIG_FILE}); "
                                f"make one with python -m svla_jax.port --src ... --format ... --out {directory}")
    meta = json.loads((directory / CONFIG_FILE).read_text())
    params = ocp.StandardCheckpointer().restore(directory / PARAMS_DIR)  # saved numpy leaves come back as numpy
    return _plain(params), meta


def _plain(tree):
    if isinstance(tree, Mapping):
        return {k: _plain(v) for k, v in tree.items()}
    return np.asarray(tree)


def merge_into(params: Mapping[str, Any], ported: Mapping[str, Any], unused_ok: Sequence[str] = POLICY_UNUSED,
               lora_scale: float | None = None, meta: Mapping | None = None) -> dict:
    """Overlays `ported` ({sub-model: subtree}) onto a fresh full param tree and returns the new tree.

    Every ported leaf must exist in `params` with the same shape (else ValueError naming the path and
    both shapes); leaves matched by `unused_ok` regexes are skipped. Leaves `ported` lacks (LoRA adapters
    of a base-weight port, a LlamaModel's lm_head) keep their initial values. Ported leaves are cast to
    the dtype of the leaf they replace. With `meta` of a port that kept LoRA adapters, `lora_scale` (the
    model's alpha / rank) must equal the adapter's, or the adapters would be applied at the wrong scale.
    """
    if meta and (meta.get("lora") or {}).get("mode") == "keep" and lora_scale is not None:
        source_scale = meta["lora"]["alpha"] / meta["lora"]["rank"]
        if not np.isclose(source_scale, lora_scale):
            raise ValueError(f"the ported LoRA adapters have scale alpha/r = {source_scale}, the model "
                             f"{lora_scale}: set model.lora.alpha = {lora_scale and source_scale * meta['lora']['rank']} "
                             f"and rank {meta['lora']['rank']}, or port with --lora merge")
    target = flax.traverse_util.flatten_dict(_plain_dict(params), sep="/")
    source = flax.traverse_util.flatten_dict(_plain_dict(ported), sep="/")
    skip = [re.compile(p) for p in unused_ok]
    errors, merged = [], dict(target)
    for path, value in source.items():
        if path not in target:
            if any(s.fullmatch(path) for s in skip):
                continue
            parent = path.rsplit("/", 2)[0]
            near = sorted(p for p in target if p.startswith(parent + "/"))[:6]
            errors.append(f"ported {path} has no place in the model (under {parent}/ it has {near}); the model "
                          f"config differs from the checkpoint's (e.g. layer_scale, map_head, LoRA rank)")
            continue
        if tuple(np.shape(value)) != tuple(np.shape(target[path])):
            errors.append(f"{path}: ported shape {tuple(np.shape(value))} != model shape {tuple(np.shape(target[path]))}")
            continue
        merged[path] = np.asarray(value).astype(target[path].dtype)
    if errors:
        raise ValueError(f"cannot merge the ported params ({len(errors)} problem(s)):\n  " + "\n  ".join(errors[:30]))
    return flax.traverse_util.unflatten_dict(merged, sep="/")


def _plain_dict(tree):
    if hasattr(tree, "items"):
        return {k: _plain_dict(v) for k, v in tree.items()}
    return tree
