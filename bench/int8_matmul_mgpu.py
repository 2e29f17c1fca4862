"""Weight-only int8 GEMM for Hopper in Pallas Mosaic GPU, the int8 weights as the tensor cores' A operand.

`python -m bench.int8_matmul --mgpu-configs ...` times it at the LLM's batch-1 shapes beside bf16.

At batch 1 the LLM's GEMMs multiply ~128 activation rows by a 4096 x 4096..22016 weight. The Triton kernel
of `svla_jax/models/int8_matmul.py` reads half the bytes of bf16 and is still no faster (docs/BENCHMARKS.md).
It widens each int8 weight tile in registers, and Hopper's wgmma takes its B operand from shared memory
only, so the widened tile has to go back there first. Here the product is computed transposed,

    y^T [N, T] = W^T [N, K] (int8, widened in registers: wgmma's A operand) @ x^T [K, T] (bf16, in SMEM),

so the widened weights go from registers straight into wgmma.
- TMA copies feed a warp-specialised pipeline: one memory warpgroup, two compute warpgroups.
- A persistent grid of one CTA per SM walks the output tiles.
- `split_k` > 1 also splits K, so a narrow N (o_proj, down_proj: 4096) still gives every SM a tile.
- The sum over splits, the per-channel scale and the transpose back to [T, N] are one XLA fusion after
  the kernel.

    mgpu_int8_matmul(x [T, K] bf16, kernel_t [N, K] int8, scale [N] f32, config) -> [T, N] bf16

Measured on an H200 (2026-12-23, docs/BENCHMARKS.md): no config beats cuBLAS's bf16 GEMM, so the model
does not use it, and nothing stores weights in its [N, K] layout. At 128 rows a weight-only int8 GEMM does
256 FLOPs per byte it reads, so at the H100's 3.35 TB/s it would have to run the tensor cores at 87% of
their peak; this kernel reaches about 21% (qkv_proj, its transposes included).
Hopper (sm_90a) only. `tests/test_bench_int8_mgpu.py` lowers it on a CPU (the Mosaic GPU module is
built, shared memory checked); only a GPU runs it.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import lax


@dataclasses.dataclass(frozen=True)
class MgpuConfig:
    """One CTA computes a [cta_m, cta_n] tile of y^T.
    - Along N (the weight's rows): `tile_m` per compute warpgroup, doubled with wg_dimension 'm'.
    - Along T (tokens): `tile_n` per warpgroup, doubled with 'n'.
    - Over K in `tile_k` steps, with `stages` copies in flight.
    - `split_k` divides K among CTAs.
    - `cluster_m` = 2 pairs CTAs along N; they share each x^T tile through one multicast TMA copy."""

    tile_m: int = 128
    tile_n: int = 128
    tile_k: int = 128
    stages: int = 4
    wg_dimension: str = "m"
    split_k: int = 1
    cluster_m: int = 1
    epi_tile_m: int = 64

    @property
    def cta_m(self) -> int:
        return self.tile_m * (2 if self.wg_dimension == "m" else 1)

    @property
    def cta_n(self) -> int:
        return self.tile_n * (2 if self.wg_dimension == "n" else 1)

    def padded_tokens(self, tokens: int) -> int:
        """`tokens` rounded up to the CTA's token tile (what mgpu_int8_matmul pads x to)."""
        return -(-tokens // self.cta_n) * self.cta_n

    def name(self) -> str:
        return (f"m{self.tile_m}n{self.tile_n}k{self.tile_k}s{self.stages}wg{self.wg_dimension}"
                f"sk{self.split_k}c{self.cluster_m}")

    @classmethod
    def parse(cls, spec: str) -> "MgpuConfig":
        """'m128n64k128s4wgmsk2c1' (any subset of the fields, in that order) -> MgpuConfig."""
        import re

        fields = dict(re.findall(r"(m|n|k|s|wg|sk|c|e)([0-9]+|[mn])", spec))
        names = {"m": "tile_m", "n": "tile_n", "k": "tile_k", "s": "stages", "wg": "wg_dimension",
                 "sk": "split_k", "c": "cluster_m", "e": "epi_tile_m"}
        if not fields:
            raise ValueError(f"bad mgpu config {spec!r}: expected e.g. 'm128n64k128s4wgmsk2c1'")
        return cls(**{names[key]: (value if key == "wg" else int(value)) for key, value in fields.items()})


def check_shapes(tokens: int, k: int, n: int, config: MgpuConfig) -> str | None:
    """Why `config` cannot tile y^T [n, tokens] over k (None when it can)."""
    if n % (config.cta_m * config.cluster_m):
        return f"N={n} is not a multiple of {config.cta_m * config.cluster_m} (tile_m x warpgroups x cluster)"
    if tokens % config.cta_n:
        return f"T={tokens} is not a multiple of {config.cta_n} (tile_n x warpgroups); pad the tokens"
    if k % (config.tile_k * config.split_k):
        return f"K={k} is not a multiple of tile_k x split_k = {config.tile_k * config.split_k}"
    if config.tile_m % config.epi_tile_m:
        return f"tile_m={config.tile_m} is not a multiple of epi_tile_m={config.epi_tile_m}"
    return None


def default_config(tokens: int, k: int, n: int, num_sms: int = 132) -> MgpuConfig:
    """A config for y^T [n, tokens] over k: CTA tiles of 128 weight rows x 128 tokens, and K split
    until there is about one tile per SM (each CTA re-reads its tokens' activations from L2, so narrower
    weight tiles would read more activation bytes than weight bytes)."""
    best = None
    for split_k in (1, 2, 4, 8):
        config = MgpuConfig(tile_m=64, tile_n=128, tile_k=64, stages=4, wg_dimension="m", split_k=split_k)
        problem = check_shapes(config.padded_tokens(tokens), k, n, config)
        if problem:
            if best is None:
                raise ValueError(f"no default mgpu config tiles K={k}, N={n}: {problem}")
            break
        best = config
        if (n // config.cta_m) * split_k >= num_sms * 3 // 4:
            break
    return best


def _transforms(plgpu, minor_elems: int, dtype, what: str):
    bits = jnp.dtype(dtype).itemsize * 8
    swizzle = plgpu.find_swizzle(minor_elems * bits, what)
    return (plgpu.TilingTransform((8, swizzle * 8 // bits)), plgpu.SwizzleTransform(swizzle))


def transposed_product(kernel_t: jax.Array, x_t: jax.Array, config: MgpuConfig, num_sms: int) -> jax.Array:
    """kernel_t [N, K] int8, x_t [K, T] bf16 -> [split_k * N, T]: split s's partial of y^T in rows
    s * N .. (s + 1) * N (float32 if split_k > 1, else bf16)."""
    import jax.experimental.pallas as pl
    import jax.experimental.pallas.mosaic_gpu as plgpu

    n, k = kernel_t.shape
    tokens = x_t.shape[1]
    problem = check_shapes(tokens, k, n, config)
    if problem:
        raise ValueError(f"mgpu int8 matmul {config.name()}: {problem}")
    out_dtype = jnp.float32 if config.split_k > 1 else x_t.dtype
    tile_m, tile_n, tile_k = config.tile_m, config.tile_n, config.tile_k
    cta_m, cta_n, cluster = config.cta_m, config.cta_n, config.cluster_m
    epi_m, epi_n = config.epi_tile_m, min(64 if out_dtype == x_t.dtype else 32, tile_n)
    k_split = k // config.split_k
    m_tiles = n // (cta_m * cluster)  # cluster tiles along N
    t_tiles = tokens // cta_n
    tiles = m_tiles * t_tiles * config.split_k
    a_transforms = _transforms(plgpu, tile_k, kernel_t.dtype, "int8 weights")
    b_transforms = _transforms(plgpu, cta_n, x_t.dtype, "activations")
    out_transforms = _transforms(plgpu, epi_n, out_dtype, "output")
    wg_on_m = config.wg_dimension == "m"
    slots = min(2, (tile_m // epi_m) * (tile_n // epi_n))  # output staging buffers per warpgroup

    def body(a_gmem, b_gmem, out_gmem, out_smem):
        def pipeline(step_body, compute_context):
            return plgpu.emit_pipeline_warp_specialized(
                step_body, grid=(k_split // tile_k,), memory_registers=40, wg_axis="wg", num_compute_wgs=2,
                max_concurrent_steps=config.stages, compute_context=compute_context,
                in_specs=[
                    plgpu.BlockSpec((cta_m, tile_k), lambda kk: (0, kk), transforms=a_transforms,
                                    memory_space=plgpu.SMEM),
                    # a CTA pair along N reads the same activations: one multicast copy for both
                    plgpu.BlockSpec((tile_k, cta_n), lambda kk: (kk, 0), transforms=b_transforms,
                                    memory_space=plgpu.SMEM,
                                    collective_axes=("cluster",) if cluster > 1 else ()),
                ])

        ignore = lambda *_, **__: None  # the allocations do not depend on the bodies

        @functools.partial(pl.run_scoped, allocs=pipeline(ignore, ignore).get_allocations(a_gmem, b_gmem),
                           collective_axes="wg")
        def _scope(allocs):
            wg = lax.axis_index("wg")
            cta = lax.axis_index("cluster") if cluster > 1 else 0

            @plgpu.nd_loop((tiles,), collective_axes="cluster_grid")
            def _tile_loop(loop_info):
                (tile,) = loop_info.index
                # split-major order: CTAs working at one time read one split's activations (L2-resident)
                split = lax.div(tile, m_tiles * t_tiles)
                within = lax.rem(tile, m_tiles * t_tiles)
                m_idx = lax.div(within, t_tiles) * cluster + cta
                t_idx = lax.rem(within, t_tiles)
                m_rows = pl.ds(m_idx * cta_m, cta_m)
                t_cols = pl.ds(t_idx * cta_n, cta_n)
                k_cols = pl.ds(split * k_split, k_split)
                wg_m = pl.ds(wg * tile_m, tile_m) if wg_on_m else slice(None)
                wg_n = slice(None) if wg_on_m else pl.ds(wg * tile_n, tile_n)

                def compute_context(run_pipeline):
                    @functools.partial(pl.run_scoped, acc_ref=plgpu.ACC((tile_m, tile_n), jnp.float32))
                    def _acc(acc_ref):
                        run_pipeline(acc_ref)
                        acc = acc_ref[...].astype(out_dtype)
                        plgpu.wait_smem_to_gmem(0, wait_read_only=True)
                        out_rows = out_gmem.at[pl.ds(split * n + m_idx * cta_m, cta_m), t_cols].at[wg_m, wg_n]
                        for i in range(tile_m // epi_m):
                            for j in range(tile_n // epi_n):
                                slot = (i * (tile_n // epi_n) + j) % slots
                                plgpu.wait_smem_to_gmem(1, wait_read_only=True)
                                out_smem[wg, slot] = acc[i * epi_m:(i + 1) * epi_m, j * epi_n:(j + 1) * epi_n]
                                plgpu.commit_smem()
                                plgpu.copy_smem_to_gmem(
                                    out_smem.at[wg, slot],
                                    out_rows.at[pl.ds(i * epi_m, epi_m), pl.ds(j * epi_n, epi_n)])

                def step(_, a_smem, b_smem, acc_ref):
                    weights = a_smem[wg_m].astype(x_t.dtype)  # int8 -> bf16 in registers: wgmma's A operand
                    plgpu.wgmma(acc_ref, weights, b_smem.at[:, wg_n])
                    plgpu.wgmma_wait(0)
                    return acc_ref

                pipeline(step, compute_context)(a_gmem.at[m_rows, k_cols], b_gmem.at[k_cols, t_cols],
                                                allocations=allocs)

        plgpu.wait_smem_to_gmem(0, wait_read_only=True)

    kernel = plgpu.kernel(
        body,
        out_type=jax.ShapeDtypeStruct((config.split_k * n, tokens), out_dtype),
        grid=(max(1, min(num_sms // cluster, tiles // cluster)),), grid_names=("cluster_grid",),
        cluster=(cluster,), cluster_names=("cluster",),
        num_threads=3, thread_name="wg",
        compiler_params=plgpu.CompilerParams(lowering_semantics=plgpu.LoweringSemantics.Warpgroup),
        scratch_types=dict(out_smem=plgpu.SMEM((2, slots, epi_m, epi_n), out_dtype, transforms=out_transforms)),
    )
    return kernel(kernel_t, x_t)


@functools.partial(jax.jit, static_argnames=("config", "num_sms"))
def mgpu_int8_matmul(x2d: jax.Array, kernel_t: jax.Array, scale: jax.Array, config: MgpuConfig,
                     num_sms: int = 132) -> jax.Array:
    """x2d [T, K] bf16, kernel_t [N, K] int8, scale [N] -> [T, N] in x2d's dtype; T is padded to the
    config's token tile."""
    tokens, k = x2d.shape
    n = kernel_t.shape[0]
    if kernel_t.shape[1] != k or scale.shape != (n,):
        raise ValueError(f"mgpu int8 matmul shapes do not match: x {x2d.shape}, kernel_t {kernel_t.shape} "
                         f"(expected [N, {k}]), scale {scale.shape}")
    padded = config.padded_tokens(tokens)
    x_t = jnp.pad(x2d, ((0, padded - tokens), (0, 0))).T if padded != tokens else x2d.T
    partials = transposed_product(kernel_t, x_t, config, num_sms)
    # one fusion: the sum over splits, the per-channel scale, the transpose back, the cast
    y_t = jnp.sum(partials.reshape(config.split_k, n, padded).astype(jnp.float32), axis=0)
    y = (y_t.T * scale[None, :]).astype(x2d.dtype)
    return y[:tokens]
