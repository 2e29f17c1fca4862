"""One declarative mapping table per source layout: PyTorch key template -> Flax path + transform.

Tables are relative (no prefixes); `formats.py` composes them under the prefixes each checkpoint
format uses ('vision_backbone.featurizer.' -> 'dino/', 'language_model.model.' -> 'llm/', ...).
Every key a format may contain is either mapped here or listed as an `Ignore` with its reason.
"""
from __future__ import annotations

from svla_jax.port.mapping import (ADD_BATCH_AXIS, CONV, LINEAR, Ignore, Rule, Transform, fused_bias,
                                   fused_linear, split_bias, split_linear)


def _layer_norm(source: str, target: str) -> tuple:
    """torch LayerNorm weight/bias -> flax LayerNorm scale/bias."""
    return (Rule(f"{source}.weight", f"{target}/scale"), Rule(f"{source}.bias", f"{target}/bias"))


def _linear(source: str, target: str, bias: bool = True) -> tuple:
    """torch Linear weight [out, in] / bias -> flax Dense kernel [in, out] / bias."""
    rules = (Rule(f"{source}.weight", f"{target}/kernel", LINEAR),)
    return rules + ((Rule(f"{source}.bias", f"{target}/bias"),) if bias else ())


def _qkv(prefix: str, names: tuple[str, str, str], target: str) -> tuple:
    """Separate q/k/v Linears (HF) -> one fused flax qkv Dense ([in, 3D], outputs q|k|v)."""
    return (Rule(tuple(f"{prefix}{n}.weight" for n in names), f"{target}/kernel", fused_linear(3)),
            Rule(tuple(f"{prefix}{n}.bias" for n in names), f"{target}/bias", fused_bias(3)))


# ---- timm VisionTransformer (DINOv2-reg4, SigLIP) = OpenVLA featurizers ------------------------
TIMM_VIT = (
    Rule("patch_embed.proj.weight", "patch_embed/proj/kernel", CONV),
    Rule("patch_embed.proj.bias", "patch_embed/proj/bias"),
    Rule("cls_token", "cls_token"),
    Rule("reg_token", "reg_token"),
    Rule("pos_embed", "pos_embed"),  # no_embed_class layout: patches only
    *_layer_norm("blocks.{i}.norm1", "blocks_{i}/norm1"),
    *_linear("blocks.{i}.attn.qkv", "blocks_{i}/attn/qkv"),
    *_linear("blocks.{i}.attn.proj", "blocks_{i}/attn/proj"),
    Rule("blocks.{i}.ls1.gamma", "blocks_{i}/ls1/gamma"),
    Rule("blocks.{i}.ls1.scale_factor", "blocks_{i}/ls1/gamma"),  # OpenVLA's rename (HF mangles 'gamma')
    *_layer_norm("blocks.{i}.norm2", "blocks_{i}/norm2"),
    *_linear("blocks.{i}.mlp.fc1", "blocks_{i}/mlp/fc1"),
    *_linear("blocks.{i}.mlp.fc2", "blocks_{i}/mlp/fc2"),
    Rule("blocks.{i}.ls2.gamma", "blocks_{i}/ls2/gamma"),
    Rule("blocks.{i}.ls2.scale_factor", "blocks_{i}/ls2/gamma"),
    *_layer_norm("norm", "norm"),
    # SigLIP's MAP head (timm AttentionPoolLatent)
    Rule("attn_pool.latent", "attn_pool/latent"),
    *_linear("attn_pool.q", "attn_pool/q"),
    *_linear("attn_pool.kv", "attn_pool/kv"),
    *_linear("attn_pool.proj", "attn_pool/proj"),
    *_layer_norm("attn_pool.norm", "attn_pool/norm"),
    *_linear("attn_pool.mlp.fc1", "attn_pool/mlp/fc1"),
    *_linear("attn_pool.mlp.fc2", "attn_pool/mlp/fc2"),
    Ignore("head.weight", "ImageNet classifier of a timm model built with num_classes > 0; the policy uses features"),
    Ignore("head.bias", "ImageNet classifier of a timm model built with num_classes > 0; the policy uses features"),
)


# ---- HF Dinov2Model / Dinov2WithRegistersModel --------------------------------------------------
class FoldClassPosition:
    """HF (cls_token [1,1,D], position_embeddings [1,1+N0,D]) -> (cls_token + pos[:, :1], patch pos [1,N,D]).

    HF adds the class position to the class token at run time and resamples the patch grid from
    sqrt(N0)^2 to the model's grid with bicubic interpolation; doing both once here is exactly what HF
    computes (same torch call, same fp32 round trip), so the timm-layout tower reproduces it.
    """

    def __init__(self, grid: int, antialias: bool):
        self.grid, self.antialias = grid, antialias
        self.name = f"fold_class_position(grid={grid}, antialias={antialias})"
        self.forward = self._forward
        self.inverse = None  # resampling is not invertible

    def __repr__(self):
        return self.name

    def shapes(self, source_shapes):
        cls_shape, pos_shape = source_shapes
        return [tuple(cls_shape), (1, self.grid * self.grid, pos_shape[-1])]

    def _forward(self, xp, cls_token, position_embeddings):
        import torch

        from svla_jax.port.tensors import numpy_to_torch, torch_to_numpy

        pos = numpy_to_torch(position_embeddings)
        source_grid = int(round((pos.shape[1] - 1) ** 0.5))
        if source_grid * source_grid != pos.shape[1] - 1:
            raise ValueError(f"position_embeddings {tuple(pos.shape)}: {pos.shape[1] - 1} patch positions are not "
                             f"a square grid")
        cls = numpy_to_torch(cls_token) + pos[:, :1]
        patch = pos[:, 1:]
        if source_grid != self.grid:  # HF's interpolate_pos_encoding, verbatim
            dim = patch.shape[-1]
            patch = patch.reshape(1, source_grid, source_grid, dim).permute(0, 3, 1, 2)
            kwargs = dict(antialias=True) if self.antialias else {}
            patch = torch.nn.functional.interpolate(patch.to(torch.float32), size=(self.grid, self.grid),
                                                    mode="bicubic", align_corners=False, **kwargs).to(pos.dtype)
            patch = patch.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch_to_numpy(cls), torch_to_numpy(patch)


def hf_dinov2(grid: int, antialias: bool) -> tuple:
    """Dinov2Model (antialias=False) / Dinov2WithRegistersModel (antialias=True) at `grid` x `grid` patches."""
    return (
        Rule(("embeddings.cls_token", "embeddings.position_embeddings"), ("cls_token", "pos_embed"),
             FoldClassPosition(grid, antialias)),
        Rule("embeddings.register_tokens", "reg_token"),
        Ignore("embeddings.mask_token", "masked-image-modelling token, only used with bool_masked_pos (pretraining)"),
        Rule("embeddings.patch_embeddings.projection.weight", "patch_embed/proj/kernel", CONV),
        Rule("embeddings.patch_embeddings.projection.bias", "patch_embed/proj/bias"),
        *_layer_norm("encoder.layer.{i}.norm1", "blocks_{i}/norm1"),
        *_qkv("encoder.layer.{i}.attention.attention.", ("query", "key", "value"), "blocks_{i}/attn/qkv"),
        *_linear("encoder.layer.{i}.attention.output.dense", "blocks_{i}/attn/proj"),
        Rule("encoder.layer.{i}.layer_scale1.lambda1", "blocks_{i}/ls1/gamma"),
        *_layer_norm("encoder.layer.{i}.norm2", "blocks_{i}/norm2"),
        *_linear("encoder.layer.{i}.mlp.fc1", "blocks_{i}/mlp/fc1"),
        *_linear("encoder.layer.{i}.mlp.fc2", "blocks_{i}/mlp/fc2"),
        Rule("encoder.layer.{i}.layer_scale2.lambda1", "blocks_{i}/ls2/gamma"),
        *_layer_norm("layernorm", "norm"),
    )


# ---- HF Siglip (vision_model.*, text_model.*) ---------------------------------------------------
def _siglip_encoder_layer(source: str, target: str) -> tuple:
    return (
        *_layer_norm(f"{source}.layer_norm1", f"{target}/norm1"),
        *_qkv(f"{source}.self_attn.", ("q_proj", "k_proj", "v_proj"), f"{target}/attn/qkv"),
        *_linear(f"{source}.self_attn.out_proj", f"{target}/attn/proj"),
        *_layer_norm(f"{source}.layer_norm2", f"{target}/norm2"),
        *_linear(f"{source}.mlp.fc1", f"{target}/mlp/fc1"),
        *_linear(f"{source}.mlp.fc2", f"{target}/mlp/fc2"),
    )


HF_SIGLIP_VISION = (
    Rule("embeddings.patch_embedding.weight", "patch_embed/proj/kernel", CONV),
    Rule("embeddings.patch_embedding.bias", "patch_embed/proj/bias"),
    Rule("embeddings.position_embedding.weight", "pos_embed", ADD_BATCH_AXIS),
    *_siglip_encoder_layer("encoder.layers.{i}", "blocks_{i}"),
    *_layer_norm("post_layernorm", "norm"),
    Rule("head.probe", "attn_pool/latent"),
    Rule("head.attention.in_proj_weight", ("attn_pool/q/kernel", "attn_pool/kv/kernel"), split_linear((1, 2))),
    Rule("head.attention.in_proj_bias", ("attn_pool/q/bias", "attn_pool/kv/bias"), split_bias((1, 2))),
    *_linear("head.attention.out_proj", "attn_pool/proj"),
    *_layer_norm("head.layernorm", "attn_pool/norm"),
    *_linear("head.mlp.fc1", "attn_pool/mlp/fc1"),
    *_linear("head.mlp.fc2", "attn_pool/mlp/fc2"),
)

HF_SIGLIP_TEXT = (
    Rule("embeddings.token_embedding.weight", "token_embedding/embedding"),
    Rule("embeddings.position_embedding.weight", "position_embedding"),
    *_siglip_encoder_layer("encoder.layers.{i}", "layers_{i}"),
    *_layer_norm("final_layer_norm", "final_layer_norm"),
    *_linear("head", "head"),
)

SIGLIP_CONTRASTIVE = (
    Ignore("logit_scale", "SiglipModel's contrastive temperature; the policy has no image-text loss"),
    Ignore("logit_bias", "SiglipModel's contrastive bias; the policy has no image-text loss"),
)


# ---- HF Llama (LlamaModel body; lm_head belongs to LlamaForCausalLM) ----------------------------
TIED_EMBEDDING = Transform(
    "tied_embedding",
    lambda xp, w: (w, xp.transpose(w)),  # embedding [V, D] and lm_head kernel [D, V]
    lambda xp, embedding, kernel: (embedding,),
)

LLAMA_BODY = (
    Rule("embed_tokens.weight", "embed_tokens/embedding"),
    *_linear("layers.{i}.self_attn.q_proj", "layers_{i}/self_attn/q_proj", bias=False),
    *_linear("layers.{i}.self_attn.k_proj", "layers_{i}/self_attn/k_proj", bias=False),
    *_linear("layers.{i}.self_attn.v_proj", "layers_{i}/self_attn/v_proj", bias=False),
    *_linear("layers.{i}.self_attn.o_proj", "layers_{i}/self_attn/o_proj", bias=False),
    *_linear("layers.{i}.mlp.gate_proj", "layers_{i}/mlp/gate_proj", bias=False),
    *_linear("layers.{i}.mlp.up_proj", "layers_{i}/mlp/up_proj", bias=False),
    *_linear("layers.{i}.mlp.down_proj", "layers_{i}/mlp/down_proj", bias=False),
    Rule("layers.{i}.input_layernorm.weight", "layers_{i}/input_layernorm/weight"),
    Rule("layers.{i}.post_attention_layernorm.weight", "layers_{i}/post_attention_layernorm/weight"),
    Rule("norm.weight", "norm/weight"),
    Ignore("layers.{i}.self_attn.rotary_emb.inv_freq", "RoPE frequencies (old transformers saved them); recomputed "
           "from rope_theta"),
)

LLAMA_TIED_BODY = tuple(
    Rule("embed_tokens.weight", ("embed_tokens/embedding", "lm_head/kernel"), TIED_EMBEDDING)
    if isinstance(r, Rule) and r.source == "embed_tokens.weight" else r for r in LLAMA_BODY)

LLAMA_LM_HEAD = tuple(_linear("lm_head", "lm_head", bias=False))


# ---- OpenVLA-OFT / SemanticVLA extras ------------------------------------------------------------
def mlp_resnet(source: str, target: str) -> tuple:
    """OFT MLPResNet: layer_norm1, fc1, mlp_resnet_blocks.{i}.ffn.{0: LayerNorm, 1: Linear}, layer_norm2, fc2."""
    return (
        *_layer_norm(f"{source}layer_norm1", f"{target}layer_norm1"),
        *_linear(f"{source}fc1", f"{target}fc1"),
        *_layer_norm(f"{source}mlp_resnet_blocks.{{i}}.ffn.0", f"{target}mlp_resnet_blocks_{{i}}/ln"),
        *_linear(f"{source}mlp_resnet_blocks.{{i}}.ffn.1", f"{target}mlp_resnet_blocks_{{i}}/fc"),
        *_layer_norm(f"{source}layer_norm2", f"{target}layer_norm2"),
        *_linear(f"{source}fc2", f"{target}fc2"),
    )


# Keys are '<component>.<key in that component's state dict>' (see formats.SVLA_COMPONENTS).
SVLA_TORCH = (
    # OFT L1RegressionActionHead: self.model = MLPResNet(...)
    *mlp_resnet("action_head.model.", "action_head/model/"),
    # SemanticVLA SA-Coupler: three MLPResNets as attributes trans / rot / grip
    *mlp_resnet("action_head.{head}.", "action_head/{head}/"),
    # OFT ProprioProjector: fc1 (proprio -> D), GELU, fc2 (D -> D)
    *_linear("proprio_projector.fc1", "proprio_projector/fc1"),
    *_linear("proprio_projector.fc2", "proprio_projector/fc2"),
    # FiLM per DINOv2 block (OFT FiLMedVisionTransformerBlock.scale / .shift: Linear(D_llm -> D_vision))
    *_linear("film.blocks.{i}.scale", "dino_pruner/film_{i}/scale"),
    *_linear("film.blocks.{i}.shift", "dino_pruner/film_{i}/shift"),
    # samplers: SA-Pruner aggregation tokens [1, n, D]; ID-Pruner text MLP
    Rule("samplers.sa_pruner.agg_tokens", "dino_pruner/agg_tokens"),
    *_linear("samplers.id_pruner.text_proj.fc1", "siglip_pruner/text_proj/fc1"),
    *_linear("samplers.id_pruner.text_proj.fc2", "siglip_pruner/text_proj/fc2"),
    # Dense-Fuser MLPs per fusion point and tower
    *_linear("fusers.dense_fuser.{i}.{tower}.fc1", "dense_fuser_{i}/{tower}/fc1"),
    *_linear("fusers.dense_fuser.{i}.{tower}.fc2", "dense_fuser_{i}/{tower}/fc2"),
    # the VL tokens' own projector (fc1 1152 -> D, GELU, fc2)
    *_linear("vl_projector.fc1", "siglip_vl_projector/fc1"),
    *_linear("vl_projector.fc2", "siglip_vl_projector/fc2"),
)

OPENVLA_PROJECTOR = (
    *_linear("fc1", "fc1"),
    *_linear("fc2", "fc2"),
    *_linear("fc3", "fc3"),
)
