"""Evaluation over several GPUs: one worker process per device, each running its slice of every task's trials.

    python -m eval.main --checkpoint runs/svla --suite all --devices 8     # 50 trials -> 7 worlds per GPU

Why processes and not `shard_map` over one jitted program: MJX-warp's batch renderer keeps its render
context (BVHs, output buffers) as state outside XLA, allocated on one device and sized for one program's
worlds, so devices sharing it race (seen on fake CPU devices: a few wrong pixels per frame) and a second
GPU cannot use it. A process per device gives each its own context, model copy and contact buffer; the
work is embarrassingly parallel. Worker i sees only GPU i (CUDA_VISIBLE_DEVICES), writes
<out>/workers/<i>/results.jsonl and <key>.npz, and this module merges them per task in trial order.
"""
from __future__ import annotations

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


def run_workers(argv: list[str], out: pathlib.Path, count: int) -> int:
    """Starts `count` workers (`python -m eval.main ARGV --worker i/count`), one per GPU where there are GPUs,
    relays their output prefixed by the worker, and returns 0 or the first failing worker's exit status."""
    gpus = visible_gpus()
    if gpus and count > len(gpus):
        raise ValueError(f"--devices {count}: only {len(gpus)} GPUs are visible ({','.join(gpus)})")
    processes = []
    for index in range(count):
        env = dict(os.environ)
        if gpus:
            env["CUDA_VISIBLE_DEVICES"] = gpus[index]
        command = [sys.executable, "-m", "eval.main", *argv, "--worker", f"{index}/{count}",
                   "--out", str(worker_dir(out, index)), "--no-progress"]
        processes.append(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                          text=True, bufsize=1))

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


def merge_task(out: pathlib.Path, count: int, key: str) -> tuple[dict, dict]:
    """The merged result row and picture arrays of task `key` from the workers' outputs (trial order)."""
    from eval.report import read_results

    rows, arrays = [], []
    for index in range(count):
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
    merged["workers"] = count
    pictures = {"final_frames": np.concatenate([a["final_frames"] for a in arrays]),
                "success": np.concatenate([a["success"] for a in arrays]),
                "video": np.concatenate([a["video"] for a in arrays], axis=1)}
    return merged, pictures
