"""Shared builders for the model tests: tiny configs, their models, params and batches."""
from __future__ import annotations

import functools
import pathlib

import jax

from svla_jax.config_loader import load_config
from svla_jax.models import SemanticVLA, SemanticVLAConfig, example_batch, init_params

ROOT = pathlib.Path(__file__).resolve().parent.parent
CONFIG_FILES = sorted(p.stem for p in (ROOT / "configs").glob("*.py") if p.stem not in ("__init__", "common"))


def config_path(name: str, variant: str = "tiny") -> str:
    return str(ROOT / "configs" / f"{name}.py") + (f":{variant}" if variant else "")


@functools.lru_cache(maxsize=None)
def tiny_model(name: str = "semanticvla", **overrides):
    """(config, model_config, model, batch) for a tiny config, without parameters; cached across tests."""
    config = load_config(config_path(name), [f"{k}={v}" for k, v in overrides.items()])
    model_config = SemanticVLAConfig.from_dict(config.model)
    model = SemanticVLA(model_config)
    batch = example_batch(model_config, 2, config.prompt_len, config.text_len, key=jax.random.PRNGKey(1))
    return config, model_config, model, batch


@functools.lru_cache(maxsize=None)
def tiny(name: str = "semanticvla", **overrides):
    """(config, model_config, model, params, batch) for a tiny config; cached across tests."""
    config, model_config, model, batch = tiny_model(name, **overrides)
    params = jax.jit(lambda b: init_params(model, jax.random.PRNGKey(0), b))(batch)
    return config, model_config, model, params, batch


@functools.lru_cache(maxsize=None)
def tiny_eager(name: str = "semanticvla", **overrides):
    """tiny() with the parameters initialised op by op, for tests that go over many configs: XLA takes ~11 s
    to compile each config's init program (a PRNG draw per leaf, ~270 leaves), while eager ops compile once
    per shape, and most shapes recur across the configs. The values agree with tiny()'s to float rounding."""
    config, model_config, model, batch = tiny_model(name, **overrides)
    return config, model_config, model, init_params(model, jax.random.PRNGKey(0), batch), batch
