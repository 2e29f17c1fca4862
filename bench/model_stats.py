"""Model statistics of a config, as one JSON line: parameter counts, LLM token budget, forward TFLOPs.

    python -m bench.model_stats --config configs/semanticvla.py [--config.key=value ...]

Everything is computed abstractly (jax.eval_shape and XLA's cost analysis of the lowered forward),
so a full-size 7B model costs no memory here. forward_tflops counts one forward pass at batch 1
with both images, as XLA sees it (2 FLOPs per multiply-add).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import flax
import jax

from svla_jax.config_loader import load_config, split_config_args
from svla_jax.models import SemanticVLA, SemanticVLAConfig, abstract_batch, init_params
from svla_jax.trainable import count_trainable
from svla_jax.models.policy import num_params


def model_stats(config) -> dict:
    model_config = SemanticVLAConfig.from_dict(config.model)
    model = SemanticVLA(model_config)
    batch = abstract_batch(model_config, 1, config.prompt_len, config.text_len)
    params = jax.eval_shape(lambda b: init_params(model, jax.random.PRNGKey(0), b), batch)
    forward = jax.jit(lambda p, b: model.apply({"params": p}, b, train=False))
    cost = forward.lower(params, batch).cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flat = flax.traverse_util.flatten_dict(params)
    return dict(
        config=config.name,
        params_total=num_params(params),
        params_trainable=count_trainable(params, model_config),
        params_lora=sum(leaf.size for path, leaf in flat.items() if path[-1].startswith("lora_")),
        # base weights per top-level module, adapters excluded (compare with the published sizes)
        params_base_by_module={name: sum(leaf.size for path, leaf in flat.items()
                                         if path[0] == name and not path[-1].startswith("lora_"))
                               for name in params},
        llm_tokens_visual=model_config.num_visual_tokens,
        llm_tokens_action=model_config.num_action_tokens,
        llm_seq_len=model_config.seq_len(config.prompt_len),
        prompt_len=config.prompt_len,
        forward_tflops=round(float(cost["flops"]) / 1e12, 4),
    )


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    argv, overrides = split_config_args(argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True, help="configs/<file>.py[:variant]")
    args = parser.parse_args(argv)
    start = time.time()
    stats = model_stats(load_config(args.config, overrides))
    stats["seconds"] = round(time.time() - start, 1)
    print(json.dumps(stats))


if __name__ == "__main__":
    main()
