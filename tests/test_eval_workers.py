"""eval/workers.py: trial slices, task shares, GPU discovery without JAX, merging worker outputs in trial order."""
import json

import numpy as np
import pytest

from eval import workers
from eval.report import append_result


def test_split_trials_covers_every_trial_once():
    for trials, count in [(50, 8), (3, 2), (5, 4), (2, 8), (7, 1)]:
        ranges = workers.split_trials(trials, count)
        assert [t for r in ranges for t in r] == list(range(trials))
        assert all(len(r) > 0 for r in ranges) and len(ranges) <= count
    assert [len(r) for r in workers.split_trials(50, 8)] == [7] * 7 + [1]


def test_gpus_come_from_cuda_visible_devices(monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2,5")
    assert workers.visible_gpus() == ["2", "5"] and workers.device_count("all") == 2
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert workers.device_count("all") == 1 and workers.device_count("3") == 3
    with pytest.raises(ValueError, match="--devices '0': give all or a positive count"):
        workers.device_count("0")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4")
    with pytest.raises(ValueError, match="--devices 2: only 1 GPUs are visible"):
        workers.run_workers([], None, workers.plan_workers(2, 1, ["spatial_00"]))


def test_merge_puts_worker_results_in_trial_order(tmp_path):
    key = "goal_03"
    slices = workers.split_trials(5, 2)  # [0, 1, 2] and [3, 4]
    for index in (1, 0):  # written out of order
        ids = list(slices[index])
        directory = workers.worker_dir(tmp_path, index)
        directory.mkdir(parents=True)
        frames = np.full((len(ids), 2, 2, 3), index, np.uint8)
        np.savez(directory / f"{key}.npz", final_frames=frames, success=np.array([i % 2 == 0 for i in ids]),
                 video=np.zeros((4, min(2, len(ids)), 2, 2, 3), np.uint8))
        append_result(directory, {"suite": "goal", "task_id": 3, "task": "t", "trials": len(ids),
                                  "successes": sum(i % 2 == 0 for i in ids), "trial_ids": ids,
                                  "success_steps": [10 * i for i in ids], "nonfinite_action_trials": [],
                                  "buffer_overflow_trials": ids[-1:] if index else [],
                                  "devices": [f"gpu{index}"], "env_steps": 100 * len(ids),
                                  "seconds": 2.0 + index, "compile_seconds": 1.0})
    row, pictures = workers.merge_task(tmp_path, [0, 1], key)
    assert row["trial_ids"] == [0, 1, 2, 3, 4] and row["success_steps"] == [0, 10, 20, 30, 40]
    assert row["successes"] == 3 and row["success_rate"] == 0.6 and row["devices"] == ["gpu0", "gpu1"]
    assert row["seconds"] == 3.0 and row["env_steps_per_s"] == 500 / 3.0 and row["buffer_overflow_trials"] == [4]
    np.testing.assert_array_equal(pictures["final_frames"][:, 0, 0, 0], [0, 0, 0, 1, 1])
    assert pictures["video"].shape == (4, 4, 2, 2, 3)
    json.dumps(row)
    with pytest.raises(FileNotFoundError, match="worker 2 has no result for goal_03"):
        workers.merge_task(tmp_path, [0, 1, 2], key)


def test_shares_deal_the_tasks_round_robin_on_every_device():
    todo = ["spatial_00", "spatial_01", "spatial_02", "goal_04", "goal_05"]
    plan = workers.plan_workers(2, 2, todo)  # 2 GPUs x 2 processes each
    assert [(w.index, w.device, w.tasks) for w in plan] == [
        (0, 0, ("spatial_00", "spatial_02", "goal_05")), (1, 0, ("spatial_01", "goal_04")),
        (2, 1, ("spatial_00", "spatial_02", "goal_05")), (3, 1, ("spatial_01", "goal_04"))]
    assert workers.workers_of(plan, "goal_04") == [1, 3]  # both trial slices of the task, in device order
    # never more shares than tasks; one share per device keeps the directories of one-process-per-GPU runs
    assert [(w.index, w.tasks) for w in workers.plan_workers(1, 4, todo[:2])] == [(0, ("spatial_00",)),
                                                                                 (1, ("spatial_01",))]
    assert [(w.index, w.device, w.tasks) for w in workers.plan_workers(2, 1, todo)] == [(0, 0, None), (1, 1, None)]
    assert workers.workers_of(workers.plan_workers(2, 1, todo), "goal_04") == [0, 1]
    with pytest.raises(ValueError, match="--workers-per-device must be >= 1, got 0"):
        workers.plan_workers(1, 0, todo)
