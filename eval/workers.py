"""Evaluation in several worker processes: each GPU takes a slice of every task's trials, and each GPU's tasks may
be shared among several processes.

    python -m eval.main --checkpoint runs/svla --suite all --devices 8     # 50 trials -> 7 worlds per GPU
    python -m eval.main --checkpoint runs/svla --workers-per-device 3     # one GPU, 3 tasks prepared at once

Why processes and not `shard_map` over one jitted program: MJX-warp's batch renderer keeps its render
context (BVHs, output buffers) as state outside XLA, allocated on one device and sized for one program's
worlds, so devices sharing it race (seen on fake CPU devices: a few wrong pixels per frame) and a second
GPU cannot use it. A process per device gives each its own context, model copy and contact buffer; the
work is embarrassingly parallel. Worker (device d, share s) sees only GPU d (CUDA_VISIBLE_DEVICES), runs
trial slice d of every task in its share (the tasks still to do, dealt round-robin over the shares),
writes <out>/workers/<index>/results.jsonl and <key>.npz, and this module merges them per task in trial
order.

Why several processes on one GPU: one task's evaluation is mostly host work on the GPU machine (building the
scene's render context, tracing and compiling its program: 77 s of compiling against 12 s of rollout for
50 worlds of LIBERO-Spatial on an H100, and even from the compile cache 82 s for the process against those
12 s; docs/BENCHMARKS.md), and a process's tasks run one after the other.
Processes sharing a GPU prepare their tasks side by side; the GPU interleaves their rollouts. Each holds its
own copy of the policy's weights on the GPU.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import subprocess
import sys
import threading

import numpy as np

WORKERS_DIR = "workers"


def visible_gpus() -> list[str]:
    """The GPU ids this process may use, without starting JAX (which would claim their memory)."""
    listed = os.environ.get("CUDA_VISIBLE_DEVICES")
    if listed is not None:
        return [d for d in listed.split(",") if d.strip() and d.strip() != "-1"]
    try:
        lines = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=30).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        return []
    return [str(i) for i, line in enumerate(lines) if line.startswith("GPU ")]


def device_count(spec: str) -> int:
    """--devices: 'all' (every visible GPU, 1 without GPUs) or a positive count."""
    if spec == "all":
        return max(1, len(visible_gpus()))
    if not spec.isdigit() or int(spec) < 1:
        raise ValueError(f"--devices {spec!r}: give all or a positive count")
    return int(spec)


def split_trials(trials: int, workers: int) -> list[range]:
    """Contiguous trial ranges, ceil(trials / workers) each (the last may be shorter; none empty)."""
    per = -(-trials // workers)
    return [range(start, min(start + per, trials)) for start in range(0, trials, per)]


def worker_dir(out: pathlib.Path, index: int) -> pathlib.Path:
    return out / WORKERS_DIR / str(index)


@dataclasses.dataclass(frozen=True)
class Worker:
    index: int  # its directory, worker_dir(out, index)
    device: int  # the visible GPU it runs on, and so its trial slice (split_trials(trials, devices)[device])
    tasks: tuple[str, ...] | None  # the task keys (eval.report.task_key) it runs; None: all of them


def plan_workers(devices: int, per_device: int, todo: list[str]) -> list[Worker]:
    """`devices` x shares workers, shares = min(per_device, len(todo)): share s of each device runs todo[s::shares].
    With one share per device, worker i is device i with every task (the directories of earlier runs)."""
    if per_device < 1:
        raise ValueError(f"--workers-per-device must be >= 1, got {per_device}")
    shares = max(1, min(per_device, len(todo)))
    return [Worker(device * shares + share, device, tuple(todo[share::shares]) if shares > 1 else None)
            for device in range(devices) for share in range(shares)]


def workers_of(workers: list[Worker], key: str) -> list[int]:
    """The indices of the workers that ran task `key`, in device (so trial) order."""
    return [w.index for w in sorted(workers, key=lambda w: w.device) if w.tasks is None or key in w.tasks]


def run_workers(argv: list[str], out: pathlib.Path, workers: list[Worker]) -> int:
    """Starts the workers (`python -m eval.main ARGV --worker d/devices [--worker-tasks K,...]`), each on its
    device's GPU where there are GPUs, relays their output prefixed by the worker, and returns 0 or the first
    failing worker's exit status."""
    gpus = visible_gpus()
    devices = len({w.device for w in workers})
    if gpus and devices > len(gpus):
        raise ValueError(f"--devices {devices}: only {len(gpus)} GPUs are visible ({','.join(gpus)})")
    processes = []
    for worker in workers:
        env = dict(os.environ)
        if gpus:
            env["CUDA_VISIBLE_DEVICES"] = gpus[worker.device]
        command = [sys.executable, "-m", "eval.main", *argv, "--worker", f"{worker.device}/{devices}",
                   "--out", str(worker_dir(out, worker.index)), "--no-progress"]
        if worker.tasks is not None:
            command += ["--worker-tasks", ",".join(worker.tasks)]
        processes.append(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                          text=True, bufsize=1))
    count = len(workers)

    def relay(index, process):
        for line in process.stdout:
            print(f"[worker {index}/{count}] {line}", end="", flush=True)

    threads = [threading.Thread(target=relay, args=(i, p), daemon=True) for i, p in enumerate(processes)]
    for thread in threads:
        thread.start()
    codes = [p.wait() for p in processes]
    for thread in threads:
        thread.join()
    return next((code for code in codes if code != 0), 0)


def merge_task(out: pathlib.Path, indices: list[int], key: str) -> tuple[dict, dict]:
    """The merged result row and picture arrays of task `key` from the outputs of the workers `indices` (trial
    order)."""
    from eval.report import read_results

    rows, arrays = [], []
    for index in indices:
        directory = worker_dir(out, index)
        done = read_results(directory)
        if key not in done or not (directory / f"{key}.npz").is_file():
            raise FileNotFoundError(f"worker {index} has no result for {key} in {directory}")
        rows.append(done[key])
        with np.load(directory / f"{key}.npz") as stored:
            arrays.append({name: stored[name] for name in stored.files})
    order = np.argsort([row["trial_ids"][0] for row in rows])
    rows, arrays = [rows[i] for i in order], [arrays[i] for i in order]
    merged = dict(rows[0])
    for field in ("trial_ids", "success_steps", "nonfinite_action_trials", "buffer_overflow_trials", "devices"):
        merged[field] = [value for row in rows for value in row.get(field, [])]  # older rows lack the overflow one
    merged["trials"] = sum(row["trials"] for row in rows)
    merged["successes"] = sum(row["successes"] for row in rows)
    merged["success_rate"] = merged["successes"] / merged["trials"]
    merged["env_steps"] = sum(row["env_steps"] for row in rows)
    # the workers run side by side: wall time is the slowest one's
    merged["seconds"] = max(row["seconds"] for row in rows)
    merged["compile_seconds"] = max(row["compile_seconds"] for row in rows)
    merged["env_steps_per_s"] = merged["env_steps"] / merged["seconds"]
    merged["workers"] = len(indices)
    pictures = {"final_frames": np.concatenate([a["final_frames"] for a in arrays]),
                "success": np.concatenate([a["success"] for a in arrays]),
                "video": np.concatenate([a["video"] for a in arrays], axis=1)}
    return merged, pictures
