"""Train-step speed: the JAX SemanticVLA step against a PyTorch + PEFT reference on the same shapes.

    python -m bench.train_step --out DIR [--batch 16] [--steps 10] [--which jax,torch_full,jax_llm,torch] [--tiny]

Runs each measurement in its own subprocess (so JAX and PyTorch never share the GPU's memory) and
writes DIR/<which>.json plus DIR/summary.json:

  jax      full-size SemanticVLA (SPEC section 1; LoRA r=64 alpha=128 on every linear of the LLM and
           both ViTs), random weights, bf16 compute with fp32 trainable masters, frozen base in bf16,
           AdamW, the train step of train/step.py (jit, donated state), batch B, prompt 48 tokens
  jax_llm  the same step on the Llama-2-7B alone (LoRA r=64 on all its linears), B sequences of the
           policy's LLM length (a like-for-like comparison with `torch`)
  torch_full  the whole pipeline's shapes in PyTorch (bench/torch_reference.py: timm towers, HF text
           tower and Llama, projector, heads) with PEFT LoRA r=64 on the towers' and the LLM's linears:
           the like-for-like reference of `jax`
  jax_cudnn, jax_llm_cudnn  the same two steps with cuDNN flash attention (forward and backward) in
           every transformer instead of XLA's default attention (GPU only)
  torch    HF transformers LlamaModel with Llama-2-7B shapes, PEFT LoRA r=64 alpha=128 'all-linear',
           adapters in fp32 (PEFT's default), bf16 autocast, torch.optim.AdamW; B sequences of the
           policy's LLM length; loss on the action placeholders' hidden states as in the policy

Figures per measurement: step_ms (median of --steps timed steps after warm-up, each synchronised),
samples_per_s, pipelined_step_ms / pipelined_samples_per_s (--steps more steps dispatched back to back,
one sync at the end: a training loop's steady state, host work overlapping the device's),
peak_memory_gib (device allocator peak), and for JAX: model_tflops_per_step (XLA's cost analysis of
the lowered step; on an accelerator, of the same step lowered for the CPU with XLA's attention, no token
padding and no remat, counted in a subprocess while the device measures, since jax 0.11.2's GPU lowering
counts 0), lowered_tflops_per_step (this backend's count of the step as run), mfu (= model FLOPs /
step time / the chip's dense bf16 peak), compile_s. `--flops-only` prints the FLOPs without weights or
compiling (any machine).
`--devices N --fsdp F` runs the JAX step over an (N / F, F) (data, fsdp) mesh with --batch per device
(bench/train_scaling.py sweeps it for issue 8); XLA cost analysis then counts FLOPs per device.
No tensorflow or ml_collections imports: the model config is built here, with the values of
configs/semanticvla.py (and its tiny variant) in bf16; tests/test_bench_train_scaling.py checks that they
stay the same.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

# configs/semanticvla.py's values (tests/test_bench_train_scaling.py compares them)
LORA_TARGETS = r"^(llm/layers_\d+|dino/blocks_\d+|siglip/blocks_\d+)/"
PROMPT_LEN, TEXT_LEN = 48, 64
TINY_PROMPT_LEN, TINY_TEXT_LEN = 40, 24
PEAK_BF16_FLOPS = {"H100": 989.4e12, "H200": 989.4e12, "A100": 312e12}  # dense, SXM


def model_config(tiny: bool, remat: bool = False, attention_impl: str | None = None,
                 sequence_multiple: int | None = None, lora_backward: str | None = None,
                 lora_separate_gemms: bool | None = None):
    """The benchmarked SemanticVLAConfig; lora_backward / lora_separate_gemms None: LoRAConfig's defaults."""
    from svla_jax.models.llama import llama2_7b
    from svla_jax.models.lora import LoRAConfig
    from svla_jax.models.policy import SemanticVLAConfig
    from svla_jax.models.siglip_text import siglip_so400m_text
    from svla_jax.models.vit import dinov2_large_reg4, siglip_so400m
    import dataclasses

    dino, siglip, text, llm = dinov2_large_reg4(), siglip_so400m(), siglip_so400m_text(), llama2_7b()
    lora = LoRAConfig(rank=64, alpha=128.0, targets=LORA_TARGETS)
    pairs = ((2, 3), (11, 13), (20, 23))
    dtype = "bfloat16"
    if tiny:  # configs/common.py tiny()
        dino = dataclasses.replace(dino, image_size=56, patch_size=7, width=32, depth=2, num_heads=2, mlp_dim=64)
        siglip = dataclasses.replace(siglip, image_size=56, patch_size=7, width=48, depth=2, num_heads=2, mlp_dim=96)
        text = dataclasses.replace(text, vocab_size=1024, max_len=24, width=48, depth=2, num_heads=2, mlp_dim=96,
                                   projection_dim=48)
        llm = dataclasses.replace(llm, vocab_size=1024, width=64, depth=2, num_heads=4, num_kv_heads=2, mlp_dim=128)
        lora, pairs = LoRAConfig(rank=4, alpha=8.0, targets=LORA_TARGETS), ((0, 0),)
    switches = {"backward": lora_backward, "separate_gemms": lora_separate_gemms}
    lora = dataclasses.replace(lora, **{name: value for name, value in switches.items() if value is not None})
    return SemanticVLAConfig(dino=dino, siglip=siglip, text=text, llm=llm, dense_fuser_pairs=pairs, dtype=dtype,
                             lora=lora, remat=remat, attention_impl=attention_impl,
                             sequence_multiple=sequence_multiple)


def on_off(flag: str | None) -> bool | None:
    """A --lora-separate-gemms value: 'on' / 'off' -> True / False, not given -> None (LoRAConfig's default)."""
    return None if flag is None else flag == "on"


REFERENCE = {"jax": "torch_full", "jax_llm": "torch"}  # each JAX step -> its like-for-like PyTorch measurement
JAX_WHICH = tuple(f"{step}{suffix}" for step in REFERENCE for suffix in ("", "_cudnn"))  # XLA's / cuDNN attention
VALID_WHICH = JAX_WHICH + tuple(REFERENCE.values())


def split_which(which: str) -> tuple[str, str | None]:
    """'jax_llm_cudnn' -> ('jax_llm', 'cudnn'): the JAX step and its attention implementation."""
    step = which.removesuffix("_cudnn")
    if step in REFERENCE:
        return step, ("cudnn" if step != which else None)
    raise ValueError(f"unknown measurement {which!r}; valid: {', '.join(VALID_WHICH)}")


def train_config():
    return dict(learning_rate=5e-4, warmup_steps=2000, decay_steps=80_000, final_learning_rate=1e-5,
                weight_decay=0.0, grad_clip=0.0)


def peak_flops(device_kind: str) -> float | None:
    return next((v for k, v in PEAK_BF16_FLOPS.items() if k in device_kind), None)


def _time_steps(run_step, steps: int, sync) -> list[float]:
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        run_step()
        sync()
        times.append(time.perf_counter() - start)
    return times


def _time_pipelined(run_step, steps: int, sync) -> float:
    """Seconds per step with `steps` steps dispatched back to back and one sync at the end: as a training
    loop runs (the host prepares step n+1 while the device computes step n), so per-step host overhead
    that _time_steps exposes is hidden wherever the device is the bottleneck."""
    sync()
    start = time.perf_counter()
    for _ in range(steps):
        run_step()
    sync()
    return (time.perf_counter() - start) / steps


def _flops(cost) -> float:
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", 0.0)) if cost else 0.0


def start_reference_flops(step_kind: str, global_batch: int, tiny: bool, lora_backward: str) -> subprocess.Popen:
    """Count the step's model FLOPs in a CPU subprocess while the accelerator measures: the step as written
    with XLA's attention, unpadded tokens (`--sequence-multiple 1`) and no remat, lowered, never compiled.

    On jax 0.11.2's GPU backend, the cost analysis of the lowered step reports 0 FLOPs, with XLA's attention
    as with cuDNN's (H100, 2026-12-22; the 2026-12-15 runs still had a count), and padding or remat would
    count work that is not the model's; the CPU lowering of the same step counts every dot (97.9 TFLOP at
    batch 16, ~50 s on 2 cores)."""
    out_dir = tempfile.mkdtemp(prefix="svla_flops_")  # its one JSON is not needed: the count is on stdout
    command = [sys.executable, "-m", "bench.train_step", "--one", step_kind, "--flops-only", "--batch",
               str(global_batch), "--sequence-multiple", "1", "--lora-backward", lora_backward, "--out", out_dir]
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    proc = subprocess.Popen(command + (["--tiny"] if tiny else []), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)
    proc.out_dir = out_dir  # removed by finish_reference_flops
    return proc


def finish_reference_flops(proc: subprocess.Popen, timeout: float = 600) -> float:
    """The global model FLOPs per step that start_reference_flops' subprocess printed (0.0 if it failed)."""
    try:
        output, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        print(f"reference FLOP count timed out after {timeout} s: no MFU", file=sys.stderr)
        return 0.0
    finally:
        shutil.rmtree(proc.out_dir, ignore_errors=True)
    for line in reversed(output.splitlines()):
        if line.startswith("{"):
            return float(json.loads(line)["model_flops_per_step"])
    print(f"reference FLOP count failed (exit {proc.returncode}): no MFU\n{output[-2000:]}", file=sys.stderr)
    return 0.0


def bench_jax(which: str, batch_size: int, steps: int, tiny: bool, remat: bool, devices: int = 1,
              fsdp: int = 1, flops_only: bool = False, profile: str | None = None,
              sequence_multiple: int | None = None, lora_backward: str | None = None,
              lora_separate_gemms: bool | None = None) -> dict:
    """batch_size is per device: the global batch is batch_size * devices, over a (devices / fsdp, fsdp)
    ('data', 'fsdp') mesh of the first `devices` devices."""
    import jax
    import jax.numpy as jnp

    from bench.random_weights import random_params
    from svla_jax import optim, sharding
    from svla_jax.models.llama import Llama
    from svla_jax.models.masks import attention_mask, positions_from_valid
    from svla_jax.models.policy import SemanticVLA, example_batch, init_params
    from svla_jax.trainable import trainable_mask
    from train.state import create_state
    from train.step import jit_train_step, make_train_step

    step_kind, attention_impl = split_which(which)
    cfg = model_config(tiny, remat, attention_impl, sequence_multiple, lora_backward, lora_separate_gemms)
    opt, schedule = optim.make_optimizer(train_config()), optim.learning_rate_schedule(train_config())
    key = jax.random.PRNGKey(0)
    if devices > len(jax.devices()) or devices % fsdp:
        raise ValueError(f"--devices {devices} --fsdp {fsdp}: need fsdp | devices <= {len(jax.devices())} devices")
    mesh = sharding.make_mesh({"data": devices // fsdp, "fsdp": fsdp}, jax.devices()[:devices])
    per_device_batch, batch_size = batch_size, batch_size * devices
    prompt_len, text_len = (TINY_PROMPT_LEN, TINY_TEXT_LEN) if tiny else (PROMPT_LEN, TEXT_LEN)
    seq_len = cfg.seq_len(prompt_len)
    if step_kind == "jax":
        model = SemanticVLA(cfg)
        batch = example_batch(cfg, batch_size, prompt_len, text_len, key=jax.random.PRNGKey(1))
        init = lambda k: init_params(model, k)
        step_fn = make_train_step(model, opt, schedule)
        mask_of = lambda params: trainable_mask(params, cfg)
    else:  # the LLM alone, LoRA on all its linears, loss on the action placeholders' hidden states
        llm = Llama(cfg.llm, dataclasses.replace(cfg.lora, targets=r".*layers_\d+/"),  # (--lora-* flags kept)
                    cfg.compute_dtype, cfg.attention_impl, remat)
        valid = jnp.ones((batch_size, seq_len), bool)
        start = cfg.action_start(prompt_len)
        attn_mask = attention_mask(valid, cfg.attention, block_start=start)
        positions = positions_from_valid(valid)
        batch = dict(embeds=jax.random.normal(jax.random.PRNGKey(1), (batch_size, seq_len, cfg.llm.width), jnp.bfloat16))
        init = lambda k: llm.init(k, batch["embeds"][:1], attn_mask[:1], positions[:1])["params"]
        mask_of = lambda params: jax.tree_util.tree_map_with_path(
            lambda path, _: path[-1].key.startswith("lora_"), params)

        class _LLMLoss:  # the interface make_train_step needs: .apply({'params': p}, batch, train, rngs)
            def apply(self, variables, b, train=True, rngs=None):
                hidden = llm.apply(variables, b["embeds"], attn_mask, positions)
                return hidden[:, start:start + cfg.num_action_tokens].astype(jnp.float32)

        dummy = _LLMLoss()
        batch["actions"] = jnp.zeros((batch_size, cfg.num_action_tokens, cfg.llm.width), jnp.float32)
        step_fn = make_train_step(dummy, opt, schedule)  # loss: L1 of apply(...) against batch['actions']

    abstract_params = jax.eval_shape(init, key)
    mask = mask_of(abstract_params)
    make_state = lambda params: create_state(params, mask, opt, frozen_dtype=jnp.bfloat16)
    abstract_state = jax.eval_shape(make_state, abstract_params)
    shardings = sharding.tree_shardings(abstract_state, mesh)
    step = jit_train_step(step_fn, mesh, shardings)
    from train.step import batch_sharding

    batch = jax.device_put(batch, batch_sharding(mesh))  # placed once, as the data pipeline delivers it
    reference_flops = None if flops_only or jax.default_backend() == "cpu" else \
        start_reference_flops(step_kind, batch_size, tiny, cfg.lora.backward)
    lowered = step.lower(abstract_state, batch, key)
    # FLOPs of the step as written (XLA's cost analysis of the lowered, unoptimised HLO: every dot counted at
    # 2 FLOPs per multiply-add). The compiled program's own analysis misses the GEMMs XLA hands to cuBLAS
    # as custom calls, so it undercounts on GPU (by ~20x for this step).
    model_flops = _flops(lowered.cost_analysis())
    if flops_only:
        return dict(which=which, batch=batch_size, llm_seq_len=seq_len, model_flops_per_step=model_flops,
                    model_tflops_per_step=round(model_flops / 1e12, 3))
    t0 = time.perf_counter()
    # random weights without compiling the model's initialiser (minutes at full size: bench/random_weights.py);
    # frozen leaves drawn directly in their bf16 storage dtype, trainable ones as fp32 masters
    draw = jax.tree.map(lambda leaf, trainable: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype if trainable
                                                                     else jnp.bfloat16), abstract_params, mask)
    state = jax.jit(make_state, out_shardings=shardings, donate_argnums=0)(random_params(draw, key))
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    compiled_flops = _flops(compiled.cost_analysis())
    holder = {"state": state}

    def run():
        holder["state"], holder["metrics"] = compiled(holder["state"], batch, key)

    for _ in range(3):
        run()
    jax.block_until_ready(holder["metrics"])
    times = _time_steps(run, steps, lambda: jax.block_until_ready(holder["metrics"]))
    step_s = statistics.median(times)
    pipelined_s = _time_pipelined(run, steps, lambda: jax.block_until_ready(holder["metrics"]))
    if profile:  # 2 more steps under the profiler (a trace file stays under 16 MiB compressed):
        # python -m bench.profile_summary DIR --calls 2
        with jax.profiler.trace(profile):
            for _ in range(2):
                run()
            jax.block_until_ready(holder["metrics"])
    device = jax.devices()[0]
    peaks = [(d.memory_stats() or {}).get("peak_bytes_in_use", 0) for d in mesh.devices.flat]
    peak = peak_flops(device.device_kind)
    lowered_flops = model_flops
    if reference_flops is not None:  # the CPU count is of the global batch: per device, as cost analysis counts
        model_flops = finish_reference_flops(reference_flops) / devices
    # cost_analysis counts the whole SPMD program per device: FLOPs per device per step
    n_trainable = sum(x.size for x in jax.tree.leaves(abstract_state.trainable))
    n_total = n_trainable + sum(x.size for x in jax.tree.leaves(abstract_state.frozen))
    return dict(
        which=which, attention_impl=attention_impl or "default", device=device.device_kind, jax=jax.__version__,
        xla_flags=os.environ.get("XLA_FLAGS", ""), batch=batch_size,
        batch_per_device=per_device_batch, devices=devices, mesh=dict(data=devices // fsdp, fsdp=fsdp),
        llm_seq_len=seq_len, sequence_multiple=cfg.token_multiple if step_kind == "jax" else None,
        remat=remat, lora_backward=cfg.lora.backward, lora_separate_gemms=cfg.lora.separate_gemms,
        params_total=int(n_total), params_trainable=int(n_trainable),
        step_ms=round(1e3 * step_s, 2), step_ms_all=[round(1e3 * t, 2) for t in times],
        samples_per_s=round(batch_size / step_s, 2), compile_s=round(compile_s, 1), init_s=round(init_s, 1),
        pipelined_step_ms=round(1e3 * pipelined_s, 2), pipelined_samples_per_s=round(batch_size / pipelined_s, 2),
        model_tflops_per_step=round(model_flops / 1e12, 3),
        model_flops_counted_by="cpu lowering, xla attention, unpadded" if reference_flops is not None else "lowering",
        lowered_tflops_per_step=round(lowered_flops / 1e12, 3),
        compiled_xla_tflops_per_step=round(compiled_flops / 1e12, 3),
        model_tflops_per_s=round(model_flops / step_s / 1e12, 1),
        mfu=round(model_flops / step_s / peak, 4) if peak and model_flops else None,
        peak_memory_gib=round(max(peaks) / 2**30, 2), peak_memory_gib_per_device=[round(b / 2**30, 2) for b in peaks],
        loss=float(holder["metrics"]["loss"]),
    )


def _time_torch_steps(model, loss_of, batch_size: int, steps: int, device: str) -> dict:
    """AdamW (lr 5e-4) on model's trainable parameters, bf16 autocast; loss_of(model) -> scalar loss.
    3 warm-up steps, then `steps` timed ones -> the shared result fields."""
    import torch

    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=5e-4, weight_decay=0.0)
    holder = {}

    def run():
        with torch.autocast(device, dtype=torch.bfloat16):
            loss = loss_of(model)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        holder["loss"] = loss

    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(3):
        run()
    sync()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = _time_steps(run, steps, sync)
    step_s = statistics.median(times)
    pipelined_s = _time_pipelined(run, steps, sync)
    return dict(
        device=torch.cuda.get_device_name() if device == "cuda" else "cpu", torch=torch.__version__,
        params_trainable=int(sum(p.numel() for p in trainable)),
        batch=batch_size, step_ms=round(1e3 * step_s, 2), step_ms_all=[round(1e3 * t, 2) for t in times],
        samples_per_s=round(batch_size / step_s, 2),
        pipelined_step_ms=round(1e3 * pipelined_s, 2), pipelined_samples_per_s=round(batch_size / pipelined_s, 2),
        peak_memory_gib=round(torch.cuda.max_memory_allocated() / 2**30, 2) if device == "cuda" else None,
        loss=float(holder["loss"].detach()),
    )


def bench_torch(batch_size: int, steps: int, tiny: bool) -> dict:
    import torch
    from peft import LoraConfig, get_peft_model

    from bench.torch_reference import build_bf16, hf_llama

    cfg = model_config(tiny)
    llm = cfg.llm
    prompt_len = TINY_PROMPT_LEN if tiny else PROMPT_LEN
    seq_len = cfg.seq_len(prompt_len)
    start = cfg.action_start(prompt_len)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model = build_bf16(lambda: hf_llama(llm), device)
    model = get_peft_model(model, LoraConfig(r=64, lora_alpha=128, lora_dropout=0.0, target_modules="all-linear"))
    model.train()
    ids = torch.randint(3, llm.vocab_size, (batch_size, seq_len), device=device)
    target = torch.zeros(batch_size, cfg.num_action_tokens, llm.width, device=device)

    def loss_of(model):
        hidden = model(input_ids=ids).last_hidden_state
        return (hidden[:, start:start + cfg.num_action_tokens].float() - target).abs().mean()

    return dict(which="torch", llm_seq_len=seq_len, **_time_torch_steps(model, loss_of, batch_size, steps, device))


def bench_torch_full(batch_size: int, steps: int, tiny: bool) -> dict:
    """The whole pipeline's shapes in PyTorch (bench/torch_reference.py) with PEFT LoRA r=64 on every
    linear of both towers' blocks and the LLM's layers, projector and heads trained in full (fp32
    masters), bf16 autocast, torch.optim.AdamW, L1 loss on the heads' outputs."""
    import torch

    from bench.torch_reference import TorchPipeline, add_lora, build_bf16

    cfg = model_config(tiny)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    pipeline = build_bf16(lambda: TorchPipeline(cfg, full_size=not tiny), device)
    pipeline.projector.float()
    pipeline.heads.float()
    model = add_lora(pipeline, cfg.lora.rank, cfg.lora.alpha)
    model.train()
    prompt_len = TINY_PROMPT_LEN if tiny else PROMPT_LEN
    inputs = pipeline.example_inputs(batch_size, prompt_len, device)
    timing = _time_torch_steps(model, lambda model: sum(out.float().abs().mean() for out in model(*inputs)),
                               batch_size, steps, device)
    return dict(which="torch_full", llm_seq_len=cfg.seq_len(prompt_len),
                params_total=int(sum(p.numel() for p in model.parameters())), **timing)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="directory for the JSON results")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--which", default="jax,torch_full,jax_llm,torch", help="comma-separated: " + ", ".join(VALID_WHICH))
    parser.add_argument("--tiny", action="store_true", help="tiny shapes (CPU check of the script)")
    parser.add_argument("--remat", action="store_true", help="rematerialise each LLM layer")
    parser.add_argument("--devices", type=int, default=1, help="JAX: devices in the mesh (--batch is per device)")
    parser.add_argument("--fsdp", type=int, default=1, help="JAX: size of the mesh's fsdp axis")
    parser.add_argument("--flops-only", action="store_true", help="JAX: only the step's FLOPs (lowered, no weights)")
    parser.add_argument("--profile", help="JAX: a jax.profiler trace of 2 steps per measurement under DIR/<which>")
    parser.add_argument("--sequence-multiple", type=int, help="JAX full step: model.sequence_multiple (token "
                        "sequences padded once to a multiple of it; default: the config's auto, 8 with cuDNN)")
    parser.add_argument("--lora-backward", choices=("explicit", "autodiff"),
                        help="JAX steps: LoRA's backward pass (svla_jax/models/lora.py; default: LoRAConfig's, "
                        "explicit; autodiff is the baseline)")
    parser.add_argument("--lora-separate-gemms", choices=("on", "off"),
                        help="JAX steps, explicit backward: keep the adapter's GEMMs apart from the base layer's "
                        "(model.lora.separate_gemms; default: LoRAConfig's, off, which lets XLA's dot merger join "
                        "them)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one measurement in this process
    parser.add_argument("--timeout", type=int, default=400, help="seconds per measurement")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.one:
        if args.one == "torch":
            result = bench_torch(args.batch, args.steps, args.tiny)
        elif args.one == "torch_full":
            result = bench_torch_full(args.batch, args.steps, args.tiny)
        else:
            result = bench_jax(args.one, args.batch, args.steps, args.tiny, args.remat, args.devices, args.fsdp,
                               args.flops_only, os.path.join(args.profile, args.one) if args.profile else None,
                               args.sequence_multiple, args.lora_backward,
                               on_off(args.lora_separate_gemms))
        (out / f"{args.one}.json").write_text(json.dumps(result, indent=1))
        print(json.dumps(result), flush=True)
        return 0
    measurements = args.which.split(",")
    unknown = [which for which in measurements if which not in VALID_WHICH]
    if unknown:  # before any measurement runs (each takes minutes)
        parser.error(f"--which {','.join(unknown)!r} is not a measurement; valid: {', '.join(VALID_WHICH)}")
    summary = {}
    for which in measurements:
        command = [sys.executable, "-m", "bench.train_step", "--one", which, "--out", str(out), "--batch",
                   str(args.batch), "--steps", str(args.steps)] + (["--tiny"] if args.tiny else []) \
            + (["--remat"] if args.remat else []) + (["--flops-only"] if args.flops_only else []) \
            + ["--devices", str(args.devices), "--fsdp", str(args.fsdp)] \
            + (["--profile", args.profile] if args.profile else []) \
            + (["--sequence-multiple", str(args.sequence_multiple)] if args.sequence_multiple else []) \
            + (["--lora-backward", args.lora_backward] if args.lora_backward else []) \
            + (["--lora-separate-gemms", args.lora_separate_gemms] if args.lora_separate_gemms else [])
        started = time.time()
        try:
            proc = subprocess.run(command, capture_output=True, text=True, timeout=args.timeout, env=dict(os.environ))
            ok = proc.returncode == 0
            tail = (proc.stdout + proc.stderr)[-3000:]
        except subprocess.TimeoutExpired:
            ok, tail = False, f"timed out after {args.timeout} s"
        file = out / f"{which}.json"
        summary[which] = json.loads(file.read_text()) if ok and file.exists() else dict(error=tail)
        summary[which]["wall_s"] = round(time.time() - started, 1)
        print(which, json.dumps(summary[which])[:2000], flush=True)
        # rewritten after each measurement: a run cut off by an outer timeout keeps what it measured
        (out / "summary.json").write_text(json.dumps(with_speedups(summary), indent=1))
    return 0


def with_speedups(summary: dict) -> dict:
    """summary plus speedup_<ours>_vs_<reference> (samples/s ratio) for each pair measured in it."""
    summary = {k: v for k, v in summary.items() if not k.startswith("speedup_")}
    for ours in JAX_WHICH:
        reference = REFERENCE[split_which(ours)[0]]
        for prefix in ("", "pipelined_"):  # step-synced, then back-to-back steps
            rate = f"{prefix}samples_per_s"
            if rate in summary.get(ours, {}) and rate in summary.get(reference, {}):
                summary[f"{prefix}speedup_{ours}_vs_{reference}"] = round(
                    summary[ours][rate] / summary[reference][rate], 3)
    return summary


if __name__ == "__main__":
    sys.exit(main())
