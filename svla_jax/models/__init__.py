"""Flax modules of SemanticVLA. `SemanticVLA(SemanticVLAConfig.from_dict(config.model))` is the policy."""
from svla_jax.models.policy import (SemanticVLA, SemanticVLAConfig, abstract_batch, example_batch, init_params,
                                    loss_fn, num_params)

__all__ = ["SemanticVLA", "SemanticVLAConfig", "abstract_batch", "example_batch", "init_params", "loss_fn",
           "num_params"]
