"""Vision transformer towers in timm's layout: DINOv2-L/14 with registers and SigLIP So400m/14.

Parameter names follow timm (`patch_embed/proj`, `cls_token`, `reg_token`, `pos_embed`,
`blocks_{i}/{norm1,attn/qkv,attn/proj,ls1/gamma,norm2,mlp/fc1,mlp/fc2,ls2/gamma}`, `norm`,
`attn_pool/...`), so OpenVLA's timm featurizers port one-to-one.

The tower is used block by block: the policy interleaves the two towers to run the Dense-Fuser
between chosen blocks and feeds FiLM parameters into each block, so the tower exposes `embed`
and `blocks[i]` rather than a single opaque forward. `__call__` is the plain tower forward
(final LayerNorm applied), used for porting parity against timm / HF.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.attention import dot_product_attention
from svla_jax.models.gelu import gelu
from svla_jax.models.layer_norm import LayerNorm
from svla_jax.models.lora import NO_LORA, Dense, LoRAConfig
from svla_jax.models.sa_pruner import apply_film

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HALF = (0.5, 0.5, 0.5)


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    image_size: int = 224
    patch_size: int = 14
    width: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_dim: int = 4096
    num_registers: int = 0
    class_token: bool = False
    layer_scale: bool = False
    gelu_approximate: bool = False  # tanh-GELU (HF SigLIP) or exact (timm towers)
    norm_eps: float = 1e-6
    map_head: bool = False  # SigLIP's attention-pooling head (unused by the policy, kept for porting)
    pixel_mean: Sequence[float] = IMAGENET_MEAN
    pixel_std: Sequence[float] = IMAGENET_STD

    def __post_init__(self):
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not a multiple of num_heads {self.num_heads}")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_prefix_tokens(self) -> int:
        """Tokens before the patches: [cls][registers]."""
        return int(self.class_token) + self.num_registers


def dinov2_large_reg4(image_size: int = 224) -> ViTConfig:
    """timm vit_large_patch14_reg4_dinov2 at 224 px (~304M parameters)."""
    return ViTConfig(image_size=image_size, patch_size=14, width=1024, depth=24, num_heads=16, mlp_dim=4096,
                     num_registers=4, class_token=True, layer_scale=True)


def siglip_so400m(image_size: int = 224) -> ViTConfig:
    """timm vit_so400m_patch14_siglip_224 (~428M parameters with its pooling head).

    timm builds it with its default exact GELU (HF's SiglipVisionModel uses tanh-GELU); OpenVLA loads
    the timm model, so exact GELU is what its weights were fine-tuned with. HF ports set it per source.
    """
    return ViTConfig(image_size=image_size, patch_size=14, width=1152, depth=27, num_heads=16, mlp_dim=4304,
                     gelu_approximate=False, map_head=True, pixel_mean=HALF, pixel_std=HALF)


def to_unit_range(images: jax.Array) -> jax.Array:
    """uint8 [0, 255] or float [0, 1] images -> float32 [0, 1]."""
    if jnp.issubdtype(images.dtype, jnp.integer):
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


class LayerScale(nn.Module):
    @nn.compact
    def __call__(self, x):
        gamma = self.param("gamma", nn.initializers.constant(1e-5), (x.shape[-1],), jnp.float32)
        return x * gamma.astype(x.dtype)


def _block_dense(module: nn.Module, features: int, name: str) -> Dense:
    """A linear layer of Mlp or Attention, with the module's LoRA, dtype and bias placement."""
    return Dense(features, lora=module.lora, dtype=module.dtype, bias_epilogue=not module.bias_after_gemm,
                 name=name)


class Mlp(nn.Module):
    hidden: int
    out: int
    gelu_approximate: bool = False
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32
    bias_after_gemm: bool = False  # TransformerBlock's

    @nn.compact
    def __call__(self, x):
        x = gelu(_block_dense(self, self.hidden, "fc1")(x), self.gelu_approximate)
        return _block_dense(self, self.out, "fc2")(x)


class Attention(nn.Module):
    """Multi-head self-attention with timm's fused qkv projection ([D, 3D], output order q|k|v)."""

    num_heads: int
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32
    attention_impl: str | None = None
    bias_after_gemm: bool = False  # TransformerBlock's

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None, kv_length: int | None = None) -> jax.Array:
        """x [B, T, D], mask bool [B, 1, T, T] or None -> [B, T, D]; tokens from kv_length on are padding."""
        batch, length, width = x.shape
        qkv = _block_dense(self, 3 * width, "qkv")(x)
        qkv = qkv.reshape(batch, length, 3, self.num_heads, width // self.num_heads)
        out = dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], mask, self.attention_impl,
                                    kv_length)
        return _block_dense(self, width, "proj")(out.reshape(batch, length, width))


class TransformerBlock(nn.Module):
    """Pre-LN block: x += ls1(attn(norm1(x))); FiLM; x += ls2(mlp(norm2(x))).

    FiLM (SA-Pruner) sits between attention and MLP, on the residual stream:
    x = x * (1 + gamma) + beta, with gamma, beta [B, D] from the instruction.

    bias_after_gemm: the linear layers add their biases in the elementwise kernel that follows each GEMM
    (the GELU, the q/k/v split, the residual add and the next LayerNorm) rather than in cuBLAS's
    epilogue (`lora.Dense.bias_epilogue`). The same values. It pays where the biases are slices of
    `deploy.pack_vectors`' flat array, which an epilogue needs copied out first (the inference layout:
    `deploy.inference_config` turns it on); in the train step it costs more bytes than it saves
    (docs/BENCHMARKS.md, "Fewer bytes per train step").
    """

    num_heads: int
    mlp_dim: int
    layer_scale: bool = False
    gelu_approximate: bool = False
    norm_eps: float = 1e-6
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32
    attention_impl: str | None = None
    bias_after_gemm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, film: tuple[jax.Array, jax.Array] | None = None,
                 mask: jax.Array | None = None, kv_length: int | None = None) -> jax.Array:
        """x [B, T, D] -> [B, T, D]; tokens from kv_length on are padding (attended by none)."""
        width = x.shape[-1]
        norm = lambda name: LayerNorm(epsilon=self.norm_eps, dtype=self.dtype, name=name)
        scale = (lambda name: LayerScale(name=name)) if self.layer_scale else (lambda name: (lambda y: y))
        attn = Attention(self.num_heads, self.lora, self.dtype, self.attention_impl, self.bias_after_gemm,
                         name="attn")
        x = x + scale("ls1")(attn(norm("norm1")(x), mask, kv_length))
        if film is not None:
            x = apply_film(x, *film)
        mlp = Mlp(self.mlp_dim, width, self.gelu_approximate, self.lora, self.dtype, self.bias_after_gemm,
                  name="mlp")
        return x + scale("ls2")(mlp(norm("norm2")(x)))


class MAPHead(nn.Module):
    """timm AttentionPoolLatent (SigLIP's multi-head attention pooling): [B, T, D] -> [B, D]."""

    num_heads: int
    mlp_dim: int
    gelu_approximate: bool = True
    norm_eps: float = 1e-6
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        batch, length, width = x.shape
        head_dim = width // self.num_heads
        latent = self.param("latent", nn.initializers.normal(width ** -0.5), (1, 1, width), jnp.float32)
        q = Dense(width, dtype=self.dtype, name="q")(jnp.broadcast_to(latent, (batch, 1, width)))
        kv = Dense(2 * width, dtype=self.dtype, name="kv")(x).reshape(batch, length, 2, self.num_heads, head_dim)
        out = dot_product_attention(q.reshape(batch, 1, self.num_heads, head_dim), kv[:, :, 0], kv[:, :, 1])
        out = Dense(width, dtype=self.dtype, name="proj")(out.reshape(batch, 1, width))
        mlp = Mlp(self.mlp_dim, width, self.gelu_approximate, dtype=self.dtype, name="mlp")
        out = out + mlp(LayerNorm(epsilon=self.norm_eps, dtype=self.dtype, name="norm")(out))
        return out[:, 0]


class VisionTower(nn.Module):
    """A ViT. `embed` -> tokens [B, prefix + N (+ extra), D]; `blocks[i]`; `norm`; `attn_pool`."""

    config: ViTConfig
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32
    attention_impl: str | None = None
    bias_after_gemm: bool = False  # TransformerBlock's

    def setup(self):
        c = self.config
        self.patch_embed = PatchEmbed(c.patch_size, c.width, self.dtype)
        if c.class_token:
            self.cls_token = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, c.width), jnp.float32)
        if c.num_registers:
            self.reg_token = self.param("reg_token", nn.initializers.normal(1e-6), (1, c.num_registers, c.width),
                                        jnp.float32)
        self.pos_embed = self.param("pos_embed", nn.initializers.normal(0.02), (1, c.num_patches, c.width),
                                    jnp.float32)
        self.blocks = [
            TransformerBlock(c.num_heads, c.mlp_dim, c.layer_scale, c.gelu_approximate, c.norm_eps, self.lora,
                             self.dtype, self.attention_impl, self.bias_after_gemm)
            for _ in range(c.depth)
        ]
        self.norm = LayerNorm(epsilon=c.norm_eps, dtype=self.dtype)
        if c.map_head:
            self.attn_pool = MAPHead(c.num_heads, c.mlp_dim, c.gelu_approximate, c.norm_eps, self.dtype)

    def embed(self, images: jax.Array) -> jax.Array:
        """images uint8/float [B, H, W, 3] (RGB) -> tokens [B, prefix + N, D].

        Pixel normalisation is the tower's own (ImageNet for DINOv2, 0.5/0.5 for SigLIP). Positional
        embeddings cover the patches only; class and register tokens carry none (timm reg4 layout).
        """
        c = self.config
        if images.shape[1:] != (c.image_size, c.image_size, 3):
            raise ValueError(f"images of shape {images.shape[1:]} given; this tower takes "
                             f"({c.image_size}, {c.image_size}, 3): resize in the data pipeline")
        pixels = (to_unit_range(images) - jnp.asarray(c.pixel_mean)) / jnp.asarray(c.pixel_std)
        tokens = self.patch_embed(pixels) + self.pos_embed.astype(self.dtype)
        prefix = []
        batch = images.shape[0]
        if c.class_token:
            prefix.append(jnp.broadcast_to(self.cls_token, (batch, 1, c.width)))
        if c.num_registers:
            prefix.append(jnp.broadcast_to(self.reg_token, (batch, c.num_registers, c.width)))
        return jnp.concatenate([p.astype(self.dtype) for p in prefix] + [tokens], axis=1)

    def pool(self, tokens: jax.Array) -> jax.Array:
        """Final-normed tokens [B, T, D] -> pooled [B, D] (SigLIP's MAP head)."""
        return self.attn_pool(tokens)

    def __call__(self, images: jax.Array) -> jax.Array:
        """Plain tower forward: images [B, H, W, 3] -> final-normed tokens [B, prefix + N, D]."""
        tokens = self.embed(images)
        for block in self.blocks:
            tokens = block(tokens)
        tokens = self.norm(tokens)
        if self.config.map_head and self.is_initializing():
            self.pool(tokens)
        return tokens


class _PatchProjection(nn.Module):
    """The parameters of timm's `patch_embed.proj` (a strided conv): kernel [p, p, 3, D], bias [D]."""

    patch_size: int
    width: int
    channels: int = 3

    @nn.compact
    def __call__(self):
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (self.patch_size, self.patch_size, self.channels, self.width))
        return kernel, self.param("bias", nn.initializers.zeros, (self.width,))


class PatchEmbed(nn.Module):
    """Non-overlapping patches -> linear embedding (timm `patch_embed.proj`, a strided conv).

    Computed as patch extraction (a reshape) and one GEMM rather than as a convolution: the same
    function and parameters (`proj/kernel` [p, p, 3, D] as nn.Conv lays them out), but XLA keeps a GEMM
    inside its CUDA graphs, while the cuDNN convolutions ran outside them in the H200 batch-1 profile
    (docs/BENCHMARKS.md, "Inference latency")."""

    patch_size: int
    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        """pixels float [B, H, W, C] -> [B, (H/p)*(W/p), D], row-major patch order."""
        batch, height, width, channels = pixels.shape
        p = self.patch_size
        if height % p or width % p:
            raise ValueError(f"image {height}x{width} is not a multiple of patch_size {p}: resize it to the "
                             f"tower's image_size (a multiple of {p})")
        kernel, bias = _PatchProjection(p, self.width, channels, name="proj")()
        patches = pixels.astype(self.dtype).reshape(batch, height // p, p, width // p, p, channels)
        out = jnp.einsum("bhpwqc,pqcd->bhwd", patches, kernel.astype(self.dtype)) + bias.astype(self.dtype)
        return out.reshape(batch, -1, self.width)
