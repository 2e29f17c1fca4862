"""Peak memory and time of porting a full-size (7.5B) OpenVLA-layout checkpoint.

Writes a random bf16 checkpoint with OpenVLA's keys and full-size shapes (DINOv2-L/14 reg4 and SigLIP
So400m in timm layout with LayerScale stored as `ls1.scale_factor`, the fused projector, Llama-2-7B with
vocabulary 32064) as ~5 GB safetensors shards plus model.safetensors.index.json, tensor by tensor (never
more than one tensor in memory). Then runs `python -m svla_jax.port --format openvla` in a subprocess and
reports wall time and peak RSS (resource's ru_maxrss of the child, and psutil sampling) as JSON.
Shards and output are deleted afterwards unless --keep.

    python -m bench.port_memory [--dir /tmp/svla_port_bench] [--keep] [--scale 1.0]

--scale < 1 shrinks the LLM depth (for a quick run); the report states the checkpoint size.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import resource
import shutil
import subprocess
import sys
import threading
import time

import ml_dtypes
import numpy as np

from svla_jax.port.tensors import iter_safetensors_write

SHARD_BYTES = 5 * 10**9


def timm_vit_shapes(prefix: str, width: int, depth: int, mlp: int, patch: int, grid: int, registers: int,
                    cls: bool, layer_scale: bool, map_head: bool) -> list[tuple[str, tuple[int, ...]]]:
    shapes = [(f"{prefix}patch_embed.proj.weight", (width, 3, patch, patch)), (f"{prefix}patch_embed.proj.bias", (width,)),
              (f"{prefix}pos_embed", (1, grid * grid, width))]
    if cls:
        shapes.append((f"{prefix}cls_token", (1, 1, width)))
    if registers:
        shapes.append((f"{prefix}reg_token", (1, registers, width)))
    for i in range(depth):
        b = f"{prefix}blocks.{i}."
        shapes += [(b + "norm1.weight", (width,)), (b + "norm1.bias", (width,)),
                   (b + "attn.qkv.weight", (3 * width, width)), (b + "attn.qkv.bias", (3 * width,)),
                   (b + "attn.proj.weight", (width, width)), (b + "attn.proj.bias", (width,)),
                   (b + "norm2.weight", (width,)), (b + "norm2.bias", (width,)),
                   (b + "mlp.fc1.weight", (mlp, width)), (b + "mlp.fc1.bias", (mlp,)),
                   (b + "mlp.fc2.weight", (width, mlp)), (b + "mlp.fc2.bias", (width,))]
        if layer_scale:
            shapes += [(b + "ls1.scale_factor", (width,)), (b + "ls2.scale_factor", (width,))]
    shapes += [(f"{prefix}norm.weight", (width,)), (f"{prefix}norm.bias", (width,))]
    if map_head:
        a = f"{prefix}attn_pool."
        shapes += [(a + "latent", (1, 1, width)), (a + "q.weight", (width, width)), (a + "q.bias", (width,)),
                   (a + "kv.weight", (2 * width, width)), (a + "kv.bias", (2 * width,)),
                   (a + "proj.weight", (width, width)), (a + "proj.bias", (width,)),
                   (a + "norm.weight", (width,)), (a + "norm.bias", (width,)),
                   (a + "mlp.fc1.weight", (mlp, width)), (a + "mlp.fc1.bias", (mlp,)),
                   (a + "mlp.fc2.weight", (width, mlp)), (a + "mlp.fc2.bias", (width,))]
    return shapes


def openvla_shapes(llm_depth: int = 32) -> list[tuple[str, tuple[int, ...]]]:
    shapes = timm_vit_shapes("vision_backbone.featurizer.", 1024, 24, 4096, 14, 16, 4, True, True, False)
    shapes += timm_vit_shapes("vision_backbone.fused_featurizer.", 1152, 27, 4304, 14, 16, 0, False, False, True)
    fused, llm, vocab, mlp = 1024 + 1152, 4096, 32064, 11008
    shapes += [("projector.fc1.weight", (4 * fused, fused)), ("projector.fc1.bias", (4 * fused,)),
               ("projector.fc2.weight", (llm, 4 * fused)), ("projector.fc2.bias", (llm,)),
               ("projector.fc3.weight", (llm, llm)), ("projector.fc3.bias", (llm,))]
    shapes.append(("language_model.model.embed_tokens.weight", (vocab, llm)))
    for i in range(llm_depth):
        b = f"language_model.model.layers.{i}."
        shapes += [(b + f"self_attn.{p}_proj.weight", (llm, llm)) for p in "qkvo"]
        shapes += [(b + "mlp.gate_proj.weight", (mlp, llm)), (b + "mlp.up_proj.weight", (mlp, llm)),
                   (b + "mlp.down_proj.weight", (llm, mlp)), (b + "input_layernorm.weight", (llm,)),
                   (b + "post_attention_layernorm.weight", (llm,))]
    shapes += [("language_model.model.norm.weight", (llm,)), ("language_model.lm_head.weight", (vocab, llm))]
    return shapes


def random_bf16(shape, rng) -> np.ndarray:
    """Random finite bf16 in (-2, 2): random bits with the top exponent bit cleared."""
    bits = rng.integers(0, 1 << 16, size=shape, dtype=np.uint16) & np.uint16(0xBFFF)
    return bits.view(ml_dtypes.bfloat16)


def write_checkpoint(directory: pathlib.Path, shapes, seed: int = 0) -> int:
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    shards, current, size = [], [], 0
    for key, shape in shapes:
        nbytes = int(np.prod(shape)) * 2
        if current and size + nbytes > SHARD_BYTES:
            shards.append(current)
            current, size = [], 0
        current.append((key, shape))
        size += nbytes
    shards.append(current)
    weight_map, total = {}, 0
    for n, shard in enumerate(shards):
        name = f"model-{n + 1:05d}-of-{len(shards):05d}.safetensors"
        iter_safetensors_write(directory / name, [(k, s, ml_dtypes.bfloat16, lambda s=s: random_bf16(s, rng))
                                                  for k, s in shard])
        for key, shape in shard:
            weight_map[key] = name
            total += int(np.prod(shape)) * 2
    (directory / "model.safetensors.index.json").write_text(json.dumps(
        {"metadata": {"total_size": total}, "weight_map": weight_map}, indent=1))
    (directory / "config.json").write_text(json.dumps({"architectures": ["OpenVLAForActionPrediction"],
                                                       "use_fused_vision_backbone": True}))
    return total


def run_port(src: pathlib.Path, out: pathlib.Path) -> dict:
    import psutil

    started = time.time()
    child = subprocess.Popen([sys.executable, "-m", "svla_jax.port", "--src", str(src), "--format", "openvla",
                              "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = {"rss": 0}

    def sample():
        proc = psutil.Process(child.pid)
        while child.poll() is None:
            try:
                peak["rss"] = max(peak["rss"], proc.memory_info().rss)
            except psutil.Error:
                break
            time.sleep(0.2)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    stdout, stderr = child.communicate()
    wall = time.time() - started
    sampler.join()
    if child.returncode:
        raise RuntimeError(f"the port failed (exit {child.returncode}):\n{stderr[-4000:]}")
    maxrss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # Linux reports KiB
    return {"wall_s": round(wall, 1), "peak_rss_bytes": maxrss, "peak_rss_sampled_bytes": peak["rss"],
            "port_summary": json.loads(stderr.strip().splitlines()[-1])}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", default="/tmp/svla_port_bench")
    parser.add_argument("--keep", action="store_true")
    parser.add_argument("--scale", type=float, default=1.0, help="fraction of the 32 LLM layers to write")
    args = parser.parse_args(argv)
    root = pathlib.Path(args.dir)
    src, out = root / "openvla_random", root / "ported"
    if root.exists():
        shutil.rmtree(root)
    try:
        started = time.time()
        size = write_checkpoint(src, openvla_shapes(max(1, round(32 * args.scale))))
        write_s = time.time() - started
        result = run_port(src, out)
        out_bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        report = {"checkpoint_bytes": size, "checkpoint_gb": round(size / 1e9, 2), "write_s": round(write_s, 1),
                  **result, "peak_rss_gb": round(result["peak_rss_bytes"] / 1e9, 2),
                  "peak_rss_over_checkpoint": round(result["peak_rss_bytes"] / size, 3),
                  "output_bytes": out_bytes}
        print(json.dumps(report, indent=1))
        return report
    finally:
        if not args.keep and root.exists():
            shutil.rmtree(root)


if __name__ == "__main__":
    main()
