"""Compile the Pallas int8 GEMM to Hopper machine code here, with no GPU: registers, spills, shared memory.

    pip install triton==3.9.0      # the compiler (its own LLVM and ptxas); installs and runs on a CPU-only machine
    python -m bench.int8_ptx --rows 128 --out int8_ptx.jsonl
    python -m bench.int8_ptx --tilings auto,128x64x128x8x3 --shapes 4096x22016

For each LLM GEMM shape at batch 1 (`rows` token rows) and each tiling (bench.int8_matmul's format:
block_m x block_n x block_k[xwarps[xstages[xsplit_k]]], 'auto' = default_tiling): svla_jax/models/
int8_matmul.py's kernel is lowered for a CUDA target by JAX (`lower_for_gpu`: cross-platform lowering, an
abstract H100 standing in for the GPU), its Triton IR is compiled by the `triton` package for sm_90a, and the cubin's
resource use is read with cuobjdump. One JSON line per (shape, tiling): registers per thread, spill stack
bytes per thread (0 wanted: a spill is a round trip to local memory in the inner loop), shared memory per
program against the H100's 227 KiB, whether the product uses Hopper's wgmma, and the error where a step
fails. This is the compiler's view, not a timing (bench.int8_matmul times the kernels on a GPU); XLA
compiles the same IR with its own copy of Triton, so the figures are close to, not identical with, the
GPU run's.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import re
import subprocess
import sys
import tempfile

from bench.int8_matmul import DEFAULT_TILINGS, LLM_SHAPES, parse_tiling, tiling_name

# besides the GPU sweep's tilings: two that spill (128 accumulators per thread on 4 warps; a 128x256 tile)
# and a narrow one
EXTRA_TILINGS = "128x128x128x4x4,128x256x64x8x3,128x32x128x4x4"
H100_SHARED_BYTES = 232_448  # the most shared memory one block may use on sm_90 (227 KiB)


def triton_ir(rows: int, k: int, n: int, tiling) -> str:
    """The kernel's Triton IR (MLIR text) as JAX lowers it for an H100 (int8_matmul.lower_for_gpu)."""
    from jax._src.pallas.triton import lowering as triton_lowering

    from svla_jax.models import int8_matmul as gemm

    modules = []
    lower_module = triton_lowering.lower_jaxpr_to_triton_module

    def capture(*args, **kwargs):
        result = lower_module(*args, **kwargs)
        modules.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    triton_lowering.lower_jaxpr_to_triton_module = capture
    try:
        gemm.lower_for_gpu(rows, k, n, tiling)
    finally:
        triton_lowering.lower_jaxpr_to_triton_module = lower_module
    if len(modules) != 1:
        raise RuntimeError(f"expected one Triton module from the lowering, got {len(modules)}")
    return modules[0]


def resource_usage(cubin: bytes) -> dict:
    """Registers, spill stack and static shared memory of the cubin's kernel, from cuobjdump."""
    import triton

    tool = pathlib.Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "cuobjdump"
    with tempfile.NamedTemporaryFile(suffix=".cubin") as handle:
        handle.write(cubin)
        handle.flush()
        text = subprocess.run([str(tool), "--dump-resource-usage", handle.name], capture_output=True, text=True,
                              check=True).stdout
    fields = dict(re.findall(r"(REG|STACK|SHARED|LOCAL):(\d+)", text))
    if "REG" not in fields:
        raise RuntimeError(f"no resource usage in cuobjdump's output: {text[-300:]}")
    return {"registers": int(fields["REG"]), "spill_stack_bytes": int(fields["STACK"]),
            "local_bytes": int(fields.get("LOCAL", 0))}


def compile_tiling(rows: int, k: int, n: int, tiling, arch: int = 90) -> dict:
    """Lower, compile for sm_{arch}a, and read back the resources (see the module docstring)."""
    import triton
    from triton.backends.compiler import GPUTarget

    with tempfile.TemporaryDirectory() as folder:
        path = pathlib.Path(folder) / "int8_matmul.ttir"
        path.write_text(triton_ir(rows, k, n, tiling))
        kernel = triton.compile(str(path), target=GPUTarget("cuda", arch, 32),
                                options={"num_warps": tiling.num_warps, "num_stages": tiling.num_stages})
    ptx = kernel.asm["ptx"]
    shared = int(kernel.metadata.shared)
    return dict(resource_usage(kernel.asm["cubin"]), shared_bytes=shared, shared_fits_h100=shared <= H100_SHARED_BYTES,
                wgmma="wgmma.mma_async" in ptx, triton=triton.__version__)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=128, help="token rows of x (batch 1: 128 = 125 padded)")
    parser.add_argument("--shapes", default=",".join(f"{k}x{n}" for k, n in LLM_SHAPES.values()),
                        help="comma list of KxN kernel shapes")
    parser.add_argument("--tilings", default=f"{DEFAULT_TILINGS},{EXTRA_TILINGS}",
                        help="comma list of tilings (bench.int8_matmul's format) or 'auto'")
    parser.add_argument("--arch", type=int, default=90, help="CUDA compute capability (90: H100 / H200)")
    parser.add_argument("--out", default=None, help="append the JSON lines here too")
    args = parser.parse_args(argv)
    try:
        import triton  # noqa: F401
    except ImportError:
        print("bench.int8_ptx needs the Triton compiler: pip install triton==3.9.0", file=sys.stderr)
        return 2
    names = {shape: name for name, shape in LLM_SHAPES.items()}
    failures = 0
    for shape in args.shapes.split(","):
        k, n = (int(part) for part in shape.split("x"))
        for spec in args.tilings.split(","):
            line = dict(rows=args.rows, k=k, n=n, gemm=names.get((k, n), f"{k}x{n}"), spec=spec, arch=args.arch)
            tiling = parse_tiling(spec, args.rows, k, n)
            if tiling is None:
                line["error"] = "the tiling does not divide the shape"
            else:
                line["tiling"] = tiling_name(tiling)
                try:
                    line.update(compile_tiling(args.rows, k, n, tiling, args.arch))
                except Exception as error:  # a tiling Triton rejects: report it, go on
                    line["error"] = f"{type(error).__name__}: {str(error)[:300]}"
                    failures += 1
            text = json.dumps(line)
            print(text, flush=True)
            if args.out:
                with open(args.out, "a") as out:
                    out.write(text + "\n")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
