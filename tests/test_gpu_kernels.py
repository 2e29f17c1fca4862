"""The two changes that bench.gpu_kernels counted (fewer GPU kernels in the batch-1 forward) keep the
function: LayerNorm's centred variance against torch.nn.LayerNorm, Dense's bias outside the GEMM
against the bias in it (values and gradients); and the counter itself on a known HLO entry."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from bench.gpu_kernels import count_launches
from svla_jax.models.layer_norm import LayerNorm
from svla_jax.models.lora import Dense


def test_layer_norm_matches_torch_on_rows_with_a_large_mean():
    # activations with a mean far from 0 (DINOv2's residual stream has such channels): E[x^2] - E[x]^2 loses
    # the variance to float32 cancellation, the centred form (torch's) does not
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(4, 7, 256)) + 3000.0).astype(np.float32)
    scale = rng.normal(size=256).astype(np.float32)
    bias = rng.normal(size=256).astype(np.float32)
    reference = torch.nn.LayerNorm(256, eps=1e-6)
    with torch.no_grad():
        reference.weight.copy_(torch.from_numpy(scale))
        reference.bias.copy_(torch.from_numpy(bias))
        want = reference(torch.from_numpy(x)).numpy()
    params = {"params": {"scale": jnp.asarray(scale), "bias": jnp.asarray(bias)}}
    ours = np.asarray(LayerNorm(epsilon=1e-6).apply(params, jnp.asarray(x)))
    np.testing.assert_allclose(ours, want, atol=2e-3, rtol=0)
    fast = np.asarray(nn.LayerNorm(epsilon=1e-6, use_fast_variance=True).apply(params, jnp.asarray(x)))
    assert np.abs(fast - want).max() > 0.05  # what the centred form avoids (and why the check above can fail)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_dense_bias_outside_the_gemm_equals_bias_epilogue(dtype):
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 24), dtype)
    in_gemm, outside = Dense(40, dtype=dtype), Dense(40, dtype=dtype, bias_epilogue=False)
    params = in_gemm.init(jax.random.PRNGKey(1), x)
    assert jax.tree.structure(params) == jax.tree.structure(outside.init(jax.random.PRNGKey(1), x))
    loss = lambda module: lambda p, x: jnp.sum(jnp.sin(module.apply(p, x).astype(jnp.float32)))
    want = jax.value_and_grad(loss(in_gemm), argnums=(0, 1))(params, x)
    got = jax.value_and_grad(loss(outside), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))
    jaxpr = str(jax.make_jaxpr(lambda p, x: outside.apply(p, x))(params, x))
    assert "optimization_barrier" in jaxpr  # what keeps XLA's GEMM rewriter from taking the add
    # ... in the forward pass only: one on the output gradient would keep XLA from merging the GEMMs that
    # share it (a LoRA layer's base and adapter input gradients)
    backward = str(jax.make_jaxpr(jax.grad(loss(outside), argnums=(0, 1)))(params, x))
    assert backward.count("optimization_barrier") == 1, backward


# the entry computation of a GPU-compiled program, cut down: 2 parameters, a bitcast, a cuBLAS GEMM,
# a Triton norm fusion, two loop fusions (one in the ROOT tuple's operands), a get-tuple-element
_ENTRY = """
HloModule jit_f

%fused_computation (p: bf16[4]) -> bf16[4] {
  ROOT %p = bf16[4]{0} parameter(0)
}

ENTRY %main.1 (x: bf16[8,16], w: bf16[16,32]) -> (bf16[8,32], bf16[8,32]) {
  %x = bf16[8,16]{1,0} parameter(0), metadata={op_name="x"}
  %w = bf16[16,32]{1,0} parameter(1), metadata={op_name="w"}
  %bitcast.1 = bf16[128]{0} bitcast(%x)
  %custom-call.3 = (bf16[8,32]{1,0}, s8[4194304]{0}) custom-call(%x, %w), custom_call_target="__cublas$lt$matmul", metadata={op_name="jit(f)/Model/blocks_3/mlp/fc1/...i,io->...o/dot_general"}
  %get-tuple-element.2 = bf16[8,32]{1,0} get-tuple-element(%custom-call.3), index=0
  %norm_fusion = bf16[8,32]{1,0} fusion(%get-tuple-element.2), kind=kCustom, calls=%fused_computation, metadata={op_name="jit(f)/Model/blocks_3/norm2/convert_element_type"}
  %loop_fusion = bf16[8,32]{1,0} fusion(%norm_fusion), kind=kLoop, calls=%fused_computation, metadata={op_name="jit(f)/Model/blocks_12/mlp/mul"}
  %loop_fusion.1 = bf16[8,32]{1,0} fusion(%norm_fusion), kind=kLoop, calls=%fused_computation, metadata={op_name="jit(f)/Model/blocks_4/mlp/mul"}
  ROOT %tuple = (bf16[8,32]{1,0}, bf16[8,32]{1,0}) tuple(%loop_fusion, %loop_fusion.1)
}
"""


def test_count_launches_of_a_known_entry_computation():
    counts = count_launches(_ENTRY)
    assert counts["total"] == 4
    assert counts["by_kind"] == {"fusion:kLoop": 2, "cc:__cublas$lt$matmul": 1, "fusion:kCustom": 1}
    assert counts["by_source"] == {"fusion:kLoop mlp/mul": 2,  # layers 12 and 4 folded into one row
                                   "cc:__cublas$lt$matmul ...i,io->...o/dot_general": 1,
                                   "fusion:kCustom norm2/convert_element_type": 1}


# a fusion that reads its first operand only through a slice (a bias out of a packed flat array), and one
# that reads all of it
_SLICED = """
HloModule jit_g

%fused_slice (p0: f32[1024], p1: f32[8,16]) -> f32[8,16] {
  %p0 = f32[1024]{0} parameter(0)
  %slice.1 = f32[16]{0} slice(%p0), slice={[32:48]}
  %broadcast.1 = f32[8,16]{1,0} broadcast(%slice.1), dimensions={1}
  %p1 = f32[8,16]{1,0} parameter(1)
  ROOT %add.1 = f32[8,16]{1,0} add(%p1, %broadcast.1)
}

%fused_sum (q0: f32[1024]) -> f32[] {
  %q0 = f32[1024]{0} parameter(0)
  %zero = f32[] constant(0)
  ROOT %reduce.1 = f32[] reduce(%q0, %zero), dimensions={0}, to_apply=%fused_slice
}

ENTRY %main.2 (flat: f32[1024], y: f32[8,16]) -> (f32[8,16], f32[]) {
  %flat = f32[1024]{0} parameter(0), metadata={op_name="flat"}
  %y = f32[8,16]{1,0} parameter(1), metadata={op_name="y"}
  %loop_add = f32[8,16]{1,0} fusion(%flat, %y), kind=kLoop, calls=%fused_slice, metadata={op_name="jit(g)/blocks_2/attn/add"}
  %input_reduce = f32[] fusion(%flat), kind=kInput, calls=%fused_sum, metadata={op_name="jit(g)/reduce_sum"}
  ROOT %tuple = (f32[8,16]{1,0}, f32[]) tuple(%loop_add, %input_reduce)
}
"""


def test_launch_bytes_counts_operands_results_and_slices():
    from bench.gpu_kernels import launch_bytes

    known = launch_bytes(_ENTRY)
    # the GEMM reads x (8x16 bf16) and w (16x32), writes 8x32 (its workspace not counted); each of the
    # three fusions reads and writes one 8x32 bf16 array
    assert known["library"] == 2 * (8 * 16 + 16 * 32 + 8 * 32)
    assert known["fusion"] == 3 * 2 * 2 * (8 * 32)
    sliced = launch_bytes(_SLICED)
    # the add reads 16 of flat's 1,024 floats, all of y, and writes 8x16; the reduction reads all of flat
    assert sliced["fusion"] == 4 * (16 + 2 * 8 * 16) + 4 * (1024 + 1)
    assert sliced["fusion_by_source"] == {"attn/add": 4 * (16 + 2 * 8 * 16), "jit(g)/reduce_sum": 4 * (1024 + 1)}
