"""Weight-only int8 matmul: y = (x @ int8 kernel) * scale, with the int8 -> bf16 widening inside the GEMM.

At batch 1 a forward is bound by reading its weights, so int8 weights only help if the GEMM reads the
int8 bytes themselves. With XLA's own GEMMs the int8 policy ran slower than bf16 (22.1 against 19.2 ms
at batch 1 on an H100, docs/BENCHMARKS.md), as if the weights were widened to bf16 in memory before
each product. The Pallas (Triton) kernel here loads an int8 tile, widens it in registers and
multiplies it on the tensor cores, so each weight byte is read from memory once.

    int8_matmul(x [..., K] bf16, kernel [K, N] int8, scale [N] f32) -> [..., N] in x's dtype

`implementation`: 'xla' (jnp.einsum on the widened kernel; any backend), 'pallas' (the Triton kernel;
GPU, or Pallas's interpreter elsewhere), 'auto' (pallas on a GPU where the product is weight-bound, at
most WEIGHT_BOUND_ROWS rows, and the kernel tiles the shape; else xla: with more rows the GEMM is
compute-bound, where cuBLAS is the faster kernel and int8 bytes save little).
Calls that name no implementation take DEFAULT_IMPLEMENTATION ('xla', see there). `use(...)` sets the
default for the code traced under it, as jax.default_matmul_precision does, so a whole model can be
switched without threading a flag through every Dense:

    with int8_matmul.use("auto"):
        compiled = jax.jit(forward).lower(params, batch).compile()
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import threading
from typing import Mapping

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

IMPLEMENTATIONS = ("auto", "xla", "pallas")
# Outside use(...): XLA's path. Timed on an H100 (2026-12-22, default tilings), the Pallas kernel made the
# batch-1 forward slower than bf16 (13.98 against 10.97 ms; docs/BENCHMARKS.md), so it stays opt-in:
# bench.latency --int8-matmul auto|pallas and use("auto").
DEFAULT_IMPLEMENTATION = "xla"
# 2 x rows FLOPs per int8 weight byte: at 256 rows that is the H100's bf16 ridge (989 TFLOP/s over 3.35 TB/s)
WEIGHT_BOUND_ROWS = 256
_setting = threading.local()


@dataclasses.dataclass(frozen=True)
class Tiling:
    """One Triton program computes a [block_m, block_n] tile of y, looping over K in block_k steps.
    split_k > 1: each program covers K / split_k and XLA sums the split_k float32 partial tiles after;
    more programs for a narrow N, without narrower tiles (each tile re-reads its rows of x)."""

    block_m: int
    block_n: int
    block_k: int
    num_warps: int = 4
    num_stages: int = 4
    split_k: int = 1


@contextlib.contextmanager
def use(implementation: str, tiling: Tiling | Mapping[tuple[int, int], Tiling] | None = None):
    """Trace-time default for int8_matmul calls that pass no implementation (see the module docstring).
    tiling: one Tiling for every kernel, or {(K, N): Tiling} per kernel shape (e.g. best_tilings' result;
    shapes not in it take default_tiling)."""
    _check(implementation)
    previous = current()
    _setting.value = (implementation, tiling)
    try:
        yield
    finally:
        _setting.value = previous


def current() -> tuple[str, Tiling | Mapping[tuple[int, int], Tiling] | None]:
    """(implementation, tiling) that int8 GEMMs traced now take when they name none: use()'s, else
    (DEFAULT_IMPLEMENTATION, None)."""
    return getattr(_setting, "value", (DEFAULT_IMPLEMENTATION, None))


def _check(implementation: str) -> None:
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"int8 matmul implementation {implementation!r} is not one of {IMPLEMENTATIONS}")


def _pow2_at_least(n: int) -> int:
    size = 1
    while size < n:
        size *= 2
    return size


def default_tiling(m: int, k: int, n: int) -> Tiling | None:
    """A tiling for [m, k] @ [k, n], or None where the kernel does not tile the shape (K and N must be
    multiples of 16, the smallest Triton dot). Few rows (the weight-bound case): the whole M in one tile
    and narrow N tiles, so there are enough programs to keep every SM streaming weights."""
    if k % 16 or n % 16:
        return None
    block_m = min(128, max(16, _pow2_at_least(m)))
    block_n = next((b for b in (128, 64, 32, 16) if n % b == 0 and (n // b) * -(-m // block_m) >= 128), None)
    block_n = block_n or next(b for b in (128, 64, 32, 16) if n % b == 0)
    block_k = next(b for b in (128, 64, 32, 16) if k % b == 0)
    if block_m * block_n >= 128 * 128:
        # 4 warps would hold 128 float32 accumulators per thread: ptxas then spills to local memory (255
        # registers and 168 bytes of stack per thread for 128x128x128 on sm_90, bench.int8_ptx); 8 warps
        # halve that (170 registers, no spill; 3 stages = 160 KiB of shared memory)
        return Tiling(block_m, block_n, block_k, num_warps=8, num_stages=3)
    return Tiling(block_m, block_n, block_k)


def _kernel(x_ref, w_ref, scale_ref, y_ref, *, block_k: int, k_steps: int, split: bool):
    # x_ref [block_m, K / split_k], w_ref [K / split_k, block_n] int8, scale_ref [block_n],
    # y_ref [block_m, block_n]; split: the split's float32 partial, scaled after XLA sums the splits
    def step(i, acc):
        x = x_ref[:, pl.ds(i * block_k, block_k)]
        w = w_ref[pl.ds(i * block_k, block_k), :].astype(x.dtype)  # widened in registers, not in memory
        return acc + jnp.dot(x, w, preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, k_steps, step, jnp.zeros(y_ref.shape, jnp.float32))
    if split:
        y_ref[...] = acc
    else:
        y_ref[...] = (acc * scale_ref[...].astype(jnp.float32)[None, :]).astype(y_ref.dtype)


@functools.partial(jax.jit, static_argnames=("tiling", "interpret"))
def pallas_int8_matmul(x2d: jax.Array, kernel: jax.Array, scale: jax.Array, tiling: Tiling,
                       interpret: bool = False) -> jax.Array:
    """x2d [M, K], kernel [K, N] int8, scale [N] -> [M, N]; M is padded to a multiple of block_m."""
    m, k = x2d.shape
    n = kernel.shape[1]
    if kernel.shape[0] != k or scale.shape != (n,):
        raise ValueError(f"int8 matmul shapes do not match: x {x2d.shape}, kernel {kernel.shape}, scale {scale.shape}")
    splits = tiling.split_k
    if k % (tiling.block_k * splits) or n % tiling.block_n:
        raise ValueError(f"{tiling} does not tile K={k}, N={n}: block_k x split_k must divide K, block_n N")
    padded_m = -(-m // tiling.block_m) * tiling.block_m
    x_padded = jnp.pad(x2d, ((0, padded_m - m), (0, 0))) if padded_m != m else x2d
    compiler_params = None
    if not interpret:
        from jax.experimental.pallas import triton as pl_triton

        compiler_params = pl_triton.CompilerParams(num_warps=tiling.num_warps, num_stages=tiling.num_stages)
    k_split = k // splits
    if splits == 1:
        out_shape = jax.ShapeDtypeStruct((padded_m, n), x2d.dtype)
        out_spec = pl.BlockSpec((tiling.block_m, tiling.block_n), lambda i, j, s: (i, j))
    else:
        out_shape = jax.ShapeDtypeStruct((splits, padded_m, n), jnp.float32)
        out_spec = pl.BlockSpec((pl.squeezed, tiling.block_m, tiling.block_n), lambda i, j, s: (s, i, j))
    y = pl.pallas_call(
        functools.partial(_kernel, block_k=tiling.block_k, k_steps=k_split // tiling.block_k, split=splits > 1),
        out_shape=out_shape,
        grid=(padded_m // tiling.block_m, n // tiling.block_n, splits),
        in_specs=[pl.BlockSpec((tiling.block_m, k_split), lambda i, j, s: (i, s)),
                  pl.BlockSpec((k_split, tiling.block_n), lambda i, j, s: (s, j)),
                  pl.BlockSpec((tiling.block_n,), lambda i, j, s: (j,))],
        out_specs=out_spec,
        compiler_params=compiler_params,
        interpret=interpret,
        name="int8_matmul",
    )(x_padded, kernel, scale)
    if splits > 1:  # one fusion: the sum over splits, the per-channel scale, the cast
        y = (jnp.sum(y, axis=0) * scale[None, :]).astype(x2d.dtype)
    return y[:m] if padded_m != m else y


def lower_for_gpu(rows: int, k: int, n: int, tiling: Tiling, device_kind: str = "NVIDIA H100 80GB HBM3",
                  num_cores: int = 132) -> jax.stages.Lowered:
    """pallas_int8_matmul of x [rows, k] bf16, kernel [k, n] int8, scale [n] lowered for a CUDA GPU on a
    machine without one (the Pallas -> Triton lowering runs; nothing is compiled). The Triton lowering
    reads the target's compute capability from the device, which jax >= 0.11 takes from an abstract
    mesh's device when no GPU is present (jax 0.10 assumes sm_90)."""
    sharding = jax.sharding
    device = sharding.AbstractDevice(device_kind=device_kind, num_cores=num_cores, platform="cuda")
    mesh = sharding.AbstractMesh((1,), ("gpu",), (sharding.AxisType.Explicit,), abstract_device=device)
    operands = (jax.ShapeDtypeStruct((rows, k), jnp.bfloat16), jax.ShapeDtypeStruct((k, n), jnp.int8),
                jax.ShapeDtypeStruct((n,), jnp.float32))
    with sharding.use_abstract_mesh(mesh):
        return jax.jit(lambda x, w, s: pallas_int8_matmul(x, w, s, tiling)).trace(*operands).lower(
            lowering_platforms=("cuda",))


def xla_int8_matmul(x: jax.Array, kernel: jax.Array, scale: jax.Array) -> jax.Array:
    y = jnp.einsum("...i,io->...o", x, kernel.astype(x.dtype))
    return y * scale.astype(x.dtype)


def best_tilings(records_path: str, rows: int | None = None) -> dict[tuple[int, int], Tiling]:
    """{(K, N): the fastest Tiling} from bench.int8_matmul's JSON lines (those at `rows` rows, if given)."""
    best: dict[tuple[int, int], tuple[float, Tiling]] = {}
    with open(records_path) as lines:
        for line in lines:
            record = json.loads(line)
            if record.get("variant") != "int8 pallas" or "us_per_gemm" not in record or rows not in (None, record["rows"]):
                continue
            fields = [int(part) for part in record["tiling"].removeprefix("auto ").split("x")]
            key = (record["k"], record["n"])
            if key not in best or record["us_per_gemm"] < best[key][0]:
                best[key] = (record["us_per_gemm"], Tiling(*fields))
    if not best:
        raise ValueError(f"{records_path} has no timed 'int8 pallas' lines at {rows or 'any'} rows: run "
                         f"python -m bench.int8_matmul --rows {rows or 128} --out {records_path} first")
    return {key: tiling for key, (_, tiling) in best.items()}


def resolve_implementation(implementation: str, rows: int, kernel_shape: tuple[int, int],
                           tiling: Tiling | None = None, backend: str | None = None) -> str:
    """'auto' -> 'pallas' on a GPU for a weight-bound product (<= WEIGHT_BOUND_ROWS rows) the kernel tiles,
    else 'xla'; 'xla' and 'pallas' stay as they are."""
    _check(implementation)
    if implementation != "auto":
        return implementation
    weight_bound = rows <= WEIGHT_BOUND_ROWS and (tiling or default_tiling(rows, *kernel_shape))
    return "pallas" if (backend or jax.default_backend()) == "gpu" and weight_bound else "xla"


def int8_matmul(x: jax.Array, kernel: jax.Array, scale: jax.Array, implementation: str | None = None,
                tiling: Tiling | None = None) -> jax.Array:
    """x [..., K], kernel [K, N] int8, scale [N] -> [..., N] in x's dtype (see the module docstring)."""
    default_impl, default_tiling_ = current()
    implementation = implementation or default_impl
    if isinstance(default_tiling_, Mapping):
        default_tiling_ = default_tiling_.get(tuple(kernel.shape))
    tiling = tiling or default_tiling_
    implementation = resolve_implementation(implementation, x.size // x.shape[-1], kernel.shape, tiling)
    if implementation == "xla":
        return xla_int8_matmul(x, kernel, scale)
    x2d = x.reshape(-1, x.shape[-1])
    tiling = tiling or default_tiling(x2d.shape[0], kernel.shape[0], kernel.shape[1])
    if tiling is None:
        raise ValueError(f"the Pallas int8 matmul does not tile a [{kernel.shape[0]}, {kernel.shape[1]}] kernel "
                         "(K and N must be multiples of 16): use implementation='xla' or 'auto'")
    interpret = jax.default_backend() != "gpu"  # CPU: Pallas's interpreter, for tests
    y = pallas_int8_matmul(x2d, kernel, scale, tiling, interpret=interpret)
    return y.reshape(*x.shape[:-1], kernel.shape[1])
