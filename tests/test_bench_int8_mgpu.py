"""bench/int8_matmul_mgpu.py without a GPU: its configs, the Mosaic GPU kernel lowered for sm_90a (the
module is built and its shared memory checked; only a GPU runs it), and the XLA code around the kernel
(padding, transposes, the sum over K splits, the scale) against a NumPy product."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bench import int8_matmul_mgpu as mgpu

LLM_SHAPES = {"qkv_proj": (4096, 12288), "o_proj": (4096, 4096), "gate_up_proj": (4096, 22016),
              "down_proj": (11008, 4096)}


def test_config_parse_and_name_round_trip():
    config = mgpu.MgpuConfig.parse("m64n128k64s4wgmsk4c2")
    assert config == mgpu.MgpuConfig(tile_m=64, tile_n=128, tile_k=64, stages=4, wg_dimension="m", split_k=4,
                                      cluster_m=2)
    assert mgpu.MgpuConfig.parse(config.name()) == config
    assert (config.cta_m, config.cta_n) == (128, 128)
    with pytest.raises(ValueError, match="bad mgpu config"):
        mgpu.MgpuConfig.parse("fast")


def test_check_shapes_names_the_problem():
    config = mgpu.MgpuConfig(tile_m=64, tile_n=128, tile_k=64, split_k=4)
    assert mgpu.check_shapes(128, 4096, 4096, config) is None
    assert "N=4000" in mgpu.check_shapes(128, 4096, 4000, config)
    assert "T=100" in mgpu.check_shapes(100, 4096, 4096, config)
    assert "K=11008" in mgpu.check_shapes(128, 11008, 4096, mgpu.MgpuConfig(tile_k=128, split_k=4))


@pytest.mark.parametrize("shape", LLM_SHAPES)
def test_default_config_gives_most_sms_a_tile(shape):
    k, n = LLM_SHAPES[shape]
    config = mgpu.default_config(128, k, n)
    assert mgpu.check_shapes(128, k, n, config) is None
    assert n // config.cta_m * config.split_k >= 99, config  # 3/4 of an H100's 132 SMs


def test_default_config_names_a_shape_it_cannot_tile():
    with pytest.raises(ValueError, match="N=4000"):
        mgpu.default_config(128, 4096, 4000)


def _lower(config, k, n, tokens=128):
    operands = (jax.ShapeDtypeStruct((tokens, k), jnp.bfloat16), jax.ShapeDtypeStruct((n, k), jnp.int8),
                jax.ShapeDtypeStruct((n,), jnp.float32))
    return jax.jit(lambda x, w, s: mgpu.mgpu_int8_matmul(x, w, s, config)).trace(*operands).lower(
        lowering_platforms=("cuda",))


@pytest.mark.parametrize("spec,shape", [("m64n128k64s4wgmsk2", "qkv_proj"), ("m64n64k128s4wgnsk2", "o_proj"),
                                        ("m64n128k64s4wgmsk2c2", "down_proj")])
def test_kernel_lowers_for_hopper(spec, shape):
    k, n = LLM_SHAPES[shape]
    text = _lower(mgpu.MgpuConfig.parse(spec), k, n).as_text()
    assert "mosaic_gpu" in text


def test_shared_memory_overflow_is_reported():
    # 4 stages of a 256 x 256 int8 tile and a 256 x 256 bf16 tile: 768 KiB, over Hopper's 227 KiB
    with pytest.raises(ValueError, match="shared memory"):
        _lower(mgpu.MgpuConfig(tile_m=128, tile_n=128, tile_k=256, stages=4, wg_dimension="m"), 4096, 4096, 256)


@pytest.mark.parametrize("split_k,tokens", [(1, 128), (4, 100)])
def test_code_around_the_kernel_matches_numpy(monkeypatch, split_k, tokens):
    """The kernel's contract (split s's partial of y^T in rows s*N..(s+1)*N) stood in for by jnp, so the
    padding, transposes, split sum and scale are checked on the CPU."""
    k, n = 256, 384

    def reference_kernel(kernel_t, x_t, config, num_sms):
        parts = jnp.split(x_t.astype(jnp.float32), config.split_k, axis=0)
        weights = jnp.split(kernel_t.astype(jnp.float32), config.split_k, axis=1)
        partials = jnp.concatenate([w @ x for w, x in zip(weights, parts)], axis=0)
        return partials.astype(jnp.float32 if config.split_k > 1 else x_t.dtype)

    monkeypatch.setattr(mgpu, "transposed_product", reference_kernel)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((tokens, k)), jnp.bfloat16)
    kernel_t = jnp.asarray(rng.integers(-127, 128, (n, k)), jnp.int8)
    scale = jnp.asarray(rng.uniform(1e-3, 1e-2, n), jnp.float32)
    config = mgpu.MgpuConfig(tile_m=64, tile_n=128, tile_k=64, split_k=split_k)
    y = mgpu.mgpu_int8_matmul.__wrapped__(x, kernel_t, scale, config)
    expected = (np.asarray(x, np.float64) @ np.asarray(kernel_t, np.float64).T) * np.asarray(scale, np.float64)
    assert y.shape == (tokens, n) and y.dtype == jnp.bfloat16
    assert np.abs(np.asarray(y, np.float64) - expected).max() / np.abs(expected).max() < 8e-3
