"""Every config loads at both sizes; bad keys and variants fail with the valid choices; full-size
towers come out at their real sizes (computed abstractly)."""
import json
import subprocess
import sys

import pytest

from svla_jax.config_loader import ConfigError, load_config
from svla_jax.models import SemanticVLAConfig

from model_helpers import CONFIG_FILES, ROOT, config_path

PAPER_VARIANTS = {"semanticvla", "semanticvla_lite", "openvla_oft", "semanticvla_pruner_id_id",
                  "semanticvla_pruner_sa_sa", "semanticvla_pruner_sa_id", "semanticvla_no_dense_fuser",
                  "semanticvla_no_sa_coupler", "semanticvla_sparsify_4x", "semanticvla_sparsify_8x",
                  "semanticvla_sparsify_16x", "semanticvla_sparsify_32x"}


def test_every_paper_variant_has_a_config():
    assert PAPER_VARIANTS <= set(CONFIG_FILES)


@pytest.mark.parametrize("name", CONFIG_FILES)
def test_config_builds_at_every_size(name):
    for variant in ("", "small", "tiny"):
        config = SemanticVLAConfig.from_dict(load_config(config_path(name, variant)).model)
        if variant == "small":  # trained from scratch: every weight trains, no adapters
            assert not config.lora.enabled and config.dino.image_size == config.siglip.image_size == 128
            assert max(config.dino.width, config.siglip.width) == 128 and config.llm.width == 256
        if variant == "tiny":
            assert max(config.dino.width, config.siglip.width, config.llm.width) <= 64
            assert config.dino.depth == config.siglip.depth == config.llm.depth == 2
            assert 28 <= config.dino.image_size <= 56


def test_paper_token_budgets():
    full = {n: SemanticVLAConfig.from_dict(load_config(config_path(n, "")).model) for n in PAPER_VARIANTS}
    assert full["semanticvla"].tokens_per_view == 37 and full["semanticvla"].num_action_tokens == 24
    assert full["semanticvla_lite"].tokens_per_view == 21 and full["semanticvla_lite"].num_action_tokens == 8
    assert full["openvla_oft"].tokens_per_view == 256 and full["openvla_oft"].num_action_tokens == 56
    assert [full[f"semanticvla_sparsify_{r}x"].num_kept_tokens for r in (4, 8, 16, 32)] == [64, 32, 16, 8]
    assert full["semanticvla_pruner_id_id"].tokens_per_view == 42
    assert full["semanticvla_pruner_sa_sa"].tokens_per_view == 32


def test_unknown_override_key_lists_valid_keys():
    with pytest.raises(ConfigError, match=r"unknown config key 'model\.lora\.rnak'.*'alpha', 'backward', 'rank', 'separate_gemms', 'targets'"):
        load_config(config_path("semanticvla"), ["model.lora.rnak=3"])
    with pytest.raises(ConfigError, match=r"unknown config key 'modle'.*'model'"):
        load_config(config_path("semanticvla"), ["modle.dtype=float32"])
    with pytest.raises(ConfigError, match="is an int"):
        load_config(config_path("semanticvla"), ["model.lora.rank=big"])
    config = load_config(config_path("semanticvla"), ["model.lora.backward=autograd"])
    with pytest.raises(ValueError, match=r"lora\.backward must be one of \('explicit', 'autodiff'\), got 'autograd'"):
        SemanticVLAConfig.from_dict(config.model)


def test_overrides_are_typed():
    config = load_config(config_path("semanticvla"), ["model.lora.rank=8", "model.remat=true", "model.dtype=bfloat16",
                                                      "model.dense_fuser_pairs=[[0, 1]]"])
    assert config.model.lora.rank == 8 and config.model.remat is True
    assert SemanticVLAConfig.from_dict(config.model).dense_fuser_pairs == ((0, 1),)


def test_unknown_variant_and_file():
    with pytest.raises(ConfigError, match=r"valid variants: \['', 'small', 'tiny'\]"):
        load_config(config_path("semanticvla", "huge"))
    with pytest.raises(ConfigError, match="configs/ has"):
        load_config("configs/nope.py")


def test_unknown_model_key_in_dataclass():
    config = load_config(config_path("semanticvla"))
    model = config.model.to_dict()
    model["dino"]["widht"] = 3
    with pytest.raises(KeyError, match="widht.*valid keys"):
        SemanticVLAConfig.from_dict(model)


def test_model_stats_full_size():
    out = subprocess.run([sys.executable, "-m", "bench.model_stats", "--config", config_path("semanticvla", "")],
                         cwd=ROOT, capture_output=True, text=True, check=True)
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    base = stats["params_base_by_module"]
    assert abs(base["dino"] - 304e6) / 304e6 < 0.01
    assert abs(base["siglip"] - 428e6) / 428e6 < 0.01
    assert abs(base["llm"] - 6.74e9) / 6.74e9 < 0.01
    # LoRA r=64 on every block linear: r * (in + out) per layer
    llm_lora = 32 * 64 * (4 * (4096 + 4096) + 2 * (4096 + 11008) + (11008 + 4096))
    dino_lora = 24 * 64 * ((1024 + 3072) + (1024 + 1024) + 2 * (1024 + 4096))
    siglip_lora = 27 * 64 * ((1152 + 3456) + (1152 + 1152) + 2 * (1152 + 4304))
    assert stats["params_lora"] == llm_lora + dino_lora + siglip_lora
    assert stats["llm_tokens_visual"] == 74 and stats["llm_tokens_action"] == 24
    assert stats["llm_seq_len"] == 1 + 74 + 1 + stats["prompt_len"] + 24 + 1
    assert 1.0 < stats["forward_tflops"] < 5.0
    assert 0 < stats["params_trainable"] < stats["params_total"]
