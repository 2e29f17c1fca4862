"""timm-vit and openvla formats against an independent PyTorch re-implementation of timm's ViT forward
(svla_jax.port.reference.TimmViT, timm's key names), golden fixtures from real timm where present,
the bit-exact round trip back to the PyTorch layout, merge_into a fresh policy tree, and the errors."""
import json
import pathlib

import jax
import numpy as np
import pytest
import torch
import transformers
from safetensors.torch import save_file

from svla_jax.config_loader import load_config
from svla_jax.models.policy import SemanticVLA, SemanticVLAConfig, init_params
from svla_jax.port import PortError, export_torch, load_ported, merge_into, port
from svla_jax.port.reference import TimmViT, randomize_
from svla_jax.port.tensors import open_source
from svla_jax.port.verify import flax_vit, tree, verify

TOL = 1e-4
FIXTURES = pathlib.Path(__file__).parent / "fixtures" / "port"
ROOT = pathlib.Path(__file__).resolve().parent.parent


def tiny_dino(image_size=28):
    return randomize_(TimmViT(image_size, 7, 32, 2, 2, 64, class_token=True, reg_tokens=4, layer_scale=True), seed=1)


def tiny_siglip(image_size=28, width=48):
    return randomize_(TimmViT(image_size, 7, width, 2, 2, 2 * width, class_token=False, layer_scale=False,
                                    map_head=True), seed=2)


def state(module, prefix="", scale_factor=False):
    out = {}
    for k, v in module.state_dict().items():
        if scale_factor:
            k = k.replace(".gamma", ".scale_factor")
        out[prefix + k] = v.detach().clone().contiguous()
    return out


@pytest.mark.parametrize("scale_factor", [False, True])
def test_timm_dinov2_reg4(tmp_path, scale_factor):
    path = tmp_path / "dino.safetensors"
    save_file(state(tiny_dino(), scale_factor=scale_factor), str(path))
    result = port(path, "timm-vit", overrides=["dino.num_heads=2"])
    cfg = result.meta["configs"]["dino"]
    assert (cfg["num_registers"], cfg["class_token"], cfg["layer_scale"], cfg["image_size"]) == (4, True, True, 28)
    report = verify(result, str(path))
    assert report["outputs"]["dino.tokens"]["max_abs_diff"] <= TOL, report


def test_timm_siglip_map_head(tmp_path):
    path = tmp_path / "siglip.safetensors"
    save_file(state(tiny_siglip()), str(path))
    result = port(path, "timm-vit", overrides=["siglip.num_heads=2"])
    assert result.meta["fills"] == ["siglip"] and result.meta["configs"]["siglip"]["map_head"]
    report = verify(result, str(path))
    assert sorted(report["outputs"]) == ["siglip.pooled", "siglip.tokens"]
    assert report["max_abs_diff"] <= TOL, report


def test_timm_unknown_head_count_asks_for_it(tmp_path):
    path = tmp_path / "dino.safetensors"
    save_file(state(tiny_dino()), str(path))
    with pytest.raises(PortError, match=r"pass --set dino\.num_heads=N"):
        port(path, "timm-vit")


@pytest.mark.parametrize("name,fill", [("dinov2_reg4", "dino"), ("siglip", "siglip")])
def test_against_timm_golden_fixtures(name, fill):
    weights, io_file = FIXTURES / f"timm_{name}.safetensors", FIXTURES / f"timm_{name}_io.npz"
    if not (weights.exists() and io_file.exists()):
        pytest.skip(f"{weights.name} / {io_file.name} absent: timm does not install beside CPU torch here; make them "
                    f"with `python bench/make_timm_fixtures.py` where timm is installed")
    io = np.load(io_file)
    kwargs = json.loads(str(io["kwargs"]))
    result = port(weights, "timm-vit", overrides=[f"{fill}.num_heads={kwargs['num_heads']}"], fill=fill)
    ours = flax_vit(result.meta["configs"][fill], tree(result.flat, fill), io["images"])
    assert np.abs(ours["tokens"] - io["tokens"]).max() <= TOL
    if "pooled" in io:
        assert np.abs(ours["pooled"] - io["pooled"]).max() <= TOL


# ---- openvla ---------------------------------------------------------------------------------
LLM = dict(vocab_size=1024, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
           num_key_value_heads=2, rms_norm_eps=1e-5, tie_word_embeddings=False)


def write_openvla(directory: pathlib.Path, image_size=56) -> dict:
    """A tiny OpenVLA checkpoint at the openvla_oft:tiny sizes, in two shards with an index."""
    directory.mkdir(parents=True)
    dino, siglip = tiny_dino(image_size), tiny_siglip(image_size)
    llm = randomize_(transformers.LlamaForCausalLM(transformers.LlamaConfig(**LLM)), std=0.05, seed=3)
    projector = randomize_(torch.nn.ModuleDict(dict(fc1=torch.nn.Linear(80, 320), fc2=torch.nn.Linear(320, 64),
                                                    fc3=torch.nn.Linear(64, 64))), seed=4)
    vision = {**state(dino, "vision_backbone.featurizer.", scale_factor=True),
              **state(siglip, "vision_backbone.fused_featurizer."), **state(projector, "projector.")}
    language = state(llm, "language_model.")
    save_file(vision, str(directory / "model-00001-of-00002.safetensors"))
    save_file(language, str(directory / "model-00002-of-00002.safetensors"))
    weight_map = {**{k: "model-00001-of-00002.safetensors" for k in vision},
                  **{k: "model-00002-of-00002.safetensors" for k in language}}
    (directory / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    (directory / "config.json").write_text(json.dumps({"text_config": llm.config.to_dict(),
                                                       "use_fused_vision_backbone": True}))
    return {**vision, **language}


OPENVLA_HEADS = ["dino.num_heads=2", "siglip.num_heads=2"]


def test_openvla_parity_and_round_trip(tmp_path):
    tensors = write_openvla(tmp_path / "openvla")
    result = port(tmp_path / "openvla", "openvla", overrides=OPENVLA_HEADS)
    assert result.meta["fills"] == ["dino", "siglip", "projector", "llm"]
    report = verify(result, str(tmp_path / "openvla"))
    assert sorted(report["outputs"]) == ["dino.tokens", "llm.logits", "projector", "siglip.pooled", "siglip.tokens"]
    assert report["max_abs_diff"] <= TOL, report
    exported = export_torch(result)
    assert sorted(exported) == sorted(tensors)
    for key, tensor in tensors.items():
        assert np.array_equal(exported[key], tensor.numpy()), key


def test_openvla_into_policy(tmp_path):
    write_openvla(tmp_path / "openvla")
    port(tmp_path / "openvla", "openvla", tmp_path / "ported", overrides=OPENVLA_HEADS)
    ported, meta = load_ported(tmp_path / "ported")
    assert meta["fills"] == ["dino", "siglip", "projector", "llm"]
    assert json.loads((tmp_path / "ported" / "port_config.json").read_text())["format"] == "openvla"
    config = SemanticVLAConfig.from_dict(load_config(str(ROOT / "configs/openvla_oft.py:tiny")).model)
    model = SemanticVLA(config)
    shapes = jax.eval_shape(lambda: init_params(model, jax.random.PRNGKey(0)))
    params = jax.tree.map(lambda s: np.full(s.shape, 0.5, s.dtype), shapes)  # stands in for a fresh init
    merged = merge_into(params, ported)
    np.testing.assert_array_equal(merged["dino"]["blocks_1"]["attn"]["qkv"]["kernel"],
                                  ported["dino"]["blocks_1"]["attn"]["qkv"]["kernel"])
    assert "norm" not in merged["dino"]  # the policy never applies DINOv2's final norm
    lora_a = merged["llm"]["layers_0"]["self_attn"]["q_proj"]["lora_a"]  # adapters keep their initial values
    np.testing.assert_array_equal(lora_a, params["llm"]["layers_0"]["self_attn"]["q_proj"]["lora_a"])
    assert merged["llm"]["embed_tokens"]["embedding"].dtype == np.float32  # bf16/fp32 sources cast to the tree's
    bad = jax.tree.map(lambda x: x, ported)
    bad["llm"]["norm"]["weight"] = np.zeros(65, np.float32)
    with pytest.raises(ValueError, match=r"llm/norm/weight: ported shape \(65,\) != model shape \(64,\)"):
        merge_into(params, bad)


def test_openvla_unmapped_and_missing_keys_are_named(tmp_path):
    tensors = write_openvla(tmp_path / "openvla")
    extra, missing = tmp_path / "extra", tmp_path / "missing"
    for directory in (extra, missing):
        directory.mkdir()
        (directory / "config.json").write_text((tmp_path / "openvla" / "config.json").read_text())
    save_file({**tensors, "vision_backbone.featurizer.blocks.0.attn.q_norm.weight": torch.ones(16)},
              str(extra / "model.safetensors"))
    with pytest.raises(PortError, match=r"vision_backbone\.featurizer\.blocks\.0\.attn\.q_norm\.weight"):
        port(extra, "openvla", overrides=OPENVLA_HEADS)
    save_file({k: v for k, v in tensors.items() if k != "projector.fc2.bias"}, str(missing / "model.safetensors"))
    with pytest.raises(PortError, match=r"not filled by any source key: \['projector/fc2/bias'\]"):
        port(missing, "openvla", overrides=OPENVLA_HEADS)
