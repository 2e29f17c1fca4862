"""svla-torch: OpenVLA-OFT / SemanticVLA extras from PyTorch modules matching OFT's classes, and PEFT LoRA."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from svla_jax.port import PortError, load_ported, port
from svla_jax.port.reference import (FiLMLinears, L1RegressionActionHead, ProprioProjector, SACouplerHead,
                                     randomize_)
from svla_jax.port.verify import verify

from test_port_timm import OPENVLA_HEADS, write_openvla

TOL = 1e-4


def save_pt(module_or_state, path, ddp=False):
    sd = module_or_state if isinstance(module_or_state, dict) else module_or_state.state_dict()
    torch.save({("module." if ddp else "") + k: v for k, v in sd.items()}, path)


def test_oft_action_head_proprio_film(tmp_path):
    head = randomize_(L1RegressionActionHead(input_dim=16, hidden_dim=24, action_dim=7, tokens_per_step=3), seed=5)
    save_pt(head, tmp_path / "action_head--50000_checkpoint.pt", ddp=True)  # OFT saves the DDP-wrapped module
    save_pt(randomize_(ProprioProjector(llm_dim=16, proprio_dim=8), seed=6), tmp_path / "proprio_projector--50000_checkpoint.pt")
    films = [randomize_(FiLMLinears(16, 12), seed=7 + i) for i in range(2)]
    save_pt({f"blocks.{i}.{k}": v for i, f in enumerate(films) for k, v in f.state_dict().items()},
            tmp_path / "film--50000_checkpoint.pt")
    result = port(tmp_path, "svla-torch")
    assert result.meta["fills"] == ["action_head", "proprio_projector", "dino_pruner"]
    assert result.flat["action_head/model/mlp_resnet_blocks_1/fc/kernel"].shape == (24, 24)
    report = verify(result, str(tmp_path))
    assert sorted(report["outputs"]) == ["action_head", "film_0", "film_1", "proprio_projector"]
    assert report["max_abs_diff"] <= TOL, report


def test_sa_coupler_heads_samplers_fusers(tmp_path):
    heads = randomize_(SACouplerHead(input_dim=48, hidden_dim=16), seed=9)
    save_pt(heads, tmp_path / "action_head.pt")
    save_pt({"sa_pruner.agg_tokens": torch.randn(1, 8, 32), "id_pruner.text_proj.fc1.weight": torch.randn(48, 48),
             "id_pruner.text_proj.fc1.bias": torch.randn(48), "id_pruner.text_proj.fc2.weight": torch.randn(48, 48),
             "id_pruner.text_proj.fc2.bias": torch.randn(48)}, tmp_path / "samplers.pt")
    fusers = {}
    for i in range(2):
        for tower, width in (("dino", 32), ("siglip", 48)):
            fusers[f"dense_fuser.{i}.{tower}.fc1.weight"] = torch.randn(80, 80)
            fusers[f"dense_fuser.{i}.{tower}.fc1.bias"] = torch.randn(80)
            fusers[f"dense_fuser.{i}.{tower}.fc2.weight"] = torch.randn(width, 80)
            fusers[f"dense_fuser.{i}.{tower}.fc2.bias"] = torch.randn(width)
    save_pt(fusers, tmp_path / "fusers.pt")
    result = port(tmp_path, "svla-torch")
    assert result.meta["fills"] == ["action_head", "dino_pruner", "siglip_pruner", "dense_fuser_0", "dense_fuser_1"]
    np.testing.assert_array_equal(result.flat["dense_fuser_1/siglip/fc2/kernel"],
                                  fusers["dense_fuser.1.siglip.fc2.weight"].numpy().T)
    report = verify(result, str(tmp_path))
    assert report["outputs"]["action_head"]["max_abs_diff"] <= TOL, report


def test_unknown_component_key_is_named(tmp_path):
    save_pt({"fc1.weight": torch.zeros(4, 8), "fc1.bias": torch.zeros(4), "fc2.weight": torch.zeros(4, 4),
             "fc2.bias": torch.zeros(4), "fc3.weight": torch.zeros(4, 4)}, tmp_path / "proprio_projector.pt")
    with pytest.raises(PortError, match=r"proprio_projector\.fc3\.weight"):
        port(tmp_path, "svla-torch")


def write_adapter(directory, tensors, rank=2, alpha=4.0, seed=0):
    """A PEFT adapter on every Linear of the OpenVLA LLM's q_proj and the DINOv2 qkv."""
    directory.mkdir(parents=True)
    generator = torch.Generator().manual_seed(seed)
    adapter = {}
    for key, weight in tensors.items():
        if key.endswith(("self_attn.q_proj.weight", "attn.qkv.weight")) and "fused_featurizer" not in key:
            module = key[: -len(".weight")]
            out_dim, in_dim = weight.shape
            adapter[f"base_model.model.{module}.lora_A.weight"] = torch.randn(rank, in_dim, generator=generator) * 0.1
            adapter[f"base_model.model.{module}.lora_B.weight"] = torch.randn(out_dim, rank, generator=generator) * 0.1
    save_file(adapter, str(directory / "adapter_model.safetensors"))
    (directory / "adapter_config.json").write_text(json.dumps({"r": rank, "lora_alpha": alpha, "peft_type": "LORA"}))
    return adapter


def test_lora_merge_and_keep(tmp_path):
    tensors = write_openvla(tmp_path / "openvla")
    adapter = write_adapter(tmp_path / "extras" / "lora_adapter", tensors)
    merged = port(tmp_path / "extras", "svla-torch", base=str(tmp_path / "openvla"), overrides=OPENVLA_HEADS)
    key = "language_model.model.layers.1.self_attn.q_proj"
    a, b = adapter[f"base_model.model.{key}.lora_A.weight"], adapter[f"base_model.model.{key}.lora_B.weight"]
    expected = (tensors[f"{key}.weight"] + (4.0 / 2) * b @ a).numpy().T
    np.testing.assert_allclose(merged.flat["llm/layers_1/self_attn/q_proj/kernel"], expected, rtol=0, atol=1e-6)
    untouched = "language_model.model.layers.1.self_attn.k_proj.weight"
    np.testing.assert_array_equal(merged.flat["llm/layers_1/self_attn/k_proj/kernel"], tensors[untouched].numpy().T)

    kept = port(tmp_path / "extras", "svla-torch", lora="keep")
    assert kept.meta["lora"] == {"rank": 2, "alpha": 4.0, "mode": "keep"}
    assert kept.meta["fills"] == ["dino", "llm"]
    np.testing.assert_array_equal(kept.flat["llm/layers_1/self_attn/q_proj/lora_a"], a.numpy().T)
    np.testing.assert_array_equal(kept.flat["dino/blocks_0/attn/qkv/lora_b"],
                                  adapter["base_model.model.vision_backbone.featurizer.blocks.0.attn.qkv.lora_B.weight"]
                                  .numpy().T)
    with pytest.raises(PortError, match="pass --base DIR"):
        port(tmp_path / "extras", "svla-torch")


def test_cli_writes_dir_and_verifies(tmp_path):
    head = randomize_(L1RegressionActionHead(input_dim=8, hidden_dim=16, action_dim=7, tokens_per_step=2), seed=3)
    (tmp_path / "src").mkdir()
    save_pt(head, tmp_path / "src" / "action_head--latest_checkpoint.pt")
    proc = subprocess.run([sys.executable, "-m", "svla_jax.port", "--src", str(tmp_path / "src"), "--format",
                           "svla-torch", "--out", str(tmp_path / "out"), "--verify"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    assert report["unmapped_keys"] == [] and report["max_abs_diff"] <= TOL
    params, meta = load_ported(tmp_path / "out")
    np.testing.assert_array_equal(params["action_head"]["model"]["fc1"]["kernel"],
                                  head.state_dict()["model.fc1.weight"].numpy().T)
    assert meta["configs"]["action_head"] == {"kind": "single", "input_dim": 16, "hidden": 16, "num_blocks": 2,
                                              "action_dim": 7}
    proc = subprocess.run([sys.executable, "-m", "svla_jax.port", "--src", str(tmp_path / "nowhere"), "--format",
                           "hf-llama", "--out", str(tmp_path / "o2")], capture_output=True, text=True)
    assert proc.returncode == 2 and "does not exist" in proc.stderr
