"""Checkpoint formats: which tables apply, which sub-models they fill, and the sizes of those sub-models.

Each `spec_<format>` turns a source (a file or directory) into a `FormatSpec`: the composed table, the
Flax leaves the filled sub-models expect (from the source's config.json where present, else inferred
from tensor shapes), and the configs to record. Sub-model names are the top-level keys of the policy's
param tree: dino, siglip, siglip_text, llm, projector, proprio_projector, action_head, dino_pruner,
siglip_pruner, dense_fuser_{i}, siglip_vl_projector.
"""
from __future__ import annotations

import ast
import dataclasses
import json
import math
import pathlib
import re
from typing import Any, Callable, Mapping

import flax
import jax
import jax.numpy as jnp
import numpy as np

from svla_jax.models.action_heads import ActionHead
from svla_jax.models.dense_fuser import DenseFusion
from svla_jax.models.llama import Llama, LlamaConfig
from svla_jax.models.projectors import FusedProjector, MLPProjector
from svla_jax.models.sa_pruner import FiLM
from svla_jax.models.siglip_text import SiglipTextTower, TextConfig
from svla_jax.models.vit import HALF, IMAGENET_MEAN, IMAGENET_STD, Mlp, ViTConfig, VisionTower
from svla_jax.port import tables
from svla_jax.port.mapping import LINEAR, PortError, Rule, prefixed
from svla_jax.port.tensors import TensorSource, open_source

FORMATS = ("openvla", "hf-siglip", "hf-dinov2", "hf-llama", "timm-vit", "svla-torch")
# Head counts are not stored in a state dict; these are the widths of the towers OpenVLA uses.
KNOWN_VIT_HEADS = {1024: 16, 1152: 16, 768: 12, 384: 6, 1536: 24}
LLAMA_HEAD_DIM = 128  # Llama-2 (7B, 13B); used only when no config.json gives num_attention_heads


@dataclasses.dataclass
class FormatSpec:
    format: str
    source: TensorSource
    table: tuple
    expected: dict[str, tuple[int, ...]] | None  # flax path -> shape; None: accept what the rules produce
    fills: list[str]
    configs: dict[str, dict]  # sub-model -> its config (ViTConfig / LlamaConfig / TextConfig / sizes) as a dict
    allow_unfilled: tuple[str, ...] = ()
    read: Callable[[str], np.ndarray] | None = None
    notes: list[str] = dataclasses.field(default_factory=list)
    extra: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.read is None:
            self.read = self.source.read


# ---- helpers -----------------------------------------------------------------------------------
def parse_overrides(items) -> dict[str, dict[str, Any]]:
    """['dino.num_heads=2', 'dino.image_size=224'] -> {'dino': {'num_heads': 2, 'image_size': 224}}."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        sub, dot, field = key.partition(".")
        if not sep or not dot:
            raise ValueError(f"--set {item!r} is not of the form submodel.field=value (e.g. dino.num_heads=16)")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        out.setdefault(sub, {})[field] = value
    return out


def _replace(cls, values: dict, overrides: Mapping[str, Any], where: str):
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"--set {where}.{unknown[0]}: {cls.__name__} has no field {unknown[0]!r}; "
                         f"fields: {sorted(fields)}")
    merged = {**values, **overrides}
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in merged.items()})


def _flat_shapes(variables, prefix: str) -> dict[str, tuple[int, ...]]:
    flat = flax.traverse_util.flatten_dict(variables["params"], sep="/")
    return {f"{prefix}{k}": tuple(v.shape) for k, v in flat.items()}


def _abstract_init(module, *args, **kwargs):
    return jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *args, **kwargs))


def vit_shapes(config: ViTConfig, prefix: str) -> dict[str, tuple[int, ...]]:
    images = jnp.zeros((1, config.image_size, config.image_size, 3), jnp.float32)
    return _flat_shapes(_abstract_init(VisionTower(config), images), prefix)


def llama_shapes(config: LlamaConfig, prefix: str) -> dict[str, tuple[int, ...]]:
    embeds = jnp.zeros((1, 2, config.width), jnp.float32)
    mask = jnp.ones((1, 1, 2, 2), bool)
    return _flat_shapes(_abstract_init(Llama(config), embeds, mask, jnp.zeros((1, 2), jnp.int32)), prefix)


def text_shapes(config: TextConfig, prefix: str) -> dict[str, tuple[int, ...]]:
    return _flat_shapes(_abstract_init(SiglipTextTower(config), jnp.zeros((1, 2), jnp.int32)), prefix)


def _count(keys, pattern: str) -> int:
    regex = re.compile(pattern)
    indices = {int(m.group(1)) for k in keys if (m := regex.fullmatch(k))}
    if indices and indices != set(range(max(indices) + 1)):
        raise PortError(f"layer indices matching {pattern!r} are not contiguous: {sorted(indices)}")
    return len(indices)


def _read_config(path: pathlib.Path) -> dict | None:
    path = pathlib.Path(path)
    file = path / "config.json" if path.is_dir() else path.parent / "config.json"
    return json.loads(file.read_text()) if file.exists() else None


def _sub(source: TensorSource, prefix: str) -> dict[str, tuple[int, ...]]:
    return {k[len(prefix):]: source.shape(k) for k in source.keys if k.startswith(prefix)}


# ---- config inference --------------------------------------------------------------------------
def vit_config_from_timm(shapes: Mapping[str, tuple], overrides: Mapping[str, Any], where: str) -> ViTConfig:
    """timm VisionTransformer state-dict shapes -> ViTConfig (head count from KNOWN_VIT_HEADS or --set)."""
    if "patch_embed.proj.weight" not in shapes:
        raise PortError(f"{where}: no patch_embed.proj.weight; this is not a timm VisionTransformer state dict")
    width, _, patch, _ = shapes["patch_embed.proj.weight"]
    positions = shapes["pos_embed"][1]
    grid = math.isqrt(positions)
    if grid * grid != positions:
        raise PortError(f"{where}: pos_embed {shapes['pos_embed']} covers {positions} positions, not a square patch "
                        f"grid: class-token positions (timm no_embed_class=False) are not supported by this layout")
    has_cls = "cls_token" in shapes
    num_heads = overrides.get("num_heads", KNOWN_VIT_HEADS.get(width))
    if num_heads is None:
        raise PortError(f"{where}: a timm state dict does not record the head count and width {width} is not one "
                        f"of {sorted(KNOWN_VIT_HEADS)}: pass --set {where}.num_heads=N")
    values = dict(
        image_size=grid * patch, patch_size=patch, width=width,
        depth=_count(shapes, r"blocks\.(\d+)\.norm1\.weight"), num_heads=num_heads,
        mlp_dim=shapes["blocks.0.mlp.fc1.weight"][0],
        num_registers=shapes["reg_token"][1] if "reg_token" in shapes else 0, class_token=has_cls,
        layer_scale=any(k.startswith("blocks.0.ls1.") for k in shapes),
        gelu_approximate=False,  # timm's ViT default act_layer is nn.GELU (exact), SigLIP models included
        norm_eps=1e-6, map_head="attn_pool.latent" in shapes,
        pixel_mean=IMAGENET_MEAN if has_cls else HALF, pixel_std=IMAGENET_STD if has_cls else HALF,
    )
    return _replace(ViTConfig, values, overrides, where)


def llama_config_from(hf: Mapping | None, shapes: Mapping[str, tuple], overrides, where: str) -> LlamaConfig:
    """HF LlamaConfig dict (preferred) or LlamaModel-body shapes -> LlamaConfig."""
    if hf and "hidden_size" in hf:
        if hf.get("attention_bias") or hf.get("mlp_bias"):
            raise PortError(f"{where}: attention_bias/mlp_bias is set in the config; the Flax Llama has no biases")
        rope = hf.get("rope_parameters") or {}
        rope_type = rope.get("rope_type") or (hf.get("rope_scaling") or {}).get("rope_type") or \
            (hf.get("rope_scaling") or {}).get("type") or "default"
        if rope_type != "default":
            raise PortError(f"{where}: rope type {rope_type!r}; the Flax Llama implements only plain RoPE")
        heads = hf["num_attention_heads"]
        if hf.get("head_dim") not in (None, hf["hidden_size"] // heads):
            raise PortError(f"{where}: head_dim {hf['head_dim']} != hidden_size / heads; not supported")
        values = dict(vocab_size=hf["vocab_size"], width=hf["hidden_size"], depth=hf["num_hidden_layers"],
                      num_heads=heads, num_kv_heads=hf.get("num_key_value_heads") or heads,
                      mlp_dim=hf["intermediate_size"],
                      rope_theta=float(rope.get("rope_theta", hf.get("rope_theta", 10000.0))),
                      norm_eps=float(hf.get("rms_norm_eps", 1e-5)))
    else:
        vocab, width = shapes["embed_tokens.weight"]
        heads = overrides.get("num_heads", width // LLAMA_HEAD_DIM)
        if not heads or width % heads:
            raise PortError(f"{where}: no config.json with the head count, and width {width} is not a multiple of "
                            f"Llama-2's head size {LLAMA_HEAD_DIM}: pass --set {where}.num_heads=N")
        values = dict(vocab_size=vocab, width=width, depth=_count(shapes, r"layers\.(\d+)\.input_layernorm\.weight"),
                      num_heads=heads, num_kv_heads=shapes["layers.0.self_attn.k_proj.weight"][0] // (width // heads),
                      mlp_dim=shapes["layers.0.mlp.gate_proj.weight"][0], rope_theta=10000.0, norm_eps=1e-5)
    return _replace(LlamaConfig, values, overrides, where)


def _asdict(config) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


# ---- formats -----------------------------------------------------------------------------------
def spec_timm_vit(src, overrides, fill: str | None = None, **_) -> FormatSpec:
    source = open_source(src)
    shapes = {k: source.shape(k) for k in source.keys}
    fill = fill or ("dino" if "cls_token" in shapes else "siglip")
    if fill not in ("dino", "siglip"):
        raise ValueError(f"--fill {fill!r}: a timm ViT fills 'dino' or 'siglip'")
    config = vit_config_from_timm(shapes, overrides.get(fill, {}), fill)
    return FormatSpec("timm-vit", source, prefixed(tables.TIMM_VIT, "", f"{fill}/"), vit_shapes(config, f"{fill}/"),
                      [fill], {fill: _asdict(config)})


def spec_openvla(src, overrides, **_) -> FormatSpec:
    source = open_source(src)
    hf = _read_config(src) or {}
    configs, expected, fills = {}, {}, []
    table = []
    for fill, prefix in (("dino", "vision_backbone.featurizer."), ("siglip", "vision_backbone.fused_featurizer.")):
        shapes = _sub(source, prefix)
        if not shapes:
            raise PortError(f"{src}: no {prefix}* tensors; an OpenVLA checkpoint with the fused DINOv2+SigLIP "
                            f"backbone is expected")
        config = vit_config_from_timm(shapes, overrides.get(fill, {}), fill)
        configs[fill] = _asdict(config)
        expected.update(vit_shapes(config, f"{fill}/"))
        table += prefixed(tables.TIMM_VIT, prefix, f"{fill}/")
        fills.append(fill)
    llm = llama_config_from(hf.get("text_config"), _sub(source, "language_model.model."), overrides.get("llm", {}),
                            "llm")
    configs["llm"] = _asdict(llm)
    expected.update(llama_shapes(llm, "llm/"))
    table += prefixed(tables.LLAMA_BODY, "language_model.model.", "llm/")
    table += prefixed(tables.LLAMA_LM_HEAD, "language_model.", "llm/")
    vision_width = configs["dino"]["width"] + configs["siglip"]["width"]
    expected.update(_flat_shapes(_abstract_init(FusedProjector(llm.width), jnp.zeros((1, 1, vision_width))),
                                 "projector/"))
    configs["projector"] = dict(in_dim=vision_width, width=llm.width)
    table += prefixed(tables.OPENVLA_PROJECTOR, "projector.", "projector/")
    fills += ["projector", "llm"]
    return FormatSpec("openvla", source, tuple(table), expected, fills, configs)


def spec_hf_dinov2(src, overrides, **_) -> FormatSpec:
    hf = _read_config(src)
    if not hf or hf.get("model_type") not in ("dinov2", "dinov2_with_registers"):
        raise PortError(f"{src}: hf-dinov2 needs a config.json with model_type dinov2 or dinov2_with_registers, "
                        f"got {None if not hf else hf.get('model_type')!r}")
    if hf.get("use_swiglu_ffn"):
        raise PortError(f"{src}: use_swiglu_ffn=True (DINOv2-giant); the Flax ViT has a GELU MLP only")
    source = open_source(src)
    width = hf["hidden_size"]
    values = dict(image_size=hf["image_size"], patch_size=hf["patch_size"], width=width,
                  depth=hf["num_hidden_layers"], num_heads=hf["num_attention_heads"],
                  mlp_dim=int(width * hf.get("mlp_ratio", 4)), num_registers=hf.get("num_register_tokens", 0),
                  class_token=True, layer_scale=True, gelu_approximate=hf.get("hidden_act", "gelu") != "gelu",
                  norm_eps=hf.get("layer_norm_eps", 1e-6), map_head=False)
    if hf.get("hidden_act", "gelu") not in ("gelu", "gelu_pytorch_tanh"):
        raise PortError(f"{src}: hidden_act {hf['hidden_act']!r} is not supported (gelu or gelu_pytorch_tanh)")
    config = _replace(ViTConfig, values, overrides.get("dino", {}), "dino")
    grid = config.image_size // config.patch_size
    table = prefixed(tables.hf_dinov2(grid, antialias=hf["model_type"] == "dinov2_with_registers"), "", "dino/")
    return FormatSpec("hf-dinov2", source, table, vit_shapes(config, "dino/"), ["dino"], {"dino": _asdict(config)},
                      notes=[f"class position folded into cls_token; patch positions resampled to {grid}x{grid}"])


def _siglip_vision_config(hf: Mapping, overrides) -> ViTConfig:
    act = hf.get("hidden_act", "gelu_pytorch_tanh")
    if act not in ("gelu", "gelu_pytorch_tanh"):
        raise PortError(f"SigLIP vision hidden_act {act!r} is not supported (gelu or gelu_pytorch_tanh)")
    values = dict(image_size=hf.get("image_size", 224), patch_size=hf.get("patch_size", 16),
                  width=hf.get("hidden_size", 768), depth=hf.get("num_hidden_layers", 12),
                  num_heads=hf.get("num_attention_heads", 12), mlp_dim=hf.get("intermediate_size", 3072),
                  num_registers=0, class_token=False, layer_scale=False, gelu_approximate=act != "gelu",
                  norm_eps=hf.get("layer_norm_eps", 1e-6), map_head=hf.get("vision_use_head", True),
                  pixel_mean=HALF, pixel_std=HALF)
    return _replace(ViTConfig, values, overrides, "siglip")


def _siglip_text_config(hf: Mapping, overrides) -> TextConfig:
    if hf.get("hidden_act", "gelu_pytorch_tanh") != "gelu_pytorch_tanh":
        raise PortError(f"SigLIP text hidden_act {hf['hidden_act']!r}: the Flax text tower uses tanh-GELU only")
    width = hf.get("hidden_size", 768)
    values = dict(vocab_size=hf.get("vocab_size", 32000), max_len=hf.get("max_position_embeddings", 64),
                  width=width, depth=hf.get("num_hidden_layers", 12), num_heads=hf.get("num_attention_heads", 12),
                  mlp_dim=hf.get("intermediate_size", 3072), projection_dim=hf.get("projection_size") or width,
                  norm_eps=hf.get("layer_norm_eps", 1e-6))
    return _replace(TextConfig, values, overrides, "siglip_text")


def spec_hf_siglip(src, overrides, **_) -> FormatSpec:
    hf = _read_config(src)
    if not hf or hf.get("model_type") not in ("siglip", "siglip_vision_model", "siglip_text_model"):
        raise PortError(f"{src}: hf-siglip needs a config.json with model_type siglip, siglip_vision_model or "
                        f"siglip_text_model, got {None if not hf else hf.get('model_type')!r}")
    source = open_source(src)
    keys = source.keys
    table, expected, fills, configs = list(tables.SIGLIP_CONTRASTIVE), {}, [], {}
    # SiglipModel stores vision_model.* and text_model.*; transformers 5 saves the single-tower models
    # (SiglipVisionModel / SiglipTextModel) without that prefix.
    bare = "" if hf["model_type"] != "siglip" and not any(k.startswith(("vision_model.", "text_model.")) for k in keys) \
        else None
    vision_prefix = bare if bare is not None and hf["model_type"] == "siglip_vision_model" else "vision_model."
    text_prefix = bare if bare is not None and hf["model_type"] == "siglip_text_model" else "text_model."
    if hf["model_type"] != "siglip_text_model" and any(k.startswith(vision_prefix) for k in keys):
        config = _siglip_vision_config(hf.get("vision_config", hf), overrides.get("siglip", {}))
        table += prefixed(tables.HF_SIGLIP_VISION, vision_prefix, "siglip/")
        expected.update(vit_shapes(config, "siglip/"))
        fills.append("siglip")
        configs["siglip"] = _asdict(config)
    if hf["model_type"] != "siglip_vision_model" and any(k.startswith(text_prefix) for k in keys):
        config = _siglip_text_config(hf.get("text_config", hf), overrides.get("siglip_text", {}))
        table += prefixed(tables.HF_SIGLIP_TEXT, text_prefix, "siglip_text/")
        expected.update(text_shapes(config, "siglip_text/"))
        fills.append("siglip_text")
        configs["siglip_text"] = _asdict(config)
    return FormatSpec("hf-siglip", source, tuple(table), expected, fills, configs)


def spec_hf_llama(src, overrides, **_) -> FormatSpec:
    hf = _read_config(src) or {}
    source = open_source(src)
    keys = source.keys
    body = "model." if any(k.startswith("model.") for k in keys) else ""
    config = llama_config_from(hf, _sub(source, body), overrides.get("llm", {}), "llm")
    tied = bool(hf.get("tie_word_embeddings")) and "lm_head.weight" not in keys
    table = prefixed(tables.LLAMA_TIED_BODY if tied else tables.LLAMA_BODY, body, "llm/")
    allow_unfilled: tuple[str, ...] = ()
    notes = []
    if "lm_head.weight" in keys:
        table += prefixed(tables.LLAMA_LM_HEAD, "", "llm/")
    elif not tied:
        allow_unfilled = ("llm/lm_head/kernel",)
        notes.append("LlamaModel has no lm_head: llm/lm_head/kernel is left to the initialiser (the policy reads "
                     "hidden states, not logits)")
    return FormatSpec("hf-llama", source, table, llama_shapes(config, "llm/"), ["llm"], {"llm": _asdict(config)},
                      allow_unfilled, notes=notes)


# ---- svla-torch ---------------------------------------------------------------------------------
SVLA_COMPONENTS = ("action_head", "proprio_projector", "film", "samplers", "fusers", "vl_projector")


class CompositeSource(TensorSource):
    """Several component files seen as one key space: '<component>.<key>' (a DDP 'module.' prefix stripped)."""

    def __init__(self, parts: dict[str, TensorSource]):
        self._parts, self._map = parts, {}
        for component, source in parts.items():
            keys = source.keys
            strip = "module." if keys and all(k.startswith("module.") for k in keys) else ""
            for key in keys:
                self._map[f"{component}.{key[len(strip):]}"] = (source, key)
        self.origin = ", ".join(s.origin for s in parts.values())

    @property
    def keys(self):
        return sorted(self._map)

    def shape(self, key):
        source, inner = self._map[key]
        return source.shape(inner)

    def dtype(self, key):
        source, inner = self._map[key]
        return source.dtype(inner)

    def order(self, key):
        source, inner = self._map[key]
        return source.order(inner)

    def read(self, key):
        source, inner = self._map[key]
        return source.read(inner)

    def __contains__(self, key):
        return key in self._map


def _component_files(src: pathlib.Path) -> dict[str, pathlib.Path]:
    files = {}
    for path in sorted(src.iterdir()):
        if path.suffix not in (".pt", ".pth", ".bin", ".safetensors"):
            continue
        component = path.name.split("--")[0].removesuffix(path.suffix)
        if component not in SVLA_COMPONENTS:
            raise PortError(f"{path}: file name does not start with a known component {SVLA_COMPONENTS} "
                            f"(OFT naming: '<component>--<step>_checkpoint.pt')")
        if component in files:
            raise PortError(f"{src}: two files for component {component!r}: {files[component].name}, {path.name}")
        files[component] = path
    return files


def _svla_expected(shape: Callable[[str], tuple], keys: list[str]) -> tuple[dict, list[str], dict]:
    """Expected Flax leaves of the components present, sizes inferred from the tensors."""
    expected, fills, configs = {}, [], {}
    has = lambda prefix: any(k.startswith(prefix) for k in keys)
    if has("action_head."):
        single = has("action_head.model.")
        base = "action_head.model." if single else "action_head.trans."
        if f"{base}fc1.weight" not in keys:
            raise PortError(f"action head: {base}fc1.weight is missing (OFT heads store model.fc1; SemanticVLA's "
                            f"SA-Coupler heads trans./rot./grip.)")
        hidden, in_dim = shape(f"{base}fc1.weight")
        blocks = _count(keys, re.escape(base) + r"mlp_resnet_blocks\.(\d+)\.ffn\.0\.weight")
        out = shape(f"{base}fc2.weight")[0] if single else 7
        head = ActionHead("single" if single else "sa_coupler", out, hidden, blocks)
        expected.update(_flat_shapes(_abstract_init(head, jnp.zeros((1, 1, in_dim))), "action_head/"))
        fills.append("action_head")
        configs["action_head"] = dict(kind=head.kind, input_dim=in_dim, hidden=hidden, num_blocks=blocks,
                                      action_dim=out)
    if has("proprio_projector."):
        width, in_dim = shape("proprio_projector.fc1.weight")
        expected.update(_flat_shapes(_abstract_init(MLPProjector(width), jnp.zeros((1, in_dim))),
                                     "proprio_projector/"))
        fills.append("proprio_projector")
        configs["proprio_projector"] = dict(proprio_dim=in_dim, width=width)
    if has("film.") or has("samplers.sa_pruner."):
        info = {}
        if has("film."):
            width, cond = shape("film.blocks.0.scale.weight")
            depth = _count(keys, r"film\.blocks\.(\d+)\.scale\.weight")
            one = _flat_shapes(_abstract_init(FiLM(width), jnp.zeros((1, cond))), "")
            for i in range(depth):
                expected.update({f"dino_pruner/film_{i}/{k}": v for k, v in one.items()})
            info.update(film_blocks=depth, film_cond_dim=cond, width=width)
        if "samplers.sa_pruner.agg_tokens" in keys:
            agg = shape("samplers.sa_pruner.agg_tokens")
            expected["dino_pruner/agg_tokens"] = tuple(agg)  # [1, n, D]; merge_into checks it against the model
            info.update(num_agg=agg[1], width=agg[2])
        fills.append("dino_pruner")
        configs["dino_pruner"] = info
    if has("samplers.id_pruner."):
        hidden, in_dim = shape("samplers.id_pruner.text_proj.fc1.weight")
        out = shape("samplers.id_pruner.text_proj.fc2.weight")[0]
        expected.update(_flat_shapes(_abstract_init(Mlp(hidden, out), jnp.zeros((1, in_dim))), "siglip_pruner/text_proj/"))
        fills.append("siglip_pruner")
        configs["siglip_pruner"] = dict(text_width=in_dim, vision_width=out)
    if has("fusers."):
        count = _count(keys, r"fusers\.dense_fuser\.(\d+)\.dino\.fc1\.weight")
        for i in range(count):
            dino = shape(f"fusers.dense_fuser.{i}.dino.fc2.weight")[0]
            siglip = shape(f"fusers.dense_fuser.{i}.siglip.fc2.weight")[0]
            variables = _abstract_init(DenseFusion(), jnp.zeros((1, 1, dino)), jnp.zeros((1, 1, siglip)))
            expected.update(_flat_shapes(variables, f"dense_fuser_{i}/"))
            fills.append(f"dense_fuser_{i}")
        configs["dense_fuser"] = dict(count=count)
    if has("vl_projector."):
        width, in_dim = shape("vl_projector.fc1.weight")
        expected.update(_flat_shapes(_abstract_init(MLPProjector(width), jnp.zeros((1, in_dim))),
                                     "siglip_vl_projector/"))
        fills.append("siglip_vl_projector")
        configs["siglip_vl_projector"] = dict(in_dim=in_dim, width=width)
    return expected, fills, configs


PEFT_PREFIX = "base_model.model."


def lora_tables(base_table) -> tuple[tuple, dict[str, str]]:
    """PEFT adapter keys of every Linear of the OpenVLA table -> (keep-as-LoRA table, adapter module -> base key).

    lora_A.weight [r, in] -> lora_a [in, r]; lora_B.weight [out, r] -> lora_b [r, out].
    """
    keep, base_key_of = [], {}
    for rule in base_table:
        if isinstance(rule, Rule) and rule.transform is LINEAR and rule.source[0].endswith(".weight"):
            module, target = rule.sources[0][: -len(".weight")], rule.targets[0][: -len("/kernel")]
            keep.append(Rule(f"{PEFT_PREFIX}{module}.lora_A.weight", f"{target}/lora_a", LINEAR))
            keep.append(Rule(f"{PEFT_PREFIX}{module}.lora_B.weight", f"{target}/lora_b", LINEAR))
            base_key_of[module] = rule.sources[0]
    return tuple(keep), base_key_of


def _adapter(src: pathlib.Path) -> tuple[TensorSource, dict] | None:
    adapter_dir = src / "lora_adapter"
    if not adapter_dir.is_dir():
        return None
    config = json.loads((adapter_dir / "adapter_config.json").read_text())
    if config.get("use_rslora") or config.get("rank_pattern") or config.get("alpha_pattern") or config.get("use_dora"):
        raise PortError(f"{adapter_dir}: rsLoRA / DoRA / per-module rank or alpha patterns are not supported")
    return open_source(adapter_dir, prefer="adapter_model"), config


def spec_svla_torch(src, overrides, lora: str = "merge", base: str | None = None, **_) -> FormatSpec:
    """A directory of component files ('<component>--*.pt' or '<component>.safetensors') and optionally a PEFT
    `lora_adapter/` (adapter_config.json + adapter_model.safetensors) over an OpenVLA checkpoint (`base`)."""
    src = pathlib.Path(src)
    if not src.is_dir():
        raise PortError(f"svla-torch takes a directory of component files, got {src}")
    parts = {c: open_source(p) for c, p in _component_files(src).items()}
    adapter = _adapter(src)
    if not parts and adapter is None:
        raise PortError(f"{src} holds no component files ({SVLA_COMPONENTS}) and no lora_adapter/")
    source = CompositeSource(parts)
    expected, fills, configs = _svla_expected(source.shape, source.keys)
    table = tables.SVLA_TORCH
    read = source.read
    notes = []
    if adapter is not None:
        adapter_source, adapter_config = adapter
        rank, alpha = adapter_config["r"], adapter_config["lora_alpha"]
        keep_table, base_key_of = lora_tables(tables_openvla())
        configs["lora"] = dict(rank=rank, alpha=float(alpha), mode=lora)
        if lora == "keep":
            combined = CompositeSource({**parts})
            combined._map.update({k: (adapter_source, k) for k in adapter_source.keys})
            source, read, table = combined, combined.read, table + keep_table
            expected = None  # adapter shapes are checked against the model by merge_into
            fills = sorted(set(fills) | {k.split("/")[0] for k in _keep_targets(adapter_source.keys, keep_table)})
        elif lora == "merge":
            if base is None:
                raise PortError("merging LoRA adapters needs the base OpenVLA checkpoint: pass --base DIR "
                                "(or --lora keep to port the adapters as lora_a/lora_b)")
            base_spec = spec_openvla(base, overrides)
            deltas = _lora_deltas(adapter_source, base_key_of, alpha / rank)
            combined = CompositeSource({**parts})
            for key in base_spec.source.keys:
                combined._map[key] = (base_spec.source, key)
            source, table = combined, table + base_spec.table
            read = _merged_reader(combined.read, adapter_source, deltas)
            expected = {**expected, **base_spec.expected}
            fills, configs = fills + base_spec.fills, {**configs, **base_spec.configs}
            notes.append(f"{len(deltas)} LoRA adapters merged: W + ({alpha}/{rank}) * B @ A")
        else:
            raise ValueError(f"--lora {lora!r}: use 'merge' or 'keep'")
    return FormatSpec("svla-torch", source, tuple(table), expected, fills, configs, read=read, notes=notes)


def tables_openvla() -> tuple:
    return (prefixed(tables.TIMM_VIT, "vision_backbone.featurizer.", "dino/")
            + prefixed(tables.TIMM_VIT, "vision_backbone.fused_featurizer.", "siglip/")
            + prefixed(tables.OPENVLA_PROJECTOR, "projector.", "projector/")
            + prefixed(tables.LLAMA_BODY, "language_model.model.", "llm/")
            + prefixed(tables.LLAMA_LM_HEAD, "language_model.", "llm/"))


def _keep_targets(keys, keep_table):
    from svla_jax.port.mapping import template_regex

    out = []
    for key in keys:
        for rule in keep_table:
            m = template_regex(rule.sources[0]).fullmatch(key)
            if m:
                out.append(rule.targets[0].format(**m.groupdict()))
    return out


def _lora_deltas(adapter: TensorSource, base_key_of: dict[str, str], scale: float) -> dict[str, tuple[str, str, float]]:
    from svla_jax.port.mapping import template_regex

    module_regexes = [template_regex(template) for template in base_key_of]
    deltas, unknown = {}, []
    for key in adapter.keys:
        if not key.endswith(".lora_A.weight"):
            if not key.endswith(".lora_B.weight"):
                unknown.append(key)
            continue
        module = key[len(PEFT_PREFIX): -len(".lora_A.weight")] if key.startswith(PEFT_PREFIX) else ""
        if not any(regex.fullmatch(module) for regex in module_regexes):
            unknown.append(key)
            continue
        b_key = key.replace(".lora_A.weight", ".lora_B.weight")
        if b_key not in adapter:
            raise PortError(f"adapter has {key} but not {b_key}")
        deltas[f"{module}.weight"] = (key, b_key, scale)
    if unknown:
        raise PortError(f"adapter keys that adapt no Linear of the OpenVLA table: {unknown[:10]}")
    return deltas


def _merged_reader(read, adapter: TensorSource, deltas):
    def merged(key):
        weight = read(key)
        if key not in deltas:
            return weight
        a_key, b_key, scale = deltas[key]
        a, b = adapter.read(a_key).astype(np.float32), adapter.read(b_key).astype(np.float32)
        return (weight.astype(np.float32) + scale * (b @ a)).astype(weight.dtype)
    return merged


SPECS = {"openvla": spec_openvla, "timm-vit": spec_timm_vit, "hf-dinov2": spec_hf_dinov2,
         "hf-siglip": spec_hf_siglip, "hf-llama": spec_hf_llama, "svla-torch": spec_svla_torch}


def build_spec(src, fmt: str, overrides=None, **options) -> FormatSpec:
    if fmt not in SPECS:
        raise ValueError(f"--format {fmt!r} is not one of {FORMATS}")
    return SPECS[fmt](src, overrides or {}, **options)
