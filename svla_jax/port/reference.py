"""Small pure-PyTorch re-implementations used as independent references where the real library is absent.

- `TimmViT`: timm's VisionTransformer forward for the layouts OpenVLA uses (class token, register
  tokens, no_embed_class pos embed, LayerScale `ls1.gamma`, fused qkv, final norm, AttentionPoolLatent
  MAP head), with timm's exact state-dict key names. Written from timm's forward, not from the port.
- OpenVLA-OFT's `MLPResNet` / `L1RegressionActionHead`, `ProprioProjector` and a FiLM pair of Linears.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1e-5):
        super().__init__()
        self.gamma = nn.Parameter(init * torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, act: nn.Module):
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), act, nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim, num_heads, mlp_dim, layer_scale: bool, act):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim) if layer_scale else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, mlp_dim, act)
        self.ls2 = LayerScale(dim) if layer_scale else nn.Identity()

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class AttentionPoolLatent(nn.Module):
    """timm's MAP head: one learned latent query attends over the tokens, then a residual MLP."""

    def __init__(self, dim, num_heads, mlp_dim, act):
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.latent = nn.Parameter(torch.randn(1, 1, dim) * dim ** -0.5)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, mlp_dim, act)

    def forward(self, x):
        b, n, c = x.shape
        q = self.q(self.latent.expand(b, -1, -1)).reshape(b, 1, self.num_heads, self.head_dim).transpose(1, 2)
        kv = self.kv(x).reshape(b, n, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        k, v = kv.unbind(0)
        x = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, 1, c)
        x = self.proj(x)
        x = x + self.mlp(self.norm(x))
        return x[:, 0]


class TimmViT(nn.Module):
    """timm VisionTransformer(no_embed_class=True, ...) forward_features (+ MAP head via `pool`)."""

    def __init__(self, image_size=224, patch_size=14, dim=1024, depth=24, num_heads=16, mlp_dim=4096,
                 class_token=True, reg_tokens=0, layer_scale=True, map_head=False, act: nn.Module | None = None):
        super().__init__()
        act = act or nn.GELU()
        grid = image_size // patch_size
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, dim, patch_size, patch_size)
        self.cls_token = nn.Parameter(torch.randn(1, 1, dim) * 0.02) if class_token else None
        self.reg_token = nn.Parameter(torch.randn(1, reg_tokens, dim) * 0.02) if reg_tokens else None
        self.pos_embed = nn.Parameter(torch.randn(1, grid * grid, dim) * 0.02)
        self.blocks = nn.ModuleList([Block(dim, num_heads, mlp_dim, layer_scale, act) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.attn_pool = AttentionPoolLatent(dim, num_heads, mlp_dim, act) if map_head else None

    def forward_features(self, pixels):
        """pixels (normalised) [B, 3, H, W] -> final-normed tokens [B, prefix + N, D]."""
        x = self.patch_embed.proj(pixels).flatten(2).transpose(1, 2)
        x = x + self.pos_embed  # no_embed_class: positions for the patches only, added before the prefix
        prefix = [t.expand(x.shape[0], -1, -1) for t in (self.cls_token, self.reg_token) if t is not None]
        x = torch.cat(prefix + [x], dim=1)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)

    def pool(self, tokens):
        return self.attn_pool(tokens)


# ---- OpenVLA-OFT modules (prismatic/models/action_heads.py, projectors.py) ----------------------
class MLPResNetBlock(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x):
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    def __init__(self, num_blocks, input_dim, hidden_dim, output_dim):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """OFT's head: MLPResNet(2 blocks) from a step's action-token hidden states [*, tokens * D] to actions."""

    def __init__(self, input_dim=4096, hidden_dim=4096, action_dim=7, tokens_per_step=7, num_blocks=2):
        super().__init__()
        self.model = MLPResNet(num_blocks, input_dim * tokens_per_step, hidden_dim, action_dim)

    def forward(self, x):
        return self.model(x)


class SACouplerHead(nn.Module):
    """SemanticVLA's three heads (translation 3, rotation 3, gripper 1), each an OFT MLPResNet."""

    def __init__(self, input_dim, hidden_dim, num_blocks=2):
        super().__init__()
        self.trans = MLPResNet(num_blocks, input_dim, hidden_dim, 3)
        self.rot = MLPResNet(num_blocks, input_dim, hidden_dim, 3)
        self.grip = MLPResNet(num_blocks, input_dim, hidden_dim, 1)

    def forward(self, x):
        return torch.cat([self.trans(x), self.rot(x), self.grip(x)], dim=-1)


class ProprioProjector(nn.Module):
    def __init__(self, llm_dim, proprio_dim):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim, bias=True)
        self.fc2 = nn.Linear(llm_dim, llm_dim, bias=True)
        self.act_fn1 = nn.GELU()

    def forward(self, proprio):
        return self.fc2(self.act_fn1(self.fc1(proprio)))


class FiLMLinears(nn.Module):
    """OFT FiLMedVisionTransformerBlock's scale / shift: Linear(llm_dim -> vision_dim) each."""

    def __init__(self, llm_dim, vision_dim):
        super().__init__()
        self.scale = nn.Linear(llm_dim, vision_dim)
        self.shift = nn.Linear(llm_dim, vision_dim)

    def forward(self, cond):
        return self.scale(cond), self.shift(cond)


class FusedMLPProjector(nn.Module):
    """OpenVLA's fused-backbone projector: fc1 (in -> 4 in), GELU, fc2 (-> D_llm), GELU, fc3."""

    def __init__(self, fused_vision_dim, llm_dim):
        super().__init__()
        self.fc1 = nn.Linear(fused_vision_dim, 4 * fused_vision_dim)
        self.fc2 = nn.Linear(4 * fused_vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)
        self.act_fn1, self.act_fn2 = nn.GELU(), nn.GELU()

    def forward(self, x):
        return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(x)))))


def randomize_(module: nn.Module, std: float = 0.1, seed: int = 0) -> nn.Module:
    """Overwrites every parameter with N(0, std^2) (LayerNorm / RMSNorm / LayerScale weights: 1 + N(0, std^2)),
    so a parity test exercises every weight at a scale where a mistake shows (fresh inits are near-zero)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, param in module.named_parameters():
            noise = torch.randn(param.shape, generator=generator) * std
            is_gain = param.ndim == 1 and any(s in name for s in ("norm", "ls1", "ls2", "layer_scale", "ffn.0"))
            param.copy_((1.0 + noise) if is_gain and name.endswith(("weight", "gamma", "lambda1")) else noise)
    return module
