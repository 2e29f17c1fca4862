"""What XLA's GPU compiler makes of the full-size batch-1 forward, counted on a machine without a GPU.

    # once: the CUDA plugin of this jaxlib, beside the project's environment (~4.4 GB; no GPU needed)
    pip install --target /tmp/cudasite "jax-cuda13-plugin[with-cuda]==$(python -c 'import jaxlib; print(jaxlib.__version__)')"
    rm -rf /tmp/cudasite/{jax,jaxlib,numpy,scipy,ml_dtypes,opt_einsum}{,-*,.libs} /tmp/cudasite/bin
    JAX_PLATFORMS=cpu PYTHONPATH=/tmp/cudasite XLA_FLAGS=--xla_gpu_enable_triton_gemm=false \\
        python -m bench.gpu_kernels [--configs semanticvla] [--batch 1] [--pack-vectors yes|no|both] --out k.jsonl
        python -m bench.gpu_kernels --program train-step [--lora-backward autodiff] [--lora-separate-gemms on]
        # (the last: bench.train_step's step)

JAX compiles for an abstract H100 (`jax.experimental.topologies`, a GPU target description in place
of a device: deviceless ahead-of-time compilation) the call that bench.latency times in its fastest
setting: LoRA merged, the LLM's projections fused, the instruction encoded beforehand, the vectors
packed or not. Without a device XLA does no autotuning, so GEMM algorithms are its defaults, but the
program's structure is the one a GPU run gets: which ops fuse, which GEMMs go to cuBLAS with which
epilogue, how many kernels the CUDA graph holds. One JSON line per setting: the launches of the
optimised HLO's entry computation by kind (`fusion:kLoop`, `fusion:kInput`, `fusion:kCustom` for
Triton fusions, `cc:<custom-call target>` for cuBLAS and cuDNN) and by source op, and their total;
and the bytes the launches read and write (`launch_bytes`): `fusion_gb` for XLA's own kernels, which
memory bandwidth bounds, by source, and `library_gb` for the cuBLAS and cuDNN calls.

A thunk is not always one CUDA kernel: a cuBLAS split-K GEMM adds a reduction kernel and each cuDNN
attention a memset. On the 2026-12-16 H200 profile of the 11.35 ms call (1,423 kernels), this count
gives 1,309 launches; with those 44 reductions and 83 memsets, 1,436.
"""
from __future__ import annotations

import argparse
import collections
import math
import os
import re
import sys
import time

from bench.json_lines import emit

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# XLA's GpuTargetConfig of an H100 SXM (what the PJRT plugin reports for one; the cuDNN and CUDA runtime
# versions only gate which fusions XLA may emit)
H100_TARGET = """
gpu_device_info {
  threads_per_block_limit: 1024 threads_per_warp: 32 shared_memory_per_block: 49152
  shared_memory_per_core: 233472 threads_per_core_limit: 2048 core_count: 132 fpus_per_core: 128
  block_dim_limit_x: 2147483647 block_dim_limit_y: 65535 block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000 l2_cache_size: 52428800 clock_rate_ghz: 1.98
  device_memory_size: 84929347584 shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 } registers_per_core_limit: 65536 registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 8 }
runtime_version { major: 13 minor: 0 patch: 0 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""

# entry-computation ops that launch nothing: they name, group or reinterpret buffers
_NO_LAUNCH = {"parameter", "tuple", "get-tuple-element", "bitcast", "constant", "after-all", "opt-barrier"}
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%(\S+) = .+? ([a-z][\w-]*)\(")


def _source_name(line: str) -> str:
    """An HLO instruction's op: the last two parts of its JAX name stack, layer numbers folded ("mlp/mul",
    "attn/slice"), or "?" without metadata."""
    source = re.search(r'op_name="([^"]*)"', line)
    return "/".join(re.sub(r"_\d+\b", "_N", source.group(1)).split("/")[-2:]) if source else "?"


def _result_and_operands(line: str, op: str) -> tuple[str, list[str]]:
    """An HLO instruction line whose op is `op` -> (its result type, its operands' names)."""
    result, call = line.split(" = ", 1)[1].split(f" {op}(", 1)
    return result, re.findall(r"%([\w.\-]+)", call.split(")", 1)[0])


def count_launches(hlo_text: str) -> dict:
    """Optimised HLO text -> {"total", "by_kind": {kind: n}, "by_source": {(kind, source): n}} over the
    entry computation's instructions (a while loop, which this policy has none of, counts once)."""
    start = hlo_text.index("\nENTRY ")
    entry = hlo_text[start:hlo_text.index("\n}\n", start)]
    by_kind, by_source = collections.Counter(), collections.Counter()
    for line in entry.splitlines()[1:]:
        match = _INSTRUCTION.match(line)
        if not match or match.group(2) in _NO_LAUNCH:
            continue
        op = match.group(2)
        if op == "fusion":
            kind = "fusion:" + re.search(r"kind=(\w+)", line).group(1)
        elif op == "custom-call":
            kind = "cc:" + re.search(r'custom_call_target="([^"]*)"', line).group(1)
        else:
            kind = op
        by_kind[kind] += 1
        by_source[(kind, _source_name(line))] += 1
    return {"total": sum(by_kind.values()), "by_kind": dict(by_kind.most_common()),
            "by_source": {f"{kind} {source}": n for (kind, source), n in by_source.most_common()}}


_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
                "s64": 8, "u64": 8, "f64": 8}
_ARRAY = re.compile(r"\b(" + "|".join(_DTYPE_BYTES) + r")\[([\d,]*)\]")
_WORKSPACE = re.compile(r", s8\[\d+\]\{0\}")  # a cuBLAS / cuDNN call's scratch buffer in its result tuple


def _array_bytes(type_text: str) -> int:
    """Bytes of every array in an HLO type ("bf16[8,32]{1,0}", or a tuple of them)."""
    total = 0
    for dtype, dims in _ARRAY.findall(type_text):
        total += _DTYPE_BYTES[dtype] * math.prod(int(d) for d in dims.split(",") if d)
    return total


def _computations(hlo_text: str) -> dict[str, list[str]]:
    """{computation name: its instruction lines} of an HLO module's text."""
    bodies, name = {}, None
    for line in hlo_text.splitlines():
        header = re.match(r"^(?:ENTRY )?%(\S+) \(", line)
        if header and line.rstrip().endswith("{"):
            name, bodies[header.group(1)] = header.group(1), []
        elif line.startswith("}"):
            name = None
        elif name:
            bodies[name].append(line)
    return bodies


def _parameter_reads(body: list[str]) -> dict[int, int]:
    """{parameter number: bytes read} of a fused computation's parameters that it uses only through slices:
    what the slices take, not the whole array (pack_vectors' flat arrays, a merged GEMM's output)."""
    types, parameters, users = {}, {}, collections.defaultdict(list)
    for line in body:
        match = _INSTRUCTION.match(line)
        if not match:
            continue
        name, op = match.groups()
        types[name], operands = _result_and_operands(line, op)
        if op == "parameter":
            parameters[name] = int(line.split(f" {op}(", 1)[1].split(")", 1)[0])
        for operand in operands:
            users[operand].append((op, name))
    reads = {}
    for name, number in parameters.items():
        uses = users.get(name, [])
        if uses and all(op in ("slice", "dynamic-slice") for op, _ in uses):
            reads[number] = min(_array_bytes(types[name]), sum(_array_bytes(types[user]) for _, user in uses))
    return reads


def launch_bytes(hlo_text: str) -> dict:
    """Optimised HLO text -> the bytes each launch of the entry computation reads and writes (operands plus
    results; a fusion operand used only through slices counts the slices): {"fusion": XLA's own kernels,
    the memory-bound part; "library": cuBLAS and cuDNN calls; "fusion_by_source": {source: bytes}}, by
    count_launches' source names. An upper bound for a fusion that reads an operand only in part otherwise
    (a broadcast's source, a gather)."""
    bodies = _computations(hlo_text)
    entry = re.search(r"^ENTRY %(\S+) ", hlo_text, re.M).group(1)
    types, reads_of = {}, {}
    fusion, library, by_source = 0, 0, collections.Counter()
    for line in bodies[entry]:
        match = _INSTRUCTION.match(line)
        if not match:
            continue
        name, op = match.groups()
        result_type, operands = _result_and_operands(line, op)
        types[name] = result_type
        if op in _NO_LAUNCH:
            continue
        sizes = [_array_bytes(types.get(operand, "")) for operand in operands]
        called = re.search(r"calls=%([\w.\-]+)", line)
        if op == "fusion" and called and called.group(1) in bodies:
            if called.group(1) not in reads_of:
                reads_of[called.group(1)] = _parameter_reads(bodies[called.group(1)])
            sizes = [min(size, reads_of[called.group(1)].get(i, size)) for i, size in enumerate(sizes)]
        moved = sum(sizes) + _array_bytes(_WORKSPACE.sub("", result_type))
        if op == "custom-call":
            library += moved
        else:
            fusion += moved
            by_source[_source_name(line)] += moved
    return {"fusion": fusion, "library": library, "fusion_by_source": dict(by_source.most_common())}


def _in_gb(moved: dict) -> dict:
    """launch_bytes' counts as the JSON record's GB fields."""
    gb = lambda n: round(n / 1e9, 3)
    return {"fusion_gb": gb(moved["fusion"]), "library_gb": gb(moved["library"]),
            "fusion_by_source_gb": {k: gb(v) for k, v in moved["fusion_by_source"].items()}}


def abstract_h100():
    """A NamedSharding on one abstract H100: arguments placed on it make jit compile for that GPU."""
    import jax
    from jax.experimental import topologies

    try:
        topology = topologies.get_topology_desc(platform="cuda", target_config=H100_TARGET, topology="1x1x1")
    except (NotImplementedError, RuntimeError) as error:
        raise SystemExit(f"bench.gpu_kernels: no CUDA compiler in this environment ({error}). Install jaxlib's "
                         f"CUDA plugin beside it and run with JAX_PLATFORMS=cpu (see this module's docstring).")
    mesh = topologies.make_mesh(topology, (1,), ("gpu",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def _compiled_record(lowered, **fields) -> dict:
    """Compile a program lowered for the abstract H100; its JSON record: `fields`, the compile time, the
    flags and jax version it was compiled under, count_launches' counts and launch_bytes' bytes."""
    import jax

    start = time.time()
    hlo_text = lowered.compile().as_text()
    return dict(bench="gpu_kernels", **fields, target="NVIDIA H100 80GB HBM3 (abstract, no autotuning)",
                compile_s=round(time.time() - start, 1), xla_flags=os.environ.get("XLA_FLAGS", ""),
                jax=jax.__version__, **count_launches(hlo_text), **_in_gb(launch_bytes(hlo_text)))


def forward_launches(name: str, batch_size: int, packed: bool, prompt_len: int = 24) -> dict:
    """Compile the policy's per-step call (bench.latency's fastest setting) for an abstract H100, count."""
    import jax

    sys.path.insert(0, ROOT)
    from bench.latency import _config_path, bf16_param_shapes
    from svla_jax.config_loader import load_config
    from svla_jax.models import SemanticVLA, SemanticVLAConfig, example_batch
    from svla_jax.models.deploy import inference_config, inference_layout, pack_vectors

    config = load_config(_config_path(name),
                         ["model.dtype=bfloat16", f"prompt_len={prompt_len}", "model.attention_impl=cudnn"])
    model_config = SemanticVLAConfig.from_dict(config.model)
    batch = example_batch(model_config, batch_size, prompt_len, config.text_len)
    trained = bf16_param_shapes(SemanticVLA(model_config), model_config, prompt_len, config.text_len)
    params = jax.eval_shape(lambda p: inference_layout(model_config, p)[1], trained)
    model = SemanticVLA(inference_config(model_config))
    unpack = lambda p: p
    if packed:  # (pack_vectors' unpack is static: its slot table comes out of the shape-only trace)
        slot_table = {}

        def pack(p):
            packed_params, slot_table["unpack"] = pack_vectors(p)
            return packed_params

        params = jax.eval_shape(pack, params)
        unpack = slot_table["unpack"]
    batch["instruction"] = jax.eval_shape(
        lambda p, b: model.apply({"params": unpack(p)}, b, method=SemanticVLA.encode_instruction), params, batch)
    gpu = abstract_h100()
    on_gpu = lambda tree: jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=gpu), tree)
    forward = jax.jit(lambda p, b: model.apply({"params": unpack(p)}, b, instruction=b["instruction"]))
    return _compiled_record(forward.lower(on_gpu(params), on_gpu(batch)), config=name, batch=batch_size,
                            vectors_packed=packed, weight_arrays=len(jax.tree.leaves(params)),
                            projections="fused", instruction_cached=True, lora="merged")


def train_step_launches(batch_size: int = 16, lora_backward: str | None = None,
                        lora_separate_gemms: bool | None = None) -> dict:
    """The same count for bench.train_step's full-size JAX step (jax_cudnn: LoRA r=64, cuDNN attention, one
    device), compiled for the abstract H100."""
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, ROOT)
    from bench import train_step as bench_train
    from svla_jax import optim, sharding
    from svla_jax.models.policy import SemanticVLA, example_batch, init_params
    from svla_jax.trainable import trainable_mask
    from train.state import create_state
    from train.step import batch_sharding, jit_train_step, make_train_step

    gpu = abstract_h100()
    cfg = bench_train.model_config(False, False, "cudnn", None, lora_backward, lora_separate_gemms)
    opt = optim.make_optimizer(bench_train.train_config())
    schedule = optim.learning_rate_schedule(bench_train.train_config())
    mesh = sharding.make_mesh({"data": 1, "fsdp": 1}, list(gpu.mesh.devices.flat))
    model = SemanticVLA(cfg)
    params = jax.eval_shape(lambda key: init_params(model, key), jax.random.PRNGKey(0))
    mask = trainable_mask(params, cfg)
    state = jax.eval_shape(lambda p: create_state(p, mask, opt, frozen_dtype=jnp.bfloat16), params)
    step = jit_train_step(make_train_step(model, opt, schedule), mesh, sharding.tree_shardings(state, mesh))
    placed = lambda s, where: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=where)
    batch = jax.eval_shape(lambda: example_batch(cfg, batch_size, bench_train.PROMPT_LEN, bench_train.TEXT_LEN))
    batch = jax.tree.map(lambda s: placed(s, batch_sharding(mesh)), batch)
    key = placed(jax.ShapeDtypeStruct((2,), jnp.uint32), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    return _compiled_record(step.lower(state, batch, key), program="train_step jax_cudnn", batch=batch_size,
                            lora_rank=cfg.lora.rank, lora_backward=cfg.lora.backward,
                            lora_separate_gemms=cfg.lora.separate_gemms)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--program", default="forward", choices=["forward", "train-step"],
                        help="forward: the policy's per-step call (--configs, --batch, --pack-vectors); train-step: "
                        "bench.train_step's full-size JAX step at batch 16 (~4 min to compile on 2 cores)")
    parser.add_argument("--configs", default="semanticvla")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--pack-vectors", default="yes", choices=["no", "yes", "both"])
    parser.add_argument("--lora-backward", choices=["explicit", "autodiff"],
                        help="train-step: model.lora.backward (bench.train_step's flag of that name)")
    parser.add_argument("--lora-separate-gemms", choices=["on", "off"],
                        help="train-step: model.lora.separate_gemms (bench.train_step's flag of that name)")
    parser.add_argument("--top", type=int, default=40, help="how many by-source rows each JSON line keeps")
    parser.add_argument("--out", default=None, help="append the JSON lines here too")
    args = parser.parse_args(argv)
    packings = {"no": (False,), "yes": (True,), "both": (False, True)}[args.pack_vectors]
    if args.program == "train-step":
        from bench import train_step as bench_train

        records = [train_step_launches(lora_backward=args.lora_backward,
                                       lora_separate_gemms=bench_train.on_off(args.lora_separate_gemms))]
    else:
        records = (forward_launches(name, args.batch, packed) for name in args.configs.split(",") for packed in packings)
    for record in records:
        for key in ("by_source", "fusion_by_source_gb"):
            record[key] = dict(list(record[key].items())[:args.top])
        emit(record, args.out)


if __name__ == "__main__":
    main()
