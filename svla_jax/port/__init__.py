"""Weight porting from PyTorch checkpoints into the Flax SemanticVLA (GitHub issue 3).

    python -m svla_jax.port --src PATH --format FORMAT --out DIR [--verify] [--set dino.num_heads=16 ...]

Formats: openvla, hf-siglip, hf-dinov2, hf-llama, timm-vit, svla-torch (see docs/PORTING.md).

API:
  port(src, fmt, out=None, ...) -> PortResult(flat, meta, plan)   stream, map, check, write DIR
  load_ported(dir) -> (params {sub-model: subtree}, meta)          read DIR back
  merge_into(params, ported) -> params                             overlay onto a fresh policy tree
  export_torch(result_or_plan, flat) -> {torch key: array}         Flax -> PyTorch layout (round trip)
"""
from __future__ import annotations

import dataclasses
import pathlib
import time

import numpy as np

from svla_jax.port.checkpoint import load_ported, merge_into, save_ported
from svla_jax.port.formats import FORMATS, build_spec, parse_overrides
from svla_jax.port.mapping import Plan, PortError, apply, export, plan

__all__ = ["FORMATS", "PortError", "PortResult", "port", "load_ported", "merge_into", "export_torch"]


@dataclasses.dataclass
class PortResult:
    flat: dict[str, np.ndarray]  # 'dino/blocks_0/attn/qkv/kernel' -> array (source dtype)
    meta: dict  # what port_config.json holds
    plan: Plan


def port(src, fmt: str, out=None, overrides=(), fill: str | None = None, lora: str = "merge",
         base: str | None = None) -> PortResult:
    """Ports `src` (file or directory) of format `fmt`; writes DIR=`out` when given.

    overrides: ['dino.num_heads=16', 'dino.image_size=224'] for sizes a checkpoint does not record.
    fill: timm-vit only, 'dino' or 'siglip' (default: 'dino' when the state dict has a cls_token).
    lora / base: svla-torch only: 'merge' adapters into `base` (an OpenVLA checkpoint) or 'keep' them.
    """
    started = time.time()
    spec = build_spec(src, fmt, parse_overrides(overrides), fill=fill, lora=lora, base=base)
    shapes = {k: spec.source.shape(k) for k in spec.source.keys}
    the_plan = plan(shapes, spec.table, spec.expected, spec.allow_unfilled, where=f"{src} as {fmt}")
    flat = apply(the_plan, spec.read, spec.source.order)
    meta = dict(
        format=fmt, source=str(pathlib.Path(src).absolute()), fills=spec.fills, configs=spec.configs,
        dtypes=sorted({str(a.dtype) for a in flat.values()}), ignored_keys=the_plan.ignored,
        unfilled=the_plan.unfilled, notes=spec.notes, lora=spec.configs.get("lora"),
        num_params=int(sum(a.size for a in flat.values())), port_seconds=round(time.time() - started, 2),
        overrides=list(overrides), fill=fill, base=None if base is None else str(pathlib.Path(base).absolute()),
    )
    if out is not None:
        save_ported(out, flat, meta)
    return PortResult(flat, meta, the_plan)


def export_torch(result: PortResult, flat: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Flax leaves (default: the port's own) -> {source key: array in the source layout}."""
    return export(result.plan, result.flat if flat is None else flat)
