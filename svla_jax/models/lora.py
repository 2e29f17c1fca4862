"""LoRA: a dense layer with an optional low-rank adapter, and merging adapters into base weights.

Every linear layer of the model is a `Dense` from this file, so any of them can carry an adapter.
Which ones do is decided by a regex over the layer's module path ("llm/layers_3/self_attn/q_proj"),
as PEFT's `target_modules` does. Parameters: `kernel` [in, out], `bias` [out], and, where targeted,
`lora_a` [in, r] and `lora_b` [r, out] with `lora_b` zero-initialised, so a fresh adapter leaves the
layer's output unchanged. The adapter adds (alpha / r) * x @ lora_a @ lora_b.
"""
from __future__ import annotations

import dataclasses
import functools
import re
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models.int8_matmul import int8_matmul

Initializer = Callable[..., jax.Array]


LORA_BACKWARDS = ("explicit", "autodiff")


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """rank 0 disables adapters everywhere; `targets` is matched with re.search on module paths.

    backward: "explicit" (`low_rank_update`'s hand-written backward pass) or "autodiff" (JAX's
    transpose of the two einsums: the same gradients, kept as the baseline for benchmarks).
    separate_gemms (explicit backward only): keep the adapter's GEMMs apart from the base layer's, which XLA
    otherwise merges by concatenating the frozen kernel with lora_a / lora_b at every step; see
    `low_rank_update`. Off by default: on one H100 the full-size train step ran 1.9% slower with it
    (270.0 against 264.9 ms pipelined, docs/BENCHMARKS.md, 2026-12-22), although it moves fewer bytes.
    """

    rank: int = 0
    alpha: float = 0.0
    targets: str = ""
    backward: str = "explicit"
    separate_gemms: bool = False

    def __post_init__(self):
        if self.rank < 0:
            raise ValueError(f"lora.rank must be >= 0, got {self.rank}")
        if self.rank > 0 and not self.targets:
            raise ValueError("lora.rank > 0 needs lora.targets, a regex over module paths")
        re.compile(self.targets)  # fail early on a bad pattern
        if self.backward not in LORA_BACKWARDS:
            raise ValueError(f"lora.backward must be one of {LORA_BACKWARDS}, got {self.backward!r}")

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
    # False: the bias is added by the elementwise kernel that consumes y (a GELU, the q/k/v split, the
    # residual add and the next LayerNorm), not in the GEMM's epilogue. Where the bias is a slice of
    # deploy.pack_vectors' flat array, cuBLAS's epilogue needs it copied into a buffer of its own first: one
    # more kernel per layer. The optimization barrier (a no-op at run time) keeps XLA's GEMM rewriter from
    # moving the add into the GEMM. The same values either way.
    bias_epilogue: bool = True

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
            bias = bias.astype(self.dtype)
            y = y + bias if self.bias_epilogue else add_bias_after_gemm(y, bias)
        if self.lora.applies_to("/".join(self.scope.path)):
            lora_a = self.param("lora_a", torch_linear_init, (fan_in, self.lora.rank), self.param_dtype)
            lora_b = self.param("lora_b", nn.initializers.zeros, (self.lora.rank, self.features), self.param_dtype)
            if self.lora.backward == "explicit":
                y = y + low_rank_update(x, lora_a, lora_b, self.lora.scale, jnp.dtype(self.dtype),
                                        self.lora.separate_gemms)
            else:
                y = y + low_rank_product(x, lora_a, lora_b, self.lora.scale, jnp.dtype(self.dtype))
        return y


@jax.custom_vjp
def add_bias_after_gemm(y: jax.Array, bias: jax.Array) -> jax.Array:
    """y [..., n] + bias [n], the add kept out of the GEMM that made y (`Dense.bias_epilogue`). The barrier
    is in the forward pass only: a barrier on the cotangent too would keep XLA from merging the GEMMs
    that share it (a LoRA layer's base and adapter input gradients: 152 more cuBLAS calls per full-size
    train step)."""
    return jax.lax.optimization_barrier(y) + bias


def _add_bias_fwd(y, bias):
    return add_bias_after_gemm(y, bias), None


def _add_bias_bwd(_, cotangent):
    # lax.reduce with add, summed in the cotangent's dtype: autodiff's transpose of the broadcast, bit for bit
    # (jnp.sum would accumulate bf16 in float32)
    zero = jnp.zeros((), cotangent.dtype)
    return cotangent, jax.lax.reduce(cotangent, zero, jax.lax.add, tuple(range(cotangent.ndim - 1)))


add_bias_after_gemm.defvjp(_add_bias_fwd, _add_bias_bwd)


def low_rank_product(x: jax.Array, lora_a: jax.Array, lora_b: jax.Array, scale: float, dtype: Any) -> jax.Array:
    """scale * x @ lora_a @ lora_b in `dtype`, differentiated by JAX's own rules. x: [..., in] -> [..., out]."""
    return _low_rank_forward(x, lora_a, lora_b, scale, dtype)[0]


def _low_rank_forward(x, lora_a, lora_b, scale, dtype):
    """(scale * x @ lora_a @ lora_b, x @ lora_a): the product and its [..., r] intermediate. The scale goes
    on lora_b's [r, out] (in its conversion to `dtype`), not on the [..., out] product, which XLA then adds
    to the layer's output inside the GEMM (a multiply after it would be a kernel of its own)."""
    low_rank = jnp.einsum("...i,ir->...r", x, lora_a.astype(dtype))
    return jnp.einsum("...r,ro->...o", low_rank, (lora_b * scale).astype(dtype)), low_rank


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def low_rank_update(x: jax.Array, lora_a: jax.Array, lora_b: jax.Array, scale: float, dtype: Any,
                    separate_gemms: bool = False) -> jax.Array:
    """scale * x @ lora_a @ lora_b, computed in `dtype`. x: [..., in], lora_a: [in, r], lora_b: [r, out].

    `low_rank_product` with a hand-written backward pass. Autodiff's transpose of
    `x @ lora_a` and `low_rank @ lora_b` makes each adapter gradient as [r, in] / [out, r] in the
    compute dtype, then transposes it and converts it to the parameters' dtype: one more pass per
    adapter gradient in every layer (kernels named after these transposes take ~12 ms of the full-size
    train step's profile, docs/BENCHMARKS.md). Here each gradient is one GEMM that contracts the token
    rows and writes [in, r] / [r, out] directly, accumulated and stored in float32.

    separate_gemms: XLA's dot merger joins GEMMs that share an operand. Here that is x @ kernel with
    x @ lora_a in the forward pass, and d_y @ kernel^T with d_y @ lora_b^T in the backward, each merged
    GEMM reading a concatenation of the frozen kernel and an adapter matrix that is rebuilt at every step
    (a copy of every adapted base weight, forward and backward), its output then sliced. An optimization
    barrier on x (forward) and on d_y (backward, the adapter's uses only) keeps them apart: the base GEMM's
    output is a buffer of its own, into which the second cuBLAS GEMM adds the adapter's [..., out] product
    (beta = 1). One more read of x and of d_y per layer, far fewer bytes per train step
    (docs/BENCHMARKS.md, "Fewer bytes per train step"). The same values either way. Timed, it was slower
    (the full-size step on an H100: 270.0 ms against 264.9 ms merged), so it is off by default.
    """
    return _low_rank_fwd(x, lora_a, lora_b, scale, dtype, separate_gemms)[0]


def _low_rank_fwd(x, lora_a, lora_b, scale, dtype, separate_gemms):
    adapter_input = jax.lax.optimization_barrier(x) if separate_gemms else x
    y, low_rank = _low_rank_forward(adapter_input, lora_a, lora_b, scale, dtype)
    return y, (x, low_rank, lora_a, lora_b)


def _low_rank_bwd(scale, dtype, separate_gemms, residuals, d_y):
    x, low_rank, lora_a, lora_b = residuals
    if separate_gemms:  # (this d_y is the adapter's; the base layer's input gradient reads the unbarred one)
        d_y = jax.lax.optimization_barrier(d_y)
    rows = lambda t: t.reshape(-1, t.shape[-1])  # [..., n] -> [tokens, n]: a bitcast
    contract_rows = (((0,), (0,)), ((), ()))
    # the scale goes on the [..., r] and [r, out] products, not on d_y's [..., out]
    d_low_rank = jnp.einsum("...o,ro->...r", d_y, lora_b.astype(dtype)) * scale
    d_lora_b = jax.lax.dot_general(rows(low_rank), rows(d_y), contract_rows,
                                   preferred_element_type=jnp.float32) * scale
    d_lora_a = jax.lax.dot_general(rows(x), rows(d_low_rank), contract_rows, preferred_element_type=jnp.float32)
    d_x = jnp.einsum("...r,ir->...i", d_low_rank, lora_a.astype(dtype))
    return d_x.astype(x.dtype), d_lora_a.astype(lora_a.dtype), d_lora_b.astype(lora_b.dtype)


low_rank_update.defvjp(_low_rank_fwd, _low_rank_bwd)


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
