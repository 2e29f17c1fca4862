"""bench/train_step.py on a multi-device mesh (fake CPU devices) and bench/train_scaling.py's arithmetic."""
from bench import train_scaling, train_step


def test_train_step_bench_runs_on_a_data_by_fsdp_mesh():
    result = train_step.bench_jax("jax", batch_size=1, steps=1, tiny=True, remat=False, devices=4, fsdp=2)
    assert result["devices"] == 4 and result["mesh"] == {"data": 2, "fsdp": 2}
    assert result["batch"] == 4 and result["batch_per_device"] == 1
    assert len(result["peak_memory_gib_per_device"]) == 4 and result["samples_per_s"] > 0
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
