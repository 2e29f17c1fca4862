"""bench.warp_aot: the CUDA block sizes a CPU launch stands for, the cubin pack's layout, and an sm_90 compile
of a launched Warp kernel on this GPU-less machine (NVRTC inside warp.so, no driver)."""
import io
import json
import lzma
import os
import subprocess
import sys
import tarfile


from bench.warp_aot import cuda_block_dims, pack_cubins


def test_cuda_block_dims_follow_warps_default_and_mujoco_warps_cpu_fallback():
    assert cuda_block_dims(None, (32, 64)) == {256}  # Warp launches at 256 threads when none are asked for
    assert cuda_block_dims(0, (32, 64)) == {256}
    assert cuda_block_dims(128, (32, 64)) == {128}
    # block_dim=1 is mujoco_warp's CPU branch: the CUDA branch asks for one of its BlockDim values
    assert cuda_block_dims(1, (32, 64)) == {1, 32, 64, 256}


def test_pack_holds_only_the_arch_cubins_and_their_metadata(tmp_path):
    cache = tmp_path / "warp" / "1.18.0"
    (cache / "wp_a_1").mkdir(parents=True)
    (cache / "wp_b_2").mkdir()
    for name, data in [("wp_a_1/wp_a_1.sm90.cubin", b"cubin"), ("wp_a_1/wp_a_1.meta", b"{}"),
                       ("wp_a_1/wp_a_1.o", b"cpu object"), ("wp_a_1/wp_a_1.cu", b"source"),
                       ("wp_b_2/wp_b_2.sm80.cubin", b"other arch"), ("wp_b_2/wp_b_2.meta", b"{}")]:
        (cache / name).write_bytes(data)
    out = tmp_path / "out" / "cache.tar.xz"
    report = pack_cubins(cache, 90, out)
    with tarfile.open(fileobj=io.BytesIO(lzma.decompress(out.read_bytes()))) as tar:
        names = sorted(tar.getnames())
        cubin = tar.extractfile("./1.18.0/wp_a_1/wp_a_1.sm90.cubin").read()
    # rooted at ~/.cache/warp, so `tar xJf - -C ~/.cache/warp` restores the versioned module folders
    assert names == ["./1.18.0/wp_a_1/wp_a_1.meta", "./1.18.0/wp_a_1/wp_a_1.sm90.cubin"]
    assert cubin == b"cubin"
    assert report["modules"] == 1 and report["files"] == 2 and report["xz_bytes"] == out.stat().st_size


AOT_SCRIPT = r"""
import json, pathlib, sys
import numpy as np
import warp as wp
wp.config.quiet = True
wp.init()
from bench.warp_aot import LaunchCompiler

compiler = LaunchCompiler(90, (32, 64))
compiler.install()

@wp.kernel
def double(values: wp.array(dtype=float)):
    i = wp.tid()
    values[i] = 2.0 * values[i]

values = wp.array(np.array([1.0, 2.0], np.float32), dtype=float, device="cpu")
wp.launch(double, dim=2, inputs=[values], device="cpu")  # no block_dim: CUDA runs it at 256
# positional block_dim (after max_blocks), the way launch's signature orders it
wp.launch(double, 2, [values], [], [], [], "cpu", None, False, True, False, 0, 64)
wp.launch(double, dim=2, inputs=[values], device="cpu")  # the same variant again: compiled once
cache = pathlib.Path(wp.config.kernel_cache_dir)
print(json.dumps({"values": values.numpy().tolist(), "compiled": compiler.compiled, "failed": compiler.failed,
                  "cubins": sorted(p.name.split(".")[-2] for p in cache.rglob("*.sm90.cubin"))}))
"""


def test_a_launched_kernel_is_compiled_for_sm90_without_a_gpu(tmp_path):
    env = dict(os.environ, WARP_CACHE_PATH=str(tmp_path / "warp"), CUDA_VISIBLE_DEVICES="")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = tmp_path / "aot_double.py"  # Warp reads a kernel's source from its file: not `python -c`
    script.write_text(AOT_SCRIPT)
    env["PYTHONPATH"] = os.pathsep.join([root, env.get("PYTHONPATH", "")])
    run = subprocess.run([sys.executable, str(script)], cwd=root, env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["values"] == [8.0, 16.0]  # the CPU launches ran, unchanged by the wrapper
    assert result["failed"] == []
    assert result["compiled"] == 2  # block_dim 256 and 64: two module variants, each built once
    assert result["cubins"] == ["sm90", "sm90"]
