"""bench/train_step.py on a multi-device mesh (fake CPU devices) and bench/train_scaling.py's arithmetic."""
import os

import pytest

from bench import train_scaling, train_step


def test_train_step_bench_runs_on_a_data_by_fsdp_mesh():
    result = train_step.bench_jax("jax", batch_size=1, steps=1, tiny=True, remat=False, devices=4, fsdp=2)
    assert result["devices"] == 4 and result["mesh"] == {"data": 2, "fsdp": 2}
    assert result["batch"] == 4 and result["batch_per_device"] == 1
    assert len(result["peak_memory_gib_per_device"]) == 4 and result["samples_per_s"] > 0
    assert result["pipelined_samples_per_s"] > 0 and result["pipelined_step_ms"] > 0
    assert result["loss"] == result["loss"]  # finite, not NaN


def test_scaling_efficiency_is_against_one_device_with_a_data_mesh():
    results = [
        {"devices": 2, "mesh": {"data": 2, "fsdp": 1}, "samples_per_s": 180.0, "batch": 32, "step_ms": 1.0,
         "peak_memory_gib": 1.0, "mfu": 0.4},
        {"devices": 1, "mesh": {"data": 1, "fsdp": 1}, "samples_per_s": 100.0, "batch": 16, "step_ms": 1.0,
         "peak_memory_gib": 1.0, "mfu": 0.5},
        {"devices": 8, "mesh": {"data": 4, "fsdp": 2}, "error": "timed out"},
    ]
    rows = train_scaling.efficiency_table(results)
    assert [r["devices"] for r in rows] == [1, 2, 8]
    assert rows[0]["scaling_efficiency"] == 1.0 and rows[1]["scaling_efficiency"] == 0.9
    assert "scaling_efficiency" not in rows[2]
    table = train_scaling.markdown(rows)
    assert "| 2 | 2 x 1 | 32 | 180.0 |" in table and "90.0%" in table and "failed: timed out" in table


def test_flops_only_counts_the_whole_lora_step():
    """--flops-only (the lowered step's cost analysis, which the MFU figure divides by) against a hand count
    for the tiny LLM-alone step: forward and input-gradient GEMMs of every frozen linear (2 x 2 x T x P
    per sample), attention scores and values (4 T^2 x width forward, twice that backward, per layer).
    LoRA adapters, norms and elementwise ops add the rest; no weight gradient of the frozen base may be
    counted (that alone would add 50%)."""
    flops = {}
    for batch in (2, 4):
        result = train_step.bench_jax("jax_llm", batch_size=batch, steps=1, tiny=True, remat=False, flops_only=True)
        seq, width, mlp, kv_width, layers = result["llm_seq_len"], 64, 128, 32, 2  # bench tiny(): 4 heads, 2 kv
        linear_params = layers * (2 * width * width + 2 * width * kv_width + 3 * width * mlp)
        hand = batch * (4 * seq * linear_params + 12 * seq * seq * width * layers)
        flops[batch] = result["model_flops_per_step"]
        assert 1.0 < flops[batch] / hand < 1.3, (flops[batch], hand)
    assert abs(flops[4] / flops[2] - 2.0) < 0.01


def test_accelerator_mfu_counts_flops_in_a_cpu_subprocess():
    """The FLOP count an accelerator run divides by (start_reference_flops: the step lowered for the CPU
    in a subprocess, XLA attention, unpadded) equals --flops-only of that step in this process, for the
    whole policy at tiny size."""
    proc = train_step.start_reference_flops("jax", global_batch=2, tiny=True, lora_backward="explicit")
    counted = train_step.finish_reference_flops(proc, timeout=300)
    assert not os.path.exists(proc.out_dir)  # the subprocess's --out folder is not left behind
    here = train_step.bench_jax("jax", batch_size=2, steps=1, tiny=True, remat=False, flops_only=True,
                                sequence_multiple=1)["model_flops_per_step"]
    assert counted > 0 and counted == here, (counted, here)


def test_measurement_names_select_the_step_and_attention_kernel():
    assert train_step.split_which("jax") == ("jax", None)
    assert train_step.split_which("jax_cudnn") == ("jax", "cudnn")
    assert train_step.split_which("jax_llm_cudnn") == ("jax_llm", "cudnn")
    for bad in ("torch_cudnn", "jax_flash", "cudnn"):
        with pytest.raises(ValueError, match="valid: jax, jax_cudnn"):
            train_step.split_which(bad)
    with pytest.raises(SystemExit):
        train_step.main(["--out", "/tmp/unused_train_step", "--which", "jax,jax_fast"])


def test_speedups_are_the_samples_per_second_ratio_of_measured_pairs_only():
    summary = {"torch_full": {"samples_per_s": 40.0, "pipelined_samples_per_s": 42.0},
               "jax": {"samples_per_s": 50.0, "pipelined_samples_per_s": 63.0},
               "jax_cudnn": {"error": "timed out"}, "speedup_jax_vs_torch_full": 9.9}
    out = train_step.with_speedups(summary)
    assert out["speedup_jax_vs_torch_full"] == 1.25  # recomputed, not the stale value
    assert out["pipelined_speedup_jax_vs_torch_full"] == 1.5
    assert "speedup_jax_cudnn_vs_torch_full" not in out and "speedup_jax_llm_vs_torch" not in out


@pytest.mark.parametrize("tiny", [False, True])
def test_benchmarked_model_is_the_shipped_config_in_bf16(tiny):
    # bench.train_step builds its model without ml_collections; it must stay configs/semanticvla.py's
    import dataclasses

    from svla_jax.config_loader import load_config
    from svla_jax.models.lora import LoRAConfig
    from svla_jax.models.policy import SemanticVLAConfig

    shipped = load_config("configs/semanticvla.py" + (":tiny" if tiny else ""))
    expected = dataclasses.replace(SemanticVLAConfig.from_dict(shipped.model), dtype="bfloat16", attention_impl=None)
    benchmarked = train_step.model_config(tiny)
    assert benchmarked == expected
    assert (benchmarked.lora.backward, benchmarked.lora.separate_gemms) == (LoRAConfig.backward,
                                                                             LoRAConfig.separate_gemms)
    lengths = (train_step.TINY_PROMPT_LEN, train_step.TINY_TEXT_LEN) if tiny else (train_step.PROMPT_LEN,
                                                                                 train_step.TEXT_LEN)
    assert lengths == (shipped.prompt_len, shipped.text_len)
    assert train_step.model_config(tiny, lora_backward="autodiff").lora.backward == "autodiff"
