"""Weight-only int8 GEMMs at the LLM's batch-1 shapes: bf16 (XLA), int8 widened by XLA, int8 in the
Pallas kernel (svla_jax/models/int8_matmul.py) over a few tilings, and with --mgpu-configs the Mosaic GPU
kernel (bench/int8_matmul_mgpu.py, Hopper). One JSON line per (shape, variant):

    python -m bench.int8_matmul [--rows 128] [--out int8_matmul.jsonl]

Each variant runs the shape's GEMM `--repeat` times in one jitted program (a chain, so XLA cannot drop
any), median of `--runs` calls; the line gives microseconds per GEMM and the weight bytes it read per
microsecond (GB/s at the memory floor: the kernel's bytes once). Also checks each int8 variant against
the int8 weights' exact product in float32 (max error relative to the largest magnitude).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Llama-2-7B's fused inference layout (deploy.to_inference: qkv_proj, gate_up_proj) and its o / down projections
LLM_SHAPES = {"qkv_proj": (4096, 12288), "o_proj": (4096, 4096), "gate_up_proj": (4096, 22016),
              "down_proj": (11008, 4096)}
# block_m x block_n x block_k[xwarps[xstages[xsplit_k]]]; 'auto' = default_tiling. None of these spills
# registers on sm_90 (python -m bench.int8_ptx, which compiles them here without a GPU)
DEFAULT_TILINGS = "auto,128x64x128,128x64x128x8x3,128x128x128x8x3,128x128x64x8x3x2"


def parse_tiling(spec: str, rows: int, k: int, n: int):
    """A Tiling from its spec ('auto': default_tiling for the shape; None where it does not tile it)."""
    from svla_jax.models.int8_matmul import Tiling, default_tiling

    tiling = default_tiling(rows, k, n) if spec == "auto" else Tiling(*(int(part) for part in spec.split("x")))
    if tiling is None or k % (tiling.block_k * tiling.split_k) or n % tiling.block_n:
        return None
    return tiling


def tiling_name(tiling) -> str:
    return (f"{tiling.block_m}x{tiling.block_n}x{tiling.block_k}x{tiling.num_warps}x{tiling.num_stages}"
            f"x{tiling.split_k}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", type=int, default=128, help="activation rows (batch-1 LLM sequence, padded)")
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--repeat", type=int, default=8, help="GEMMs per timed call")
    parser.add_argument("--shapes", default=",".join(LLM_SHAPES))
    parser.add_argument("--tilings", default=DEFAULT_TILINGS,
                        help="Pallas tilings block_m x block_n x block_k[xwarps[xstages[xsplit_k]]]; 'auto' = "
                        "default_tiling")
    parser.add_argument("--mgpu-configs", default="",
                        help="comma-separated int8_matmul_mgpu configs (e.g. m128n128k64s4wgm,m64n64k128s4wgnsk2): "
                        "the Mosaic GPU kernel (Hopper), weights stored [N, K]; 'default' = default_config")
    parser.add_argument("--no-pallas", action="store_true", help="skip the Triton (Pallas) int8 tilings")
    parser.add_argument("--out")
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, ROOT)
    from svla_jax.models.int8_matmul import int8_matmul

    out = open(args.out, "a") if args.out else None

    def emit(record):
        line = json.dumps(dict(record, device=str(jax.devices()[0].device_kind), jax=jax.__version__,
                               xla_flags=os.environ.get("XLA_FLAGS", "")))
        print(line, flush=True)
        if out:
            out.write(line + "\n")
            out.flush()

    def timed(fn, *operands):
        compiled = jax.jit(fn).lower(*operands).compile()
        jax.block_until_ready(compiled(*operands))
        times = []
        for _ in range(args.runs):
            start = time.perf_counter()
            jax.block_until_ready(compiled(*operands))
            times.append(time.perf_counter() - start)
        return float(np.median(times)) / args.repeat * 1e6

    def chain(matmul):
        # y_{i+1} = x + 1e-3 * y_i[:, :K] keeps each GEMM's input dependent on the last (K <= N here, or tiled)
        def run(x, *weights):
            y = matmul(x, *weights)
            for _ in range(args.repeat - 1):
                k = x.shape[1]
                feed = jnp.tile(y, (1, -(-k // y.shape[1])))[:, :k]
                y = matmul(x + (1e-3 * feed).astype(x.dtype), *weights)
            return y
        return run

    key = jax.random.PRNGKey(0)
    for name in args.shapes.split(","):
        k, n = LLM_SHAPES[name]
        kx, kw, ks = jax.random.split(jax.random.fold_in(key, n), 3)
        x = jax.random.normal(kx, (args.rows, k), jnp.bfloat16)
        w8 = jax.random.randint(kw, (k, n), -127, 128, jnp.int8)
        scale = jax.random.uniform(ks, (n,), jnp.float32, 1e-3, 1e-2)
        w16 = (w8.astype(jnp.float32) * scale).astype(jnp.bfloat16)
        reference = np.asarray(jnp.dot(x.astype(jnp.float32), w8.astype(jnp.float32)) * scale)
        base = dict(shape=name, rows=args.rows, k=k, n=n)

        def record(variant, us, weight_bytes, result=None, **extra):
            error = None
            if result is not None:  # only the first GEMM of the chain sees x itself: recompute it
                error = float(np.max(np.abs(np.asarray(result, np.float32) - reference)) / np.max(np.abs(reference)))
            emit(dict(base, variant=variant, us_per_gemm=round(us, 2), weight_gb_per_s=round(weight_bytes / us / 1e3, 1),
                      rel_error=error, **extra))

        us = timed(chain(lambda a, b: jnp.dot(a, b)), x, w16)
        record("bf16 xla", us, w16.size * 2)
        one = lambda impl, tiling=None: jax.jit(lambda a, b, c: int8_matmul(a, b, c, impl, tiling))(x, w8, scale)
        us = timed(chain(lambda a, b, c: int8_matmul(a, b, c, "xla")), x, w8, scale)
        record("int8 xla", us, w8.size, one("xla"))
        if args.mgpu_configs and jax.default_backend() != "gpu":
            emit(dict(base, variant="int8 mgpu", error=f"the Mosaic GPU kernel needs a Hopper GPU; this backend is "
                                                       f"{jax.default_backend()}"))
        elif args.mgpu_configs:
            from bench.int8_matmul_mgpu import MgpuConfig, check_shapes, default_config, mgpu_int8_matmul

            w8_t = jnp.asarray(w8.T)  # the kernel's [N, K] layout, made once, outside the timed calls
            num_sms = jax.devices()[0].core_count
            for spec in args.mgpu_configs.split(","):
                config = default_config(args.rows, k, n) if spec == "default" else MgpuConfig.parse(spec)
                problem = check_shapes(config.padded_tokens(args.rows), k, n, config)
                if problem:
                    emit(dict(base, variant="int8 mgpu", config=config.name(), error=problem))
                    continue
                fn = lambda a, b, c, cfg=config: mgpu_int8_matmul(a, b, c, cfg, num_sms)
                try:
                    us = timed(chain(fn), x, w8_t, scale)
                    record("int8 mgpu", us, w8.size, jax.jit(fn)(x, w8_t, scale),
                           config=config.name() if spec != "default" else f"default {config.name()}")
                except Exception as error:  # a config Mosaic rejects (shared memory, layouts): report it, go on
                    emit(dict(base, variant="int8 mgpu", config=config.name(),
                              error=f"{type(error).__name__}: {str(error)[:300]}"))
        for spec in ([] if args.no_pallas else args.tilings.split(",")):
            tiling = parse_tiling(spec, args.rows, k, n)
            if tiling is None:
                continue
            try:
                us = timed(chain(lambda a, b, c, t=tiling: int8_matmul(a, b, c, "pallas", t)), x, w8, scale)
                record("int8 pallas", us, w8.size, one("pallas", tiling),
                       tiling=spec if spec != "auto" else f"auto {tiling_name(tiling)}")
            except Exception as error:  # a tiling Triton rejects (shared memory, registers): report it, go on
                emit(dict(base, variant="int8 pallas", tiling=spec, error=f"{type(error).__name__}: {str(error)[:300]}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
