"""A policy as evaluation takes it: model, params, statistics, tokenizers (eval/policy_loading.py loads one from
a checkpoint; train.main builds one from the parameters it is training), and the statistics it (un)normalises with.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping

import ml_collections

from svla_jax.data.tokenization import Tokenizers
from svla_jax.models.policy import SemanticVLA, SemanticVLAConfig


class PolicyLoadError(ValueError):
    pass


@dataclasses.dataclass
class LoadedPolicy:
    config: ml_collections.ConfigDict
    model_config: SemanticVLAConfig
    model: SemanticVLA
    params: dict  # jax arrays on the default device
    statistics: dict  # {dataset name: OpenVLA-format entry}
    tokenizers: Tokenizers
    llm_pad_id: int
    text_pad_id: int
    source: str  # what was loaded, for the report
    step: int | None  # the training step, for a training checkpoint


def statistics_for(policy: LoadedPolicy, unnorm_key: str | None, suite: str) -> tuple[str, Mapping]:
    """(dataset name, entry) used to (un)normalise: `unnorm_key`, else the suite's own dataset
    (libero_<suite>_no_noops), else the only one; an error lists the choices otherwise."""
    names = sorted(policy.statistics)
    if unnorm_key:
        if unnorm_key not in policy.statistics:
            raise PolicyLoadError(f"--unnorm-key {unnorm_key!r} is not in the checkpoint's statistics; "
                                  f"choose one of {names}")
        return unnorm_key, policy.statistics[unnorm_key]
    own = f"libero_{suite}_no_noops"
    if own in policy.statistics:
        return own, policy.statistics[own]
    if len(names) == 1:
        return names[0], policy.statistics[names[0]]
    raise PolicyLoadError(f"the checkpoint has statistics of {names} and none is {own!r}; pick one with --unnorm-key")
