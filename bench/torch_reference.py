"""The PyTorch reference of the policy's pipeline shapes, for bench/latency.py and bench/train_step.py.

Not a port of SemanticVLA: the same work in the libraries a PyTorch user would run it with, so that
the JAX figures have a same-machine baseline. timm DINOv2-L/14-reg4 and SigLIP So400m/14 towers on
the B * num_images views, the HF SigLIP text tower where the config has an ID-Pruner, a 3-layer MLP
projector over the two towers' kept tokens (channel-concatenated, as the Sparse-Fuser does), HF
transformers Llama (SDPA attention) over the policy's LLM sequence with those visual tokens at its
start, and the MLP-ResNet action heads on the action placeholders' hidden states.

With `full_size=False` the towers and the LLM take the config's (tiny) dimensions, so the script can
be checked on a CPU.
"""
from __future__ import annotations

import torch
from torch import nn

DINO_TIMM, SIGLIP_TIMM = "vit_large_patch14_reg4_dinov2", "vit_so400m_patch14_siglip_224"
# PEFT target modules of the LoRA the policy trains: every linear of the towers' blocks and the LLM's layers
LORA_TARGET_MODULES = (r"(dino|siglip)\.blocks\.\d+\.(attn\.qkv|attn\.proj|mlp\.fc1|mlp\.fc2)"
                       r"|llm\.layers\.\d+\.(self_attn\.[qkvo]_proj|mlp\.(gate|up|down)_proj)")


def _tower(timm_name: str, vit, full_size: bool) -> nn.Module:
    import timm

    dims = dict(img_size=vit.image_size)
    if not full_size:
        dims.update(patch_size=vit.patch_size, embed_dim=vit.width, depth=vit.depth, num_heads=vit.num_heads,
                    mlp_ratio=vit.mlp_dim / vit.width)
    return timm.create_model(timm_name, pretrained=False, num_classes=0, **dims)


def build_bf16(make, device):
    """make() under bf16 default dtype on `device` (parameters created there, in bf16), seed 0."""
    torch.manual_seed(0)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.bfloat16)
    try:
        with torch.device(device):
            return make()
    finally:
        torch.set_default_dtype(previous)


def hf_llama(llm) -> nn.Module:
    """HF transformers LlamaModel (SDPA attention) of a svla_jax LlamaConfig's shapes."""
    from transformers import LlamaConfig, LlamaModel

    hf = LlamaConfig(vocab_size=llm.vocab_size, hidden_size=llm.width, intermediate_size=llm.mlp_dim,
                     num_hidden_layers=llm.depth, num_attention_heads=llm.num_heads,
                     num_key_value_heads=llm.num_kv_heads, rms_norm_eps=llm.norm_eps, rope_theta=llm.rope_theta,
                     max_position_embeddings=2048)
    hf._attn_implementation = "sdpa"
    return LlamaModel(hf)


class MLPResNetHead(nn.Module):
    def __init__(self, in_dim: int, width: int, out_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, width), nn.ReLU(),
                                 nn.LayerNorm(width), nn.Linear(width, width), nn.ReLU(),
                                 nn.LayerNorm(width), nn.Linear(width, width), nn.ReLU(),
                                 nn.LayerNorm(width), nn.Linear(width, out_dim))

    def forward(self, x):
        return self.net(x)


class TorchPipeline(nn.Module):
    """forward(images [B, V, 3, H, W], text_ids [B, T_text], rest_embeds [B, S - V * kept, D])
    -> list of head outputs [B, K, d] (one per head)."""

    def __init__(self, c, full_size: bool = True):
        from transformers import SiglipTextConfig, SiglipTextModel

        super().__init__()
        self.c = c
        self.dino = _tower(DINO_TIMM, c.dino, full_size)
        self.siglip = _tower(SIGLIP_TIMM, c.siglip, full_size)
        self.text = None
        if c.text is not None and "id" in (c.dino_pruner, c.siglip_pruner):
            t = c.text
            self.text = SiglipTextModel(SiglipTextConfig(
                vocab_size=t.vocab_size, hidden_size=t.width, intermediate_size=t.mlp_dim,
                num_hidden_layers=t.depth, num_attention_heads=t.num_heads, max_position_embeddings=t.max_len))
            self.text.requires_grad_(False)  # frozen, as in the policy
        llm = c.llm
        self.llm = hf_llama(llm)
        wide = self.dino.embed_dim + self.siglip.embed_dim
        self.projector = nn.Sequential(nn.Linear(wide, 4 * wide), nn.GELU(), nn.Linear(4 * wide, llm.width),
                                       nn.GELU(), nn.Linear(llm.width, llm.width))
        outs = (3, 3, 1) if c.action_head == "sa_coupler" else (c.action_dim,)
        self.heads = nn.ModuleList([MLPResNetHead(c.tokens_per_step * llm.width, llm.width, d) for d in outs])

    @property
    def num_visual_tokens(self) -> int:
        return self.c.num_images * self.c.num_kept_tokens

    def forward(self, images, text_ids, rest_embeds):
        c, kept = self.c, self.c.num_kept_tokens
        batch = images.shape[0]
        flat = images.flatten(0, 1)
        dino = self.dino.forward_features(flat)[:, -kept:]
        siglip = self.siglip.forward_features(flat)[:, -kept:]
        if self.text is not None:
            with torch.no_grad():
                self.text(input_ids=text_ids)
        visual = self.projector(torch.cat([dino, siglip], dim=-1)).reshape(batch, self.num_visual_tokens, -1)
        hidden = self.llm(inputs_embeds=torch.cat([visual.to(rest_embeds.dtype), rest_embeds], dim=1)).last_hidden_state
        steps = hidden[:, -c.num_action_tokens - 1:-1].reshape(batch, c.action_chunk, -1)
        return [head(steps) for head in self.heads]

    def example_inputs(self, batch_size: int, prompt_len: int, device, dtype=torch.bfloat16):
        c = self.c
        images = torch.rand(batch_size, c.num_images, 3, c.dino.image_size, c.dino.image_size, device=device,
                            dtype=dtype)
        text_len = c.text.max_len if c.text is not None else 1
        text_ids = torch.randint(0, c.text.vocab_size if c.text is not None else 2, (batch_size, text_len),
                                 device=device)
        rest = c.seq_len(prompt_len) - self.num_visual_tokens
        rest_embeds = torch.randn(batch_size, rest, c.llm.width, device=device, dtype=dtype)
        return images, text_ids, rest_embeds


def add_lora(pipeline: TorchPipeline, rank: int, alpha: float):
    """PEFT LoRA on every linear of the towers' blocks and the LLM's layers (adapters in fp32, PEFT's
    default); the projector and the heads train in full, the rest is frozen. -> the PEFT model."""
    from peft import LoraConfig, get_peft_model

    model = get_peft_model(pipeline, LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0,
                                                target_modules=LORA_TARGET_MODULES))
    for module in (pipeline.projector, pipeline.heads):
        module.requires_grad_(True)
    return model
