"""hf-dinov2 / hf-siglip / hf-llama: tiny random transformers models -> port -> same outputs in fp32."""
import numpy as np
import pytest
import torch
import transformers

from svla_jax.port import PortError, export_torch, port
from svla_jax.port.reference import randomize_
from svla_jax.port.tensors import open_source
from svla_jax.port.verify import verify

TOL = 1e-4


def save(model, path):
    randomize_(model).save_pretrained(path)
    return str(path)


def check(result, src, expected_outputs):
    report = verify(result, src)
    assert sorted(report["outputs"]) == sorted(expected_outputs)
    for name, value in report["outputs"].items():
        assert value["max_abs_diff"] <= TOL, (name, value)
    return report


def dinov2_config(registers: bool, **kw):
    cls = transformers.Dinov2WithRegistersConfig if registers else transformers.Dinov2Config
    extra = dict(num_register_tokens=4) if registers else {}
    return cls(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=2, image_size=42, patch_size=7,
               **extra, **kw)


@pytest.mark.parametrize("registers", [False, True])
@pytest.mark.parametrize("image_size", [42, 28])  # 42: pretraining grid as is; 28: HF resamples 6x6 -> 4x4
def test_dinov2(tmp_path, registers, image_size):
    cls = transformers.Dinov2WithRegistersModel if registers else transformers.Dinov2Model
    src = save(cls(dinov2_config(registers)), tmp_path / "hf")
    result = port(src, "hf-dinov2", overrides=[f"dino.image_size={image_size}"])
    assert result.meta["fills"] == ["dino"]
    assert result.meta["ignored_keys"] == {"embeddings.mask_token": result.meta["ignored_keys"]["embeddings.mask_token"]}
    assert result.flat["dino/pos_embed"].shape == (1, (image_size // 7) ** 2, 32)
    check(result, src, ["dino.tokens"])


def siglip_configs():
    vision = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, image_size=28,
                  patch_size=7)
    text = dict(vocab_size=100, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                max_position_embeddings=8, projection_size=24)
    return vision, text


def test_siglip_model(tmp_path):
    vision, text = siglip_configs()
    src = save(transformers.SiglipModel(transformers.SiglipConfig(vision_config=vision, text_config=text)), tmp_path / "s")
    result = port(src, "hf-siglip")
    assert result.meta["fills"] == ["siglip", "siglip_text"]
    assert sorted(result.meta["ignored_keys"]) == ["logit_bias", "logit_scale"]
    check(result, src, ["siglip.tokens", "siglip.pooled", "siglip_text.tokens", "siglip_text.pooled"])
    # every tensor comes back bit-exactly through the inverse transforms
    exported = export_torch(result)
    source = open_source(src)
    assert sorted(exported) == sorted(k for k in source.keys if not k.startswith("logit_"))
    for key, array in exported.items():
        assert np.array_equal(array, source.read(key)), key


def test_siglip_vision_and_text_models(tmp_path):
    vision, text = siglip_configs()
    src = save(transformers.SiglipVisionModel(transformers.SiglipVisionConfig(**vision)), tmp_path / "v")
    check(port(src, "hf-siglip"), src, ["siglip.tokens", "siglip.pooled"])
    src = save(transformers.SiglipTextModel(transformers.SiglipTextConfig(**text)), tmp_path / "t")
    check(port(src, "hf-siglip"), src, ["siglip_text.tokens", "siglip_text.pooled"])


def llama_config(**kw):
    return transformers.LlamaConfig(vocab_size=128, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                    num_attention_heads=4, num_key_value_heads=2, rope_theta=500.0, **kw)


def test_llama_for_causal_lm(tmp_path):
    src = save(transformers.LlamaForCausalLM(llama_config()), tmp_path / "l")
    result = port(src, "hf-llama")
    assert result.meta["configs"]["llm"]["num_kv_heads"] == 2 and result.meta["configs"]["llm"]["rope_theta"] == 500.0
    check(result, src, ["llm.logits"])
    source = open_source(src)
    for key, array in export_torch(result).items():
        assert np.array_equal(array, source.read(key)), key


def test_llama_model_leaves_lm_head_unfilled(tmp_path):
    src = save(transformers.LlamaModel(llama_config()), tmp_path / "m")
    result = port(src, "hf-llama")
    assert result.meta["unfilled"] == ["llm/lm_head/kernel"]
    check(result, src, ["llm.hidden"])


def test_llama_tied_embeddings(tmp_path):
    model = transformers.LlamaForCausalLM(llama_config(tie_word_embeddings=True))
    src = save(model, tmp_path / "tied")
    result = port(src, "hf-llama")
    np.testing.assert_array_equal(result.flat["llm/lm_head/kernel"], result.flat["llm/embed_tokens/embedding"].T)
    check(result, src, ["llm.logits"])


def test_wrong_sizes_name_both_shapes(tmp_path):
    src = save(transformers.LlamaForCausalLM(llama_config()), tmp_path / "l")
    with pytest.raises(PortError, match=r"shape mismatch: model\.layers\.0\.mlp\.gate_proj\.weight \[\(64, 32\)\] "
                                        r"-> llm/layers_0/mlp/gate_proj/kernel \(32, 64\), but the model expects "
                                        r"\(32, 96\)"):
        port(src, "hf-llama", overrides=["llm.mlp_dim=96"])
