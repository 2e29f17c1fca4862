"""The Pallas int8 GEMM (Pallas's interpreter on CPU) against a float64 NumPy product, its tilings and
its implementation switch."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.models import int8_matmul as gemm
from svla_jax.models.lora import Dense
from svla_jax.models.quantize import quantize_int8


def _operands(m, k, n, seed=0):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.standard_normal((m, k)), jnp.bfloat16)
    kernel = jnp.asarray(rng.integers(-127, 128, (k, n)), jnp.int8)
    scale = jnp.asarray(rng.uniform(1e-3, 1e-2, n), jnp.float32)
    reference = (np.asarray(x, np.float64) @ np.asarray(kernel, np.float64)) * np.asarray(scale, np.float64)
    return x, kernel, scale, reference


@pytest.mark.parametrize("m,k,n,tiling", [
    (128, 256, 512, None),                      # the batch-1 LLM case: all rows in one tile
    (130, 128, 48, None),                       # rows padded to two tiles, N in 16-wide tiles
    (5, 64, 96, gemm.Tiling(16, 32, 32)),       # several K steps
    (40, 96, 64, gemm.Tiling(32, 64, 32, num_warps=8, num_stages=2)),
])
def test_pallas_matches_numpy(m, k, n, tiling):
    x, kernel, scale, reference = _operands(m, k, n)
    y = gemm.int8_matmul(x, kernel, scale, "pallas", tiling)
    assert y.shape == (m, n) and y.dtype == jnp.bfloat16
    # bf16 output: within a bf16 rounding step of the largest value
    error = np.abs(np.asarray(y, np.float64) - reference).max() / np.abs(reference).max()
    assert error < 8e-3, error
    xla = gemm.int8_matmul(x, kernel, scale, "xla")
    assert np.abs(np.asarray(xla, np.float64) - reference).max() / np.abs(reference).max() < 8e-3


def test_leading_axes_and_default_tiling():
    x, kernel, scale, reference = _operands(6, 64, 32)
    y = gemm.int8_matmul(x.reshape(2, 3, 64), kernel, scale, "pallas")
    np.testing.assert_allclose(np.asarray(y, np.float64).reshape(6, 32), reference, rtol=0,
                               atol=8e-3 * np.abs(reference).max())
    assert gemm.default_tiling(128, 4096, 22016) == gemm.Tiling(128, 128, 128, 8, 3)  # 172 programs
    assert gemm.default_tiling(128, 4096, 4096).block_n == 32  # narrower tiles: 128 programs, not 32
    assert gemm.default_tiling(128, 4096, 4100) is None


def test_errors_name_the_fix():
    x, kernel, scale, _ = _operands(4, 64, 40)
    with pytest.raises(ValueError, match="multiples of 16"):
        gemm.int8_matmul(x, kernel, scale, "pallas")
    with pytest.raises(ValueError, match="does not tile"):
        gemm.int8_matmul(x, kernel[:, :32], scale[:32], "pallas", gemm.Tiling(16, 64, 64))
    with pytest.raises(ValueError, match="not one of"):
        gemm.int8_matmul(x, kernel, scale, "triton")
    with pytest.raises(ValueError, match="shapes do not match"):
        gemm.pallas_int8_matmul(x, kernel[:32, :32], scale[:32], gemm.Tiling(16, 32, 32), interpret=True)


def test_use_switches_the_dense_layers_traced_under_it():
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 32))
    dense = Dense(48)
    params = quantize_int8({"layer": dense.init(jax.random.PRNGKey(1), x)["params"]}, pattern="^layer/")["layer"]
    hlo = lambda: jax.jit(lambda p: dense.apply({"params": p}, x)).lower(params).as_text()
    assert "int8_matmul" not in hlo()  # auto on a CPU: XLA's GEMM
    with gemm.use("pallas"):
        pallas_text = hlo()
        y_pallas = dense.apply({"params": params}, x)
    assert "int8_matmul" in pallas_text or "pallas" in pallas_text
    y_xla = dense.apply({"params": params}, x)
    np.testing.assert_allclose(np.asarray(y_pallas), np.asarray(y_xla), atol=2e-5)
    with pytest.raises(ValueError, match="not one of"):
        with gemm.use("cublas"):
            pass


def test_auto_takes_pallas_only_where_the_product_is_weight_bound():
    resolve = gemm.resolve_implementation
    assert resolve("auto", 128, (4096, 22016), backend="gpu") == "pallas"  # the batch-1 LLM
    assert resolve("auto", 1024, (4096, 22016), backend="gpu") == "xla"    # batch 8: compute-bound
    assert resolve("auto", 128, (4096, 4100), backend="gpu") == "xla"      # no tiling
    assert resolve("auto", 128, (4096, 22016), backend="cpu") == "xla"
    assert resolve("pallas", 1024, (4096, 22016), backend="cpu") == "pallas"


@pytest.mark.parametrize("k,n", [(4096, 22016), (11008, 4096)])  # gate_up_proj, down_proj (K not a power of 2)
def test_lowers_to_triton_for_a_gpu(k, n):
    # cross-platform lowering runs the Pallas -> Triton IR lowering here, with no GPU: the kernel's ops
    # and block shapes are ones Triton accepts (the PTX compile itself happens in XLA on the GPU)
    lowered = gemm.lower_for_gpu(128, k, n, gemm.default_tiling(128, k, n))
    assert "triton" in lowered.as_text()


def test_split_k_matches_numpy_and_lowers():
    x, kernel, scale, reference = _operands(24, 256, 64, seed=3)
    tiling = gemm.Tiling(32, 32, 32, split_k=4)
    y = gemm.int8_matmul(x, kernel, scale, "pallas", tiling)
    assert y.shape == (24, 64) and y.dtype == jnp.bfloat16
    assert np.abs(np.asarray(y, np.float64) - reference).max() / np.abs(reference).max() < 8e-3
    with pytest.raises(ValueError, match="split_k must divide"):
        gemm.int8_matmul(x, kernel, scale, "pallas", gemm.Tiling(32, 32, 128, split_k=4))
    big = gemm.Tiling(128, 128, 64, num_warps=8, num_stages=3, split_k=4)
    assert "triton" in gemm.lower_for_gpu(128, 4096, 4096, big).as_text()


def test_best_tilings_from_benchmark_lines(tmp_path):
    lines = [dict(variant="int8 pallas", rows=128, k=4096, n=4096, us_per_gemm=9.0, tiling="auto 128x32x128x4x4x1"),
             dict(variant="int8 pallas", rows=128, k=4096, n=4096, us_per_gemm=7.5, tiling="128x128x64x8x3x2"),
             dict(variant="int8 pallas", rows=128, k=4096, n=4096, tiling="128x256x64", error="OutOfResources"),
             dict(variant="int8 xla", rows=128, k=4096, n=4096, us_per_gemm=1.0),
             dict(variant="int8 pallas", rows=1024, k=4096, n=4096, us_per_gemm=1.0, tiling="128x64x128")]
    path = tmp_path / "int8.jsonl"
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    best = gemm.best_tilings(str(path), rows=128)
    assert best == {(4096, 4096): gemm.Tiling(128, 128, 64, 8, 3, 2)}
    with pytest.raises(ValueError, match="bench.int8_matmul --rows 8"):
        gemm.best_tilings(str(path), rows=8)
    # a per-shape table under use(): the listed shape takes its tiling, others default_tiling
    x, kernel, scale, reference = _operands(8, 64, 32)
    with gemm.use("pallas", {(64, 32): gemm.Tiling(16, 16, 32, split_k=2)}):
        y = gemm.int8_matmul(x, kernel, scale)
    assert np.abs(np.asarray(y, np.float64) - reference).max() / np.abs(reference).max() < 8e-3



@pytest.mark.parametrize("k,n", [(4096, 12288), (4096, 4096), (4096, 22016), (11008, 4096)])
def test_default_tilings_compile_for_sm90_without_spills(k, n):
    # the Triton compiler (the triton package: its own LLVM and ptxas) builds the kernel for an H100 here,
    # with no GPU: the batch-1 LLM GEMMs' default tilings must keep their accumulators in registers (a
    # spill is a local-memory round trip in the inner loop), fit the H100's shared memory, use wgmma
    from bench import int8_ptx

    usage = int8_ptx.compile_tiling(128, k, n, gemm.default_tiling(128, k, n))
    assert usage["spill_stack_bytes"] == 0 and usage["local_bytes"] == 0, usage
    assert usage["shared_fits_h100"] and usage["wgmma"], usage


def test_the_spill_check_sees_a_spill():
    from bench import int8_ptx

    spilling = int8_ptx.compile_tiling(128, 4096, 4096, gemm.Tiling(128, 128, 128, num_warps=4, num_stages=4))
    assert spilling["spill_stack_bytes"] > 0, spilling
