"""Compile MJX-warp's CUDA kernels for a GPU on a machine without one, so a fresh GPU machine loads them.

    python -m bench.warp_aot --arch 90 --out .warp_cache/warp_cache.tar.xz -- \\
        --scene-dir ~/.cache/svla_jax/sim/spatial/00 --worlds 2 --steps 2 --settle-steps 10 \\
        --solver fast --sleep on --render-block-dim 32 --ccd-iterations 35,12

Everything after `--` is `bench.sim_speed`'s command line: it runs here, on the CPU, with the settings the
GPU call will use. Every Warp kernel launch is seen on its way in; once it has run, its module is compiled
with NVRTC (inside warp.so, no driver needed) for sm_ARCH at the threads per block the launch asked for
(CPU launches run at 1; CUDA ones at the request, 256 when there is none), into Warp's kernel cache
under the module's hash, which is what a CUDA launch on the GPU looks up. Launches that ask for 1 thread
per block are mujoco_warp's CPU fallbacks (`if wp.get_device().is_cuda: ... else: block_dim = 1`): those
modules are also compiled at each of MJX-warp's BlockDim values, one of which the CUDA branch uses.

Why: on a fresh GPU machine MJX-warp compiled its kernels for 300-530 s (docs/BENCHMARKS.md) of a call's
600 s, and a Warp cache only came back from a GPU call. The .tar.xz holds each compiled module's cubin and
metadata (not the CPU objects or sources) in the layout of `~/.cache/warp`, which `bench/gpu_bundle.sh`
packs and `bench/gpu_install.sh` restores. Kernels whose source differs between the CPU and CUDA paths
(a factory that takes the CPU branch's value as a parameter) miss the cache and compile on the GPU as
before: Warp's log there marks each module load "(cached)" or "(compiled)". Measured (2026-12-24, the command
above with the sim call's settings): 87 module variants in 8.7 min on the 2-core development machine, 2.2 MB
packed; on an H100, 55 of the sim bench's 60 modules loaded from it and 5 compiled there in 6.5 s together.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import io
import json
import lzma
import os
import pathlib
import sys
import tarfile
import time


def cuda_block_dims(requested: int | None, fallback_dims: tuple[int, ...]) -> set[int]:
    """The threads per block a CUDA launch runs at for a CPU launch's request (Warp: None or <= 0 is 256)."""
    if requested is None or requested <= 0:
        return {256}
    if requested == 1:  # a CPU fallback branch: the CUDA branch asks for one of MJX-warp's BlockDim values
        return {1, 256, *fallback_dims}
    return {int(requested)}


class LaunchCompiler:
    """Wraps `warp.launch` so each launched (module, CUDA block_dim) is compiled for `arch` once."""

    def __init__(self, arch: int, fallback_dims: tuple[int, ...]):
        self.arch = arch
        self.fallback_dims = fallback_dims
        self.done: set[tuple[str, int]] = set()  # (module identifier at that block_dim, block_dim)
        self.compiled = 0
        self.cached = 0
        self.failed: list[str] = []
        self.seconds = 0.0

    def compile(self, module, block_dim: int) -> None:
        import warp
        ident = module.get_module_identifier(block_dim=block_dim)
        if (ident, block_dim) in self.done:
            return
        self.done.add((ident, block_dim))
        start = time.perf_counter()
        try:
            options = module.resolve_options(warp.config, block_dim=block_dim)
            compiled = module._compile(None, None, output_arch=self.arch, use_ptx=False, options=options)
        except Exception as e:  # a module that does not build for CUDA here still runs on the CPU
            self.failed.append(f"{ident} (block_dim {block_dim}): {type(e).__name__}: {e}"[:300])
            return
        finally:
            self.seconds += time.perf_counter() - start
        if compiled:
            self.compiled += 1
            print(f"warp_aot: {ident} block_dim={block_dim} compiled for sm_{self.arch} "
                  f"({time.perf_counter() - start:.1f} s)", file=sys.stderr, flush=True)
        else:
            self.cached += 1

    def install(self) -> None:
        import warp
        from warp._src import context

        original = context.launch
        # block_dim's place in launch's signature (after max_blocks), for a caller that passes it positionally
        block_dim_index = list(inspect.signature(original).parameters).index("block_dim") - 1

        def launch(kernel, *args, **kwargs):
            result = original(kernel, *args, **kwargs)
            requested = kwargs.get("block_dim", args[block_dim_index] if len(args) > block_dim_index else None)
            for block_dim in sorted(cuda_block_dims(requested, self.fallback_dims)):
                self.compile(kernel.module, block_dim)
            return result

        # `warp.launch` is what mujoco_warp calls; `launch_tiled` calls the module's own name
        context.launch = launch
        warp.launch = launch


def pack_cubins(cache_dir: pathlib.Path, arch: int, out: pathlib.Path) -> dict:
    """An xz tar of every module folder's sm_`arch` cubins and their .meta files, rooted like ~/.cache/warp."""
    root = cache_dir.parent  # kernel_cache_dir is ~/.cache/warp/<version>; the tar starts at ~/.cache/warp
    members = []
    for module_dir in sorted(p for p in cache_dir.iterdir() if p.is_dir()):
        cubins = sorted(module_dir.glob(f"*.sm{arch}.cubin"))
        if not cubins:
            continue
        members += cubins + sorted(module_dir.glob("*.meta"))
    out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for path in members:
            tar.add(path, arcname="./" + str(path.relative_to(root)))
    out.write_bytes(lzma.compress(buf.getvalue(), preset=6))
    return {"modules": len({p.parent for p in members}), "files": len(members),
            "tar_bytes": buf.tell(), "xz_bytes": out.stat().st_size}


def main() -> None:
    argv = sys.argv[1:]
    sim_argv = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--arch", type=int, default=90, help="CUDA compute capability x 10 (H100, H200: 90)")
    p.add_argument("--out", default=".warp_cache/warp_cache.tar.xz", help="the packed cubins (xz tar)")
    args = p.parse_args(own)
    if not sim_argv:
        p.error("give bench.sim_speed's arguments after `--` (the GPU call's settings, a few worlds and steps)")

    import warp
    warp.init()
    from warp._src.context import runtime
    if args.arch not in runtime.nvrtc_supported_archs:
        p.error(f"--arch {args.arch}: this warp-lang's NVRTC builds for {sorted(runtime.nvrtc_supported_archs)}")
    from mujoco.mjx.third_party.mujoco_warp._src import types as mjw_types
    fallback_dims = tuple(sorted({v for v in dataclasses.asdict(mjw_types.BlockDim()).values() if v > 1}))
    compiler = LaunchCompiler(args.arch, fallback_dims)
    compiler.install()

    from bench import sim_speed
    sys.argv = ["bench.sim_speed", *sim_argv]
    start = time.perf_counter()
    sim_speed.main()
    cache_dir = pathlib.Path(warp.config.kernel_cache_dir)
    packed = pack_cubins(cache_dir, args.arch, pathlib.Path(args.out))
    report = {"arch": args.arch, "warp": warp.__version__, "kernel_cache_dir": str(cache_dir),
              "module_variants_compiled": compiler.compiled, "module_variants_already_cached": compiler.cached,
              "nvrtc_seconds": round(compiler.seconds, 1), "seconds": round(time.perf_counter() - start, 1),
              "failed": compiler.failed, "packed": packed, "out": args.out}
    print(json.dumps(report, indent=1))
    if compiler.failed:
        print(f"warp_aot: {len(compiler.failed)} module variants did not build for sm_{args.arch} "
              "(they compile on the GPU as before)", file=sys.stderr)


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
