"""Which parameters train (SPEC section 2): an ordered list of (regex, trainable) rules on param paths.

With LoRA on: adapters train; the frozen SigLIP text tower and every base weight of the LLM and the
two ViTs stay fixed; everything else (projectors, pruners' samplers and FiLM, fusers, proprio
projector, action heads) trains in full. Blocks after a tower's feature block never run, so their
adapters and FiLM layers are frozen too. The first matching rule wins.
"""
from __future__ import annotations

import re
from typing import Any

import flax.traverse_util as traverse_util

from svla_jax.models.policy import TOWERS, SemanticVLAConfig


def freeze_rules(config: SemanticVLAConfig) -> list[tuple[str, bool]]:
    rules = [(r"^siglip_text/", False)]
    for tower in TOWERS:
        unused = range(config.feature_block(tower) + 1, config.tower(tower).depth)
        if len(unused):
            blocks = "|".join(map(str, unused))
            rules.append((rf"^{tower}/blocks_({blocks})/", False))
            rules.append((rf"^{tower}_pruner/film_({blocks})/", False))
    rules += [
        (r"/lora_[ab]$", True),
        (r"^(llm|dino|siglip)/", not config.lora.enabled),
        (r".*", True),
    ]
    return rules


def trainable_mask(params: Any, config: SemanticVLAConfig) -> Any:
    """A pytree of bools shaped like `params`: True where the parameter trains."""
    rules = [(re.compile(pattern), value) for pattern, value in freeze_rules(config)]

    def decide(path: tuple[str, ...]) -> bool:
        name = "/".join(path)
        return next(value for pattern, value in rules if pattern.search(name))

    flat = traverse_util.flatten_dict(dict(params))
    return traverse_util.unflatten_dict({path: decide(path) for path in flat})


def count_trainable(params: Any, config: SemanticVLAConfig) -> int:
    flat = traverse_util.flatten_dict(dict(params))
    mask = traverse_util.flatten_dict(trainable_mask(params, config))
    return int(sum(leaf.size for path, leaf in flat.items() if mask[path]))
