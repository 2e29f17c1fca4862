"""The optimizer of SPEC section 2: AdamW with a linear warm-up from 0 then a cosine decay.

    schedule = learning_rate_schedule(config.train)     # step int [] -> learning rate float32 []
    optimizer = make_optimizer(config.train)            # optax.GradientTransformation

config.train fields read here:
  learning_rate        peak learning rate (5e-4)
  warmup_steps         linear warm-up from 0 to the peak over this many steps (2000)
  decay_steps          step at which the cosine reaches final_learning_rate, counted from step 0 (80k)
  final_learning_rate  the learning rate at decay_steps and after (1e-5)
  weight_decay         AdamW decoupled weight decay (0.0)
  grad_clip            global-norm clipping threshold; 0 disables it (SPEC: no clipping)
  b1, b2, eps          Adam moments (0.9, 0.999, 1e-8: PyTorch's AdamW defaults), optional
"""
from __future__ import annotations

from typing import Any, Mapping

import optax

from svla_jax.config_loader import ConfigError


def _get(train: Mapping[str, Any] | Any, name: str, default=None):
    value = train.get(name, default) if hasattr(train, "get") else getattr(train, name, default)
    return default if value is None else value


def learning_rate_schedule(train) -> optax.Schedule:
    peak = float(_get(train, "learning_rate"))
    warmup = int(_get(train, "warmup_steps", 0))
    decay = int(_get(train, "decay_steps"))
    final = float(_get(train, "final_learning_rate", 0.0))
    if peak <= 0:
        raise ConfigError(f"train.learning_rate must be > 0, got {peak}")
    if warmup < 0 or decay <= warmup:
        raise ConfigError(f"train.decay_steps ({decay}) must exceed train.warmup_steps ({warmup}) >= 0: the cosine "
                          f"runs from the end of the warm-up to decay_steps")
    return optax.warmup_cosine_decay_schedule(init_value=0.0, peak_value=peak, warmup_steps=warmup,
                                              decay_steps=decay, end_value=final)


def make_optimizer(train) -> optax.GradientTransformation:
    """AdamW on the schedule; global-norm clipping first when train.grad_clip > 0."""
    adamw = optax.adamw(learning_rate_schedule(train), b1=float(_get(train, "b1", 0.9)),
                        b2=float(_get(train, "b2", 0.999)), eps=float(_get(train, "eps", 1e-8)),
                        weight_decay=float(_get(train, "weight_decay", 0.0)))
    clip = float(_get(train, "grad_clip", 0.0))
    if clip < 0:
        raise ConfigError(f"train.grad_clip must be >= 0 (0 disables clipping), got {clip}")
    return optax.chain(optax.clip_by_global_norm(clip), adamw) if clip > 0 else adamw
