"""A policy for evaluation from a training run or a ported checkpoint: config, params, statistics, tokenizers.

    policy = load_policy("runs/svla")                                  # latest step of a training workdir
    policy = load_policy("runs/svla/checkpoints/4000")                 # one step
    policy = load_policy("ported/oft", config="configs/openvla_oft.py", assets="ported/oft_assets")

A training checkpoint (svla_jax/checkpoint.py) carries everything: params/ and assets/ (config.json,
dataset_statistics.json, llm_tokenizer/, text_tokenizer/). A `python -m svla_jax.port` directory carries
only weights, so it needs `config` (the variant it was ported for) and `assets` (a directory with
dataset_statistics.json and the two tokenizer directories, e.g. the assets/ of any run on the same data).
Config overrides (`model.dtype=bfloat16`, `model.attention_impl=cudnn`) apply to the model that runs.
The policy runs in the inference layout (adapters merged, LLM projections fused: svla_jax/models/deploy.py)
unless `inference_layout=False` (`python -m eval.main --weights trained`). `int8=True` (`--weights int8`)
also stores the LLM's layer kernels as weight-only int8 (svla_jax/models/quantize.py: half the bytes a
batch-1 step reads, GEMMs in svla_jax/models/int8_matmul.py).
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Iterable, Mapping

import jax
import ml_collections
import numpy as np

from svla_jax.config_loader import apply_override, load_config
from svla_jax.data.statistics import STATISTICS_FILE, load_statistics
from svla_jax.data.tokenization import Tokenizers, load_tokenizers, resolve_pad_id
from svla_jax.evaluation.policy import LoadedPolicy, PolicyLoadError, statistics_for  # noqa: F401  (re-exported)
from svla_jax.models.policy import SemanticVLA, SemanticVLAConfig


def _steps(root: pathlib.Path) -> list[int]:
    """The checkpoint steps under `root` (directories named by their step, holding params/), latest first."""
    return sorted((int(p.name) for p in root.iterdir() if p.name.isdigit() and (p / "params").is_dir()),
                  reverse=True) if root.is_dir() else []


def _step_dir(path: pathlib.Path) -> pathlib.Path | None:
    """The checkpoint step directory that `path` names (a workdir: its latest readable step), or None."""
    if (path / "params").is_dir() and (path / "assets").is_dir():
        return path
    root = path / "checkpoints" if (path / "checkpoints").is_dir() else path
    steps = _steps(root)
    return root / str(steps[0]) if steps else None


def checkpoint_source(checkpoint: str | pathlib.Path) -> str:
    """What `load_policy(checkpoint).source` will be, without loading it: a training workdir's latest readable
    step directory (so it changes as training goes on), else the absolute path itself."""
    path = pathlib.Path(checkpoint).expanduser().absolute()
    return str(_step_dir(path) or path) if path.exists() else str(path)


def _restore_params(directory: pathlib.Path) -> dict:
    """An Orbax PyTree of arrays restored onto the default device in its stored dtypes."""
    import orbax.checkpoint as ocp

    from absl import logging as absl_logging

    checkpointer = ocp.StandardCheckpointer()
    verbosity = absl_logging.get_verbosity()
    try:
        # the step-level _CHECKPOINT_METADATA sits one level up, which Orbax reports as a warning: not news
        absl_logging.set_verbosity(absl_logging.ERROR)
        try:
            metadata = checkpointer.metadata(directory)
        finally:
            absl_logging.set_verbosity(verbosity)
        tree = getattr(metadata, "item_metadata", metadata)
        tree = getattr(tree, "tree", tree)
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=device), tree)
        return checkpointer.restore(directory, target)
    except Exception as error:  # noqa: BLE001  (a truncated or foreign directory: name it)
        # TensorStore appends its whole spec (kilobytes, one line) to the reason: keep the reason only
        reason = str(error).splitlines()[0].split(" See full TensorStore details")[0][:400]
        raise PolicyLoadError(f"cannot restore the params in {directory} (truncated or corrupt?): "
                              f"{type(error).__name__}: {reason}") from error


def _config_from_json(path: pathlib.Path) -> ml_collections.ConfigDict:
    try:
        return ml_collections.ConfigDict(json.loads(path.read_text()))
    except (OSError, ValueError) as error:
        raise PolicyLoadError(f"{path} is not a readable config: {error}") from error


def load_policy(checkpoint: str | pathlib.Path, *, config: str | None = None, assets: str | None = None,
                overrides: Iterable[str] = (), inference_layout: bool = True, int8: bool = False) -> LoadedPolicy:
    """See the module docstring. Errors name the path and what is missing. `inference_layout` merges the
    LoRA adapters and fuses the LLM's projections (svla_jax/models/deploy.py); False keeps the
    checkpoint's layout."""
    path = pathlib.Path(checkpoint).expanduser().absolute()
    if not path.exists():
        raise PolicyLoadError(f"checkpoint {path} does not exist; give a training workdir, a "
                              f"<workdir>/checkpoints/<step> directory, or a `python -m svla_jax.port` output")
    step_dir = _step_dir(path)
    step = None
    if step_dir is not None:
        assets_dir = pathlib.Path(assets).absolute() if assets else step_dir / "assets"
        cfg = load_config(config) if config else _config_from_json(step_dir / "assets" / "config.json")
        for override in overrides:
            apply_override(cfg, override)
        try:
            params = _restore_params(step_dir / "params")
        except PolicyLoadError as error:
            others = [s for s in _steps(step_dir.parent) if not (step_dir.name.isdigit() and s == int(step_dir.name))]
            if not others:
                raise
            raise PolicyLoadError(f"{error}; other steps there: {others} (evaluate one with --checkpoint "
                                  f"{step_dir.parent}/<step>)") from error
        source, step = str(step_dir), int(step_dir.name) if step_dir.name.isdigit() else None
    elif (path / "port_config.json").is_file():
        if not config or not assets:
            raise PolicyLoadError(f"{path} is a ported checkpoint (weights only): also give --config (the variant "
                                  f"it was ported for) and --assets (a directory with {STATISTICS_FILE}, "
                                  f"llm_tokenizer/ and text_tokenizer/)")
        assets_dir = pathlib.Path(assets).absolute()
        cfg = load_config(config, overrides)
        params = _ported_params(path, cfg)
        source = str(path)
    else:
        raise PolicyLoadError(f"{path} holds no checkpoint: expected <step>/params and <step>/assets (training), "
                              f"checkpoints/<step>/ under a workdir, or port_config.json (svla_jax.port)")
    model_config = SemanticVLAConfig.from_dict(cfg.model)
    if model_config.dtype == "float32":  # an export stored in bfloat16 (eval/export.py): compute as trained
        params = jax.tree.map(lambda x: x.astype(np.float32) if x.dtype == jax.numpy.bfloat16 else x, params)
    if inference_layout:
        from svla_jax.models.deploy import to_inference

        model_config, params = to_inference(model_config, params)
    if int8:
        if not inference_layout:
            raise PolicyLoadError("int8 weights need the inference layout (adapters merged): drop "
                                  "inference_layout=False")
        from svla_jax.models.quantize import LLM_PATTERN, quantize_int8

        params = quantize_int8(params, LLM_PATTERN)
    statistics = load_statistics(assets_dir)
    if not all((assets_dir / name).is_dir() for name in ("llm_tokenizer", "text_tokenizer")):
        raise PolicyLoadError(f"{assets_dir} lacks llm_tokenizer/ or text_tokenizer/ (saved with every training "
                              f"checkpoint); give --assets pointing at a directory that has both")
    tokenizers = load_tokenizers(assets_dir)
    data = cfg.get("data") or {}
    llm_pad = resolve_pad_id(tokenizers.llm, data.get("llm_pad_id"), "llm_pad_id")
    text_pad = resolve_pad_id(tokenizers.text, data.get("text_pad_id"), "text_pad_id")
    return LoadedPolicy(cfg, model_config, SemanticVLA(model_config), params, statistics, tokenizers, llm_pad,
                        text_pad, source, step)


def _ported_params(path: pathlib.Path, cfg) -> dict:
    """A fresh full param tree (the model's dtype) with the ported leaves overlaid (svla_jax.port)."""
    import jax.numpy as jnp

    from svla_jax.models.policy import example_batch, init_params
    from svla_jax.port import load_ported, merge_into

    model_config = SemanticVLAConfig.from_dict(cfg.model)
    model = SemanticVLA(model_config)
    # op by op rather than one jit: the initialiser's compile takes minutes at full size (train/loop.py)
    fresh = init_params(model, jax.random.PRNGKey(0), example_batch(model_config, 1, 4))
    ported, meta = load_ported(path)
    lora_scale = model_config.lora.scale if model_config.lora.enabled else None
    merged = merge_into(fresh, ported, lora_scale=lora_scale, meta=meta)
    return jax.tree.map(lambda new, old: jnp.asarray(np.asarray(new), old.dtype), merged, fresh)
