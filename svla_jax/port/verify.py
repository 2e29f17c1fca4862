"""--verify: run the PyTorch module and the Flax module on the same random inputs, compare outputs (fp32).

PyTorch side: transformers models loaded from the source directory; timm ViTs through timm where it is
installed, else through `reference.TimmViT` (a re-implementation of timm's forward with timm's key names);
OFT / SemanticVLA extras through `reference`'s modules. Flax side: the model's own modules with the
ported params. Output: {"max_abs_diff", "mean_abs_diff", "unmapped_keys", "outputs": {name: diffs}}.
"""
from __future__ import annotations

import json
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import flax

from svla_jax.models.action_heads import ActionHead
from svla_jax.models.llama import Llama, LlamaConfig
from svla_jax.models.projectors import FusedProjector, MLPProjector
from svla_jax.models.siglip_text import SiglipTextTower, TextConfig
from svla_jax.models.vit import ViTConfig, VisionTower
from svla_jax.port import reference
from svla_jax.port.tensors import numpy_to_torch


def _config(cls, values: dict):
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def tree(flat: dict[str, np.ndarray], fill: str, dtype=np.float32) -> dict:
    """flat ported leaves -> the params subtree of one sub-model (cast to `dtype`)."""
    prefix = fill + "/"
    sub = {tuple(k[len(prefix):].split("/")): np.asarray(v, dtype) for k, v in flat.items() if k.startswith(prefix)}
    return flax.traverse_util.unflatten_dict(sub)


# ---- Flax forwards -----------------------------------------------------------------------------
def flax_vit(config: dict, params: dict, images: np.ndarray) -> dict[str, np.ndarray]:
    """images float [B, H, W, 3] in [0, 1] -> {'tokens': [B, T, D], 'pooled': [B, D] (MAP head only)}."""
    cfg = _config(ViTConfig, config)
    model = VisionTower(cfg)
    tokens = model.apply({"params": params}, jnp.asarray(images))
    out = {"tokens": np.asarray(tokens)}
    if cfg.map_head:
        out["pooled"] = np.asarray(model.apply({"params": params}, tokens, method=VisionTower.pool))
    return out


def flax_llama(config: dict, params: dict, token_ids: np.ndarray, logits: bool = True) -> np.ndarray:
    """token_ids int [B, T] -> causal logits [B, T, V] (or final hidden states [B, T, D])."""
    model = Llama(_config(LlamaConfig, config))
    ids = jnp.asarray(token_ids)
    length = ids.shape[1]
    mask = jnp.tril(jnp.ones((length, length), bool))[None, None]
    positions = jnp.broadcast_to(jnp.arange(length), ids.shape)

    def run(module):
        hidden = module(module.embed(ids), mask, positions)
        return module.logits(hidden) if logits else hidden

    return np.asarray(model.apply({"params": params}, method=run))


def flax_text(config: dict, params: dict, token_ids: np.ndarray) -> dict[str, np.ndarray]:
    tokens, pooled = SiglipTextTower(_config(TextConfig, config)).apply({"params": params}, jnp.asarray(token_ids))
    return {"tokens": np.asarray(tokens), "pooled": np.asarray(pooled)}


def flax_module(module, params: dict, *inputs) -> np.ndarray:
    return np.asarray(module.apply({"params": params}, *[jnp.asarray(x) for x in inputs]))


# ---- PyTorch references ------------------------------------------------------------------------
def torch_pixels(images: np.ndarray, config: dict):
    """[B, H, W, 3] in [0, 1] -> the tower's normalised NCHW float32 pixels."""
    import torch

    mean, std = np.asarray(config["pixel_mean"]), np.asarray(config["pixel_std"])
    return torch.from_numpy(((images - mean) / std).astype(np.float32)).permute(0, 3, 1, 2).contiguous()


def timm_vit_module(config: dict, state: dict):
    """A timm VisionTransformer (timm installed) or reference.TimmViT, loaded strictly with `state`."""
    import torch

    state = {k.replace(".scale_factor", ".gamma"): v for k, v in state.items()}
    act = torch.nn.GELU(approximate="tanh" if config["gelu_approximate"] else "none")
    try:
        import timm  # noqa: F401
        from timm.models.vision_transformer import VisionTransformer

        model = VisionTransformer(
            img_size=config["image_size"], patch_size=config["patch_size"], embed_dim=config["width"],
            depth=config["depth"], num_heads=config["num_heads"], mlp_ratio=config["mlp_dim"] / config["width"],
            class_token=config["class_token"], reg_tokens=config["num_registers"], no_embed_class=True,
            init_values=1e-5 if config["layer_scale"] else None, num_classes=0,
            global_pool="map" if config["map_head"] else "token", dynamic_img_size=False,
            act_layer=(lambda: torch.nn.GELU(approximate="tanh")) if config["gelu_approximate"] else None)
        model.pool = lambda tokens: model.attn_pool(tokens)
    except ImportError:
        model = reference.TimmViT(config["image_size"], config["patch_size"], config["width"], config["depth"],
                                  config["num_heads"], config["mlp_dim"], config["class_token"],
                                  config["num_registers"], config["layer_scale"], config["map_head"], act)
    model.load_state_dict({k: v.float() for k, v in state.items() if not k.startswith("head.")}, strict=True)
    return model.eval()


def diff(a: np.ndarray, b: np.ndarray, name: str) -> dict[str, float]:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"{name}: Flax output {a.shape} vs PyTorch {b.shape}")
    err = np.abs(a - b)
    return {"max_abs_diff": float(err.max()), "mean_abs_diff": float(err.mean())}


def _torch_state(source, prefix: str) -> dict:
    return {k[len(prefix):]: numpy_to_torch(source.read(k)).float() for k in source.keys if k.startswith(prefix)}


def verify(result, src: str, seed: int = 0, batch: int = 2) -> dict[str, Any]:
    """Compares every filled sub-model of a port against its PyTorch module."""
    import torch

    from svla_jax.port.formats import build_spec, parse_overrides

    meta, flat = result.meta, result.flat
    fmt, configs = meta["format"], meta["configs"]
    rng = np.random.default_rng(seed)
    outputs: dict[str, dict] = {}
    src_path = pathlib.Path(src)
    source = build_spec(src, fmt, parse_overrides(meta.get("overrides", ())), fill=meta.get("fill"),
                        lora=(meta.get("lora") or {}).get("mode", "merge"), base=meta.get("base")).source

    def vit(fill, torch_forward):
        cfg = configs[fill]
        images = rng.uniform(size=(batch, cfg["image_size"], cfg["image_size"], 3)).astype(np.float32)
        ours = flax_vit(cfg, tree(flat, fill), images)
        with torch.no_grad():
            theirs = torch_forward(torch_pixels(images, cfg))
        for name, value in theirs.items():
            outputs[f"{fill}.{name}"] = diff(ours[name], value.numpy(), f"{fill}.{name}")

    with torch.no_grad():
        if fmt in ("timm-vit", "openvla"):
            for fill, prefix in (("dino", "vision_backbone.featurizer."), ("siglip", "vision_backbone.fused_featurizer.")):
                if fill not in meta["fills"]:
                    continue
                model = timm_vit_module(configs[fill], _torch_state(source, prefix if fmt == "openvla" else ""))
                forward = lambda px, m=model, f=fill: {"tokens": m.forward_features(px), **(
                    {"pooled": m.pool(m.forward_features(px))} if configs[f]["map_head"] else {})}
                vit(fill, forward)
        if fmt == "hf-dinov2":
            import transformers

            model = transformers.AutoModel.from_pretrained(src_path, dtype=torch.float32).eval()
            vit("dino", lambda px: {"tokens": model(pixel_values=px).last_hidden_state})
        if fmt == "hf-siglip":
            import transformers

            model_type = json.loads((src_path / "config.json").read_text())["model_type"]
            cls = {"siglip": transformers.SiglipModel, "siglip_vision_model": transformers.SiglipVisionModel,
                   "siglip_text_model": transformers.SiglipTextModel}[model_type]
            model = cls.from_pretrained(src_path, dtype=torch.float32).eval()
            if "siglip" in meta["fills"]:
                vision = getattr(model, "vision_model", model)
                vit("siglip", lambda px: (lambda o: {"tokens": o.last_hidden_state, "pooled": o.pooler_output})(
                    vision(pixel_values=px)))
            if "siglip_text" in meta["fills"]:
                text = getattr(model, "text_model", model)
                cfg = configs["siglip_text"]
                ids = rng.integers(0, cfg["vocab_size"], (batch, cfg["max_len"]))
                ours = flax_text(cfg, tree(flat, "siglip_text"), ids)
                theirs = text(input_ids=torch.from_numpy(ids))
                outputs["siglip_text.tokens"] = diff(ours["tokens"], theirs.last_hidden_state.numpy(), "text tokens")
                outputs["siglip_text.pooled"] = diff(ours["pooled"], theirs.pooler_output.numpy(), "text pooled")
        if "llm" in meta["fills"] and fmt in ("hf-llama", "openvla"):
            import transformers

            cfg = configs["llm"]
            ids = rng.integers(0, cfg["vocab_size"], (batch, 8))
            has_head = "llm/lm_head/kernel" not in meta["unfilled"]
            ours = flax_llama(cfg, tree(flat, "llm"), ids, logits=has_head)
            if fmt == "hf-llama":
                model = transformers.AutoModel.from_pretrained(src_path, dtype=torch.float32) if not has_head else \
                    transformers.AutoModelForCausalLM.from_pretrained(src_path, dtype=torch.float32)
            else:
                model = transformers.LlamaForCausalLM(transformers.LlamaConfig(
                    vocab_size=cfg["vocab_size"], hidden_size=cfg["width"], num_hidden_layers=cfg["depth"],
                    num_attention_heads=cfg["num_heads"], num_key_value_heads=cfg["num_kv_heads"],
                    intermediate_size=cfg["mlp_dim"], rms_norm_eps=cfg["norm_eps"], rope_theta=cfg["rope_theta"],
                    tie_word_embeddings=False))
                model.load_state_dict(_torch_state(source, "language_model."), strict=True)
            model = model.eval()
            out = model(input_ids=torch.from_numpy(ids))
            theirs = out.logits if has_head else out.last_hidden_state
            outputs["llm.logits" if has_head else "llm.hidden"] = diff(ours, theirs.numpy(), "llm")
        if fmt == "openvla":
            cfg = configs["projector"]
            model = reference.FusedMLPProjector(cfg["in_dim"], cfg["width"])
            model.load_state_dict(_torch_state(source, "projector."), strict=True)
            x = rng.normal(size=(batch, 4, cfg["in_dim"])).astype(np.float32)
            ours = flax_module(FusedProjector(cfg["width"]), tree(flat, "projector"), x)
            outputs["projector"] = diff(ours, model(torch.from_numpy(x)).numpy(), "projector")
        if fmt == "svla-torch":
            outputs.update(_verify_svla(source, flat, configs, rng, batch))
    if not outputs:
        raise ValueError(f"--verify has no PyTorch reference for the sub-models {meta['fills']} of {fmt}")
    return {"max_abs_diff": max(o["max_abs_diff"] for o in outputs.values()),
            "mean_abs_diff": float(np.mean([o["mean_abs_diff"] for o in outputs.values()])),
            "unmapped_keys": [], "ignored_keys": sorted(meta["ignored_keys"]), "outputs": outputs}


def _verify_svla(source, flat, configs, rng, batch) -> dict:
    import torch

    outputs = {}
    if "action_head" in configs:
        cfg = configs["action_head"]
        if cfg["kind"] == "single":
            model = reference.MLPResNet(cfg["num_blocks"], cfg["input_dim"], cfg["hidden"], cfg["action_dim"])
            state = _torch_state(source, "action_head.model.")
        else:
            model = reference.SACouplerHead(cfg["input_dim"], cfg["hidden"], cfg["num_blocks"])
            state = _torch_state(source, "action_head.")
        model.load_state_dict(state, strict=True)
        x = rng.normal(size=(batch, 3, cfg["input_dim"])).astype(np.float32)
        head = ActionHead(cfg["kind"], cfg["action_dim"], cfg["hidden"], cfg["num_blocks"])
        outputs["action_head"] = diff(flax_module(head, tree(flat, "action_head"), x),
                                      model(torch.from_numpy(x)).detach().numpy(), "action head")
    if "proprio_projector" in configs:
        cfg = configs["proprio_projector"]
        model = reference.ProprioProjector(cfg["width"], cfg["proprio_dim"])
        model.load_state_dict(_torch_state(source, "proprio_projector."), strict=True)
        x = rng.normal(size=(batch, cfg["proprio_dim"])).astype(np.float32)
        outputs["proprio_projector"] = diff(flax_module(MLPProjector(cfg["width"]), tree(flat, "proprio_projector"), x),
                                            model(torch.from_numpy(x)).detach().numpy(), "proprio projector")
    if "film_blocks" in configs.get("dino_pruner", {}):
        from svla_jax.models.sa_pruner import FiLM

        cfg = configs["dino_pruner"]
        x = rng.normal(size=(batch, cfg["film_cond_dim"])).astype(np.float32)
        for i in range(cfg["film_blocks"]):
            model = reference.FiLMLinears(cfg["film_cond_dim"], cfg["width"])
            model.load_state_dict(_torch_state(source, f"film.blocks.{i}."), strict=True)
            ours = FiLM(cfg["width"]).apply({"params": tree(flat, f"dino_pruner/film_{i}")}, jnp.asarray(x))
            theirs = model(torch.from_numpy(x))
            outputs[f"film_{i}"] = diff(np.stack([np.asarray(o) for o in ours]),
                                        np.stack([t.detach().numpy() for t in theirs]), f"film {i}")
    return outputs


def main_verify(result, src) -> str:
    return json.dumps(verify(result, src), indent=1)
