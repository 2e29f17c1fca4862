"""LoRA: a dense layer with an optional low-rank adapter, and merging adapters into base weights.

Every linear layer of the model is a `Dense` from this file, so any of them can carry an adapter.
Which ones do is decided by a regex over the layer's module path ("llm/layers_3/self_attn/q_proj"),
as PEFT's `target_modules` does. Parameters: `kernel` [in, out], `bias` [out], and, where targeted,
`lora_a` [in, r] and `lora_b` [r, out] with `lora_b` zero-initialised, so a fresh adapter leaves the
layer's output unchanged. The adapter adds (alpha / r) * x @ lora_a @ lora_b.
"""
from __future__ import annotations

import dataclasses
import re
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.int8_matmul import int8_matmul

Initializer = Callable[..., jax.Array]


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """rank 0 disables adapters everywhere; `targets` is matched with re.search on module paths."""

    rank: int = 0
    alpha: float = 0.0
    targets: str = ""

    def __post_init__(self):
        if self.rank < 0:
            raise ValueError(f"lora.rank must be >= 0, got {self.rank}")
        if self.rank > 0 and not self.targets:
            raise ValueError("lora.rank > 0 needs lora.targets, a regex over module paths")
        re.compile(self.targets)  # fail early on a bad pattern

    @property
    def enabled(self) -> bool:
        return self.rank > 0

    @property
    def scale(self) -> float:
        return self.alpha / self.rank

    def applies_to(self, module_path: str) -> bool:
        return self.enabled and re.search(self.targets, module_path) is not None


NO_LORA = LoRAConfig()

# PyTorch nn.Linear initialisation (kaiming-uniform with a=sqrt(5), i.e. U(-1/sqrt(in), 1/sqrt(in)))
# so a freshly initialised model has the same statistics as the reference implementation.
torch_linear_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def torch_bias_init(fan_in: int) -> Initializer:
    bound = 1.0 / max(fan_in, 1) ** 0.5
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound, bound)


class Dense(nn.Module):
    """y = x @ kernel + bias (+ LoRA). Computes in `dtype`, stores parameters in `param_dtype`.

    x: [..., in] -> [..., features].
    """

    features: int
    use_bias: bool = True
    lora: LoRAConfig = NO_LORA
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    kernel_init: Initializer = torch_linear_init
    bias_init: Initializer | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        kernel = self.param("kernel", self.kernel_init, (fan_in, self.features), self.param_dtype)
        x = x.astype(self.dtype)
        if self.has_variable("params", "kernel_scale"):  # weight-only int8 (see quantize.py)
            y = int8_matmul(x, kernel, self.get_variable("params", "kernel_scale"))
        else:
            y = jnp.einsum("...i,io->...o", x, kernel.astype(self.dtype))
        if self.use_bias:
            bias_init = self.bias_init or torch_bias_init(fan_in)
            bias = self.param("bias", bias_init, (self.features,), self.param_dtype)
            y = y + bias.astype(self.dtype)
        if self.lora.applies_to("/".join(self.scope.path)):
            lora_a = self.param("lora_a", torch_linear_init, (fan_in, self.lora.rank), self.param_dtype)
            lora_b = self.param("lora_b", nn.initializers.zeros, (self.lora.rank, self.features), self.param_dtype)
            low_rank = jnp.einsum("...i,ir->...r", x, lora_a.astype(self.dtype))
            y = y + jnp.einsum("...r,ro->...o", low_rank, lora_b.astype(self.dtype)) * self.lora.scale
        return y


def merge_lora(params: Any, lora: LoRAConfig) -> Any:
    """Folds every adapter into its kernel: kernel + (alpha/r) * lora_a @ lora_b; drops lora_a/lora_b.

    The result is applied with a model whose LoRAConfig is NO_LORA (see `SemanticVLAConfig.without_lora`).
    """

    def merge(node):
        if not isinstance(node, dict):
            return node
        node = {k: merge(v) for k, v in node.items()}
        if "lora_a" in node:
            lora_a, lora_b = node.pop("lora_a"), node.pop("lora_b")
            delta = jnp.einsum("...ir,...ro->...io", lora_a.astype(jnp.float32), lora_b.astype(jnp.float32))
            node["kernel"] = (node["kernel"].astype(jnp.float32) + lora.scale * delta).astype(node["kernel"].dtype)
        return node

    return merge(_unfreeze(params))


def _unfreeze(tree: Any) -> Any:
    if hasattr(tree, "items"):
        return {k: _unfreeze(v) for k, v in tree.items()}
    return tree
