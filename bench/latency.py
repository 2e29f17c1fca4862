"""Inference latency and throughput of the full-size policies, with a PyTorch eager reference.

    python -m bench.latency [--configs semanticvla,semanticvla_lite,openvla_oft] [--batches 1,8,64]
                            [--runs 50] [--prompt-len 24] [--attention-impl cudnn] [--int8] [--torch]
                            [--projections separate,fused] [--pack-vectors no|yes|both]
                            [--profile TRACE_DIR]
                            [--out results.json]

Random weights in bf16, two 224 px images, K=8. Latency is the median of `--runs` synchronised
calls after warm-up; throughput is actions/s = batch * K / median time. With --torch, the same
pipeline shapes run in PyTorch eager in a separate process (timm towers, HF SigLIP text, HF Llama
on the same sequence length, the same heads) so both are measured on the same machine in one run.
Each result is printed as one JSON line as soon as it is measured (and appended to --out).
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Mapping

from bench.json_lines import emit

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _median_seconds(fn, runs: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _config_path(name: str) -> str:
    """'semanticvla' or 'semanticvla:tiny' -> the config spec."""
    file, sep, variant = name.partition(":")
    return os.path.join(ROOT, "configs", f"{file}.py") + sep + variant


def _fresh_inputs_check(compiled, params, batch, model_config, batch_size: int, prompt_len: int, text_len: int):
    """The compiled call on inputs in new device buffers: the same batch copied (its actions must equal the
    timed batch's) and another batch (they must differ). A CUDA graph replayed with stale buffer
    addresses (XLA's command buffer update modes) would fail the first or the second."""
    import jax
    import jax.numpy as jnp
    from svla_jax.models import example_batch

    reference = jax.device_get(compiled(params, batch))
    other = example_batch(model_config, batch_size, prompt_len, text_len, key=jax.random.PRNGKey(7))
    if "instruction" in batch:  # the cached instruction kept; the images and proprio differ
        other["instruction"] = batch["instruction"]
    other_actions = jax.device_get(compiled(params, other))
    copied = jax.tree.map(lambda x: jnp.array(x, copy=True), batch)
    again = jax.device_get(compiled(params, copied))
    return dict(same_inputs_max_diff=float(jnp.abs(again - reference).max()),
                other_inputs_max_diff=float(jnp.abs(other_actions - reference).max()),
                actions_abs_mean=float(jnp.abs(reference).mean()))


def bf16_param_shapes(model, model_config, prompt_len: int, text_len: int):
    """The model's parameters as bf16 ShapeDtypeStructs (its initialiser traced, nothing computed)."""
    import jax
    import jax.numpy as jnp
    from svla_jax.models import example_batch, init_params

    batch = example_batch(model_config, 1, prompt_len, text_len)
    shapes = jax.eval_shape(lambda: init_params(model, jax.random.PRNGKey(0), batch))
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, jnp.bfloat16), shapes)


def random_bf16_params(model, model_config, prompt_len: int, text_len: int):
    """N(0, 0.02) bf16 weights of the model's shapes (bench/random_weights.py: without compiling the
    model's own initialiser)."""
    from bench.random_weights import random_params

    return random_params(bf16_param_shapes(model, model_config, prompt_len, text_len))


def bench_jax(name: str, batches: list[int], runs: int, prompt_len: int, attention_impl: str | None, out,
              int8: bool = False, profile: str | None = None, layouts: tuple[str, ...] = ("separate",),
              packings: tuple[bool, ...] = (False,), cache_instruction: bool = False,
              int8_layers: str = "all", forward_options: dict | None = None):
    """int8: the int8 GEMMs take int8_matmul's setting at trace time (main calls this under
    int8_matmul.use(--int8-matmul, tilings)); the JSON line records that setting. int8_layers: which
    kernels become int8 (all: quantize.DEFAULT_PATTERN, llm: the LLM's layers only).
    cache_instruction: time the per-step call with the instruction encoded beforehand
    (SemanticVLA.encode_instruction: the text tower and FiLM layers, once per episode), not in the call.
    layouts: "separate" (q/k/v, gate/up as in the checkpoint) and/or "fused" (llama.fuse_projections),
    measured back to back on the same weights; packings: each layout with its weight arrays as they are
    (False) and/or with the 0-/1-D ones packed into one array per dtype (True: deploy.pack_vectors).
    forward_options: XLA options for the timed per-step call's compile alone, e.g.
    xla_gpu_command_buffer_scheduling_mode=CONCURRENT (as a process-wide XLA_FLAGS it also reached the
    instruction encoder, whose program then asked for 39 GiB more and ran out of memory on an H100)."""
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, ROOT)
    from svla_jax.config_loader import load_config
    from svla_jax.models import SemanticVLA, SemanticVLAConfig, example_batch
    from svla_jax.models import int8_matmul as int8_gemm
    from svla_jax.models.deploy import pack_vectors, to_inference

    overrides = ["model.dtype=bfloat16", f"prompt_len={prompt_len}"]
    if attention_impl:
        overrides.append(f"model.attention_impl={attention_impl}")
    config = load_config(_config_path(name), overrides)
    model_config = SemanticVLAConfig.from_dict(config.model)
    model = SemanticVLA(model_config)
    start = time.time()
    params = random_bf16_params(model, model_config, prompt_len, config.text_len)
    init_seconds = time.time() - start
    print(f"[{name}] random bf16 weights in {init_seconds:.1f} s", file=sys.stderr, flush=True)
    int8_impl, tiling = int8_gemm.current()  # what the int8 GEMMs below will be traced with
    as_list = lambda t: [t.block_m, t.block_n, t.block_k, t.num_warps, t.num_stages, t.split_k]
    int8_tilings = ({f"{k}x{n}": as_list(t) for (k, n), t in tiling.items()} if isinstance(tiling, Mapping)
                    else as_list(tiling) if tiling else None)
    # Inference runs with the LoRA adapters merged into the base weights (as OFT deploys): one matmul per
    # linear layer instead of three, and the PyTorch reference has no adapters either.
    for layout in layouts:  # "separate" merges the adapters; "fused" then also fuses (the previous layout freed)
        model_config, params = to_inference(model_config, params, fuse=layout == "fused")
        model = SemanticVLA(model_config)
        run_params, action_error = params, None
        if int8:  # weight-only int8, with its action error against the bf16 weights it came from
            from svla_jax.models.quantize import DEFAULT_PATTERN, LLM_PATTERN, quantize_int8

            pattern = LLM_PATTERN if int8_layers == "llm" else DEFAULT_PATTERN
            run_params = jax.jit(lambda p: quantize_int8(p, pattern))(params)
            check = example_batch(model_config, 8, prompt_len, config.text_len, key=jax.random.PRNGKey(2))
            apply = jax.jit(lambda p, b: model.apply({"params": p}, b))
            error = jnp.abs(apply(run_params, check) - apply(params, check))
            action_error = dict(mean=float(error.mean()), max=float(error.max()))
        for packed in packings:
            call_params, unpack = pack_vectors(run_params) if packed else (run_params, lambda p: p)
            # batch['instruction'], where present, is the cached encode_instruction output
            forward = jax.jit(lambda p, b, unpack=unpack: model.apply({"params": unpack(p)}, b,
                                                                       instruction=b.get("instruction")))
            encode = jax.jit(lambda p, b, unpack=unpack: model.apply({"params": unpack(p)}, b,
                                                                      method=SemanticVLA.encode_instruction))
            label = layout + ("+packed" if packed else "") + ("+cached" if cache_instruction else "")
            for batch_size in batches:
                batch = example_batch(model_config, batch_size, prompt_len, config.text_len, key=jax.random.PRNGKey(1))
                if cache_instruction:
                    batch["instruction"] = jax.block_until_ready(encode(call_params, batch))
                start = time.time()
                compiled = forward.lower(call_params, batch).compile(compiler_options=forward_options or None)
                compile_seconds = time.time() - start
                print(f"[{name}] {label} batch {batch_size} compiled in {compile_seconds:.1f} s", file=sys.stderr,
                      flush=True)
                seconds = _median_seconds(lambda: jax.block_until_ready(compiled(call_params, batch)), runs)
                fresh = _fresh_inputs_check(compiled, call_params, batch, model_config, batch_size, prompt_len,
                                            config.text_len)
                if profile:  # a few more calls under the profiler: python -m bench.profile_summary reads it
                    suffix = "".join(f"_{part}" for part in label.split("+") if part != "separate")
                    with jax.profiler.trace(os.path.join(profile, f"{name.replace(':', '_')}_b{batch_size}{suffix}")):
                        for _ in range(5):
                            jax.block_until_ready(compiled(call_params, batch))
                emit(dict(framework="jax", config=name, batch=batch_size, latency_ms=round(seconds * 1e3, 3),
                           actions_per_s=round(batch_size * model_config.action_chunk / seconds, 1),
                           llm_seq_len=model_config.seq_len(prompt_len), compile_s=round(compile_seconds, 1),
                           init_s=round(init_seconds, 1), attention_impl=model_config.attention_impl or "default",
                           sequence_multiple=model_config.token_multiple, weights="int8" if int8 else "bf16",
                           int8_matmul=int8_impl if int8 else None,
                           int8_layers=int8_layers if int8 else None,
                           int8_tilings=int8_tilings if int8 else None,
                           lora="merged", projections=layout,
                           vectors_packed=packed, weight_arrays=len(jax.tree.leaves(call_params)),
                           instruction_cached=cache_instruction, fresh_inputs_check=fresh,
                           xla_flags=os.environ.get("XLA_FLAGS", ""), forward_xla_options=forward_options or None,
                           int8_action_error_vs_bf16=action_error,
                           device=str(jax.devices()[0].device_kind), jax=jax.__version__), out)
            del call_params
        del run_params


def bench_torch(name: str, batches: list[int], runs: int, prompt_len: int, out, full_size: bool = True):
    """PyTorch eager reference with the same shapes (bench/torch_reference.py): towers on B*2 images,
    the text tower (if the config has an ID-Pruner), projector, LLM over the policy's sequence length
    with the visual tokens at its start, the action heads."""
    import timm
    import torch
    import transformers

    sys.path.insert(0, ROOT)
    from bench.torch_reference import TorchPipeline, build_bf16
    from svla_jax.config_loader import load_config
    from svla_jax.models import SemanticVLAConfig

    config = load_config(_config_path(name), [f"prompt_len={prompt_len}"])
    c = SemanticVLAConfig.from_dict(config.model)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    pipeline = build_bf16(lambda: TorchPipeline(c, full_size).eval(), device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for batch_size in batches:
        inputs = pipeline.example_inputs(batch_size, prompt_len, device)

        def step():
            with torch.inference_mode():
                pipeline(*inputs)
            sync()

        seconds = _median_seconds(step, runs)
        emit(dict(framework="torch-eager", config=name, batch=batch_size, latency_ms=round(seconds * 1e3, 3),
                   actions_per_s=round(batch_size * c.action_chunk / seconds, 1), llm_seq_len=c.seq_len(prompt_len),
                   device=torch.cuda.get_device_name() if device.type == "cuda" else "cpu", torch=torch.__version__,
                   timm=timm.__version__, transformers=transformers.__version__), out)


PACKINGS = {"no": (False,), "yes": (True,), "both": (False, True)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--configs", default="semanticvla,semanticvla_lite,openvla_oft")
    parser.add_argument("--batches", default="1,8,64")
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--prompt-len", type=int, default=24)
    parser.add_argument("--attention-impl", default=None, choices=[None, "xla", "cudnn", "auto"],
                        help="model.attention_impl (default: the config's, 'auto')")
    parser.add_argument("--torch", action="store_true", help="also measure the PyTorch eager reference")
    parser.add_argument("--int8", action="store_true", help="weight-only int8 (reports its action error vs bf16)")
    parser.add_argument("--int8-matmul", default="auto", choices=["auto", "xla", "pallas"],
                        help="with --int8: XLA's GEMM on the widened weights, or the Pallas kernel that reads the "
                        "int8 bytes (svla_jax/models/int8_matmul.py); auto: Pallas on a GPU for "
                        "weight-bound products (<= 256 rows)")
    parser.add_argument("--int8-tilings", help="with --int8: bench.int8_matmul's JSON lines; the fastest "
                        "Pallas tiling per kernel shape (default: int8_matmul.default_tiling)")
    parser.add_argument("--int8-layers", default="all", choices=["all", "llm"],
                        help="with --int8: every block's kernels (towers, text tower, LLM) or the LLM's alone")
    parser.add_argument("--projections", default="separate",
                        help="LLM weight layout(s), comma list: separate (q/k/v, gate/up) and/or fused "
                        "(qkv_proj, gate_up_proj: llama.fuse_projections), measured back to back")
    parser.add_argument("--pack-vectors", default="no", choices=["no", "yes", "both"],
                        help="pack the 0-/1-D weight arrays into one per dtype (deploy.pack_vectors); both: "
                        "each layout without, then with")
    parser.add_argument("--cache-instruction", action="store_true", help="JAX: encode the instruction once "
                        "(text tower, FiLM: SemanticVLA.encode_instruction) and time the per-step call without it")
    parser.add_argument("--profile", help="JAX: also write a profiler trace per (config, batch) under this "
                        "directory (summarise it with python -m bench.profile_summary)")
    parser.add_argument("--part", choices=["jax", "torch"], default=None, help=argparse.SUPPRESS)
    parser.add_argument("--forward-xla-options", default="",
                        help="JAX: KEY=VALUE[,KEY=VALUE] XLA options for the timed forward's compile only, e.g. "
                        "xla_gpu_command_buffer_scheduling_mode=CONCURRENT")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    names = args.configs.split(",")
    layouts = tuple(args.projections.split(","))
    if layouts not in (("separate",), ("fused",), ("separate", "fused")):
        parser.error(f"--projections {args.projections!r}: use separate, fused or separate,fused")
    forward_options = {}
    for item in filter(None, args.forward_xla_options.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key:
            parser.error(f"--forward-xla-options {item!r}: expected KEY=VALUE")
        forward_options[key.removeprefix("--")] = value
    if args.part == "jax":
        sys.path.insert(0, ROOT)
        from svla_jax.models import int8_matmul as int8_gemm

        tilings = int8_gemm.best_tilings(args.int8_tilings) if args.int8 and args.int8_tilings else None
        if tilings:
            print(f"int8 tilings from {args.int8_tilings}: {tilings}", file=sys.stderr, flush=True)
        with int8_gemm.use(args.int8_matmul, tilings):  # at trace time: every jit of bench_jax lowers under it
            for name in names:
                bench_jax(name, batches, args.runs, args.prompt_len, args.attention_impl, args.out, args.int8,
                          args.profile, layouts, PACKINGS[args.pack_vectors], args.cache_instruction,
                          args.int8_layers, forward_options)
        return
    if args.part == "torch":
        for name in names:
            bench_torch(name, batches, args.runs, args.prompt_len, args.out, full_size=":" not in name)
        return
    # Each framework in its own process, so neither holds GPU memory while the other runs; config by
    # config, so that a time limit still leaves both figures for the configs measured so far.
    common = ["--batches", args.batches, "--runs", str(args.runs), "--prompt-len", str(args.prompt_len)]
    common += ["--out", args.out] if args.out else []
    jax_args = ["--attention-impl", args.attention_impl] if args.attention_impl else []
    jax_args += ["--int8", "--int8-matmul", args.int8_matmul, "--int8-layers", args.int8_layers] if args.int8 else []
    jax_args += ["--int8-tilings", args.int8_tilings] if args.int8 and args.int8_tilings else []
    jax_args += ["--projections", args.projections, "--pack-vectors", args.pack_vectors]
    jax_args += ["--cache-instruction"] if args.cache_instruction else []
    jax_args += ["--forward-xla-options", args.forward_xla_options] if args.forward_xla_options else []
    jax_args += ["--profile", args.profile] if args.profile else []
    for name in names:
        run = lambda part, extra: subprocess.run([sys.executable, "-m", "bench.latency", "--part", part,
                                                  "--configs", name, *common, *extra], cwd=ROOT, check=True)
        run("jax", jax_args)
        if args.torch:
            run("torch", [])

if __name__ == "__main__":
    main()
