"""Loading configs: `configs/<file>.py[:variant]` plus `key.sub=value` overrides.

The file's `get_config(variant)` builds an ml_collections ConfigDict. Overrides are parsed to the
type of the value they replace (bool, int, float, str, list via Python literal syntax, None); an
unknown key is an error that lists the valid keys at that level.
"""
from __future__ import annotations

import ast
import importlib.util
import pathlib
from typing import Iterable

import ml_collections


class ConfigError(ValueError):
    """A config file, key or value that cannot be used; the message names it and, where there is one, the fix.
    Also raised for values checked where they are used (svla_jax.optim, svla_jax.sharding, train.step)."""


def load_config(spec: str, overrides: Iterable[str] = ()) -> ml_collections.ConfigDict:
    """spec: 'configs/semanticvla.py' or 'configs/semanticvla.py:tiny'; overrides: ['model.dtype=float32']."""
    path, _, variant = spec.partition(":")
    file = pathlib.Path(path)
    if not file.is_file():
        available = sorted(p.name for p in pathlib.Path("configs").glob("*.py") if p.name not in
                           ("__init__.py", "common.py"))
        raise ConfigError(f"config file {path!r} not found; configs/ has: {available}")
    module_spec = importlib.util.spec_from_file_location(f"svla_config_{file.stem}", file)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path} defines no get_config(variant)")
    try:
        config = module.get_config(variant)
    except ConfigError:
        raise
    except ValueError as error:  # e.g. an unknown variant: reported like a bad key, not as a traceback
        raise ConfigError(f"{path}: {error}") from error
    for override in overrides:
        apply_override(config, override)
    return config


def apply_override(config: ml_collections.ConfigDict, override: str) -> None:
    """'a.b.c=value' -> config.a.b.c = value (typed like the existing value)."""
    key, sep, raw = override.partition("=")
    if not sep:
        raise ConfigError(f"override {override!r} is not of the form key=value")
    key = key.removeprefix("--").removeprefix("config.")
    *parents, leaf = key.split(".")
    node = config
    for depth, name in enumerate(parents):
        if name not in node:
            raise ConfigError(f"unknown config key {'.'.join(parents[:depth + 1])!r}; valid keys at this level: "
                              f"{sorted(node.keys())}")
        node = node[name]
        if not isinstance(node, ml_collections.ConfigDict):
            raise ConfigError(f"config key {'.'.join(parents[:depth + 1])!r} is a value, not a section")
    if leaf not in node:
        where = ".".join(parents) or "the top level"
        raise ConfigError(f"unknown config key {key!r}; valid keys at {where}: {sorted(node.keys())}")
    node[leaf] = _parse(raw, node[leaf], key)


def _parse(raw: str, current, key: str):
    if raw in ("None", "none", "null"):
        return None
    if isinstance(current, bool):
        if raw.lower() in ("true", "1", "yes"):
            return True
        if raw.lower() in ("false", "0", "no"):
            return False
        raise ConfigError(f"{key} is a bool; got {raw!r}")
    if isinstance(current, int):
        try:
            return int(raw)
        except ValueError:
            raise ConfigError(f"{key} is an int; got {raw!r}") from None
    if isinstance(current, float):
        try:
            return float(raw)
        except ValueError:
            raise ConfigError(f"{key} is a float; got {raw!r}") from None
    if isinstance(current, (list, tuple, dict)) or current is None:
        try:
            return ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            if current is None:
                return raw
            raise ConfigError(f"{key} takes a Python literal like {current!r}; got {raw!r}") from None
    return raw


def split_config_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """Separates `--config.key=value` overrides from the other command-line arguments."""
    overrides = [a[len("--config."):] for a in argv if a.startswith("--config.")]
    rest = [a for a in argv if not a.startswith("--config.")]
    return rest, overrides
