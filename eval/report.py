"""Evaluation results on disk: one JSON line per finished task (the resume point), a summary, pictures.

    <out>/results.jsonl        one line per task as it finishes; a rerun with the same --out skips those tasks
    <out>/summary.json         per-suite and overall success rates, what was evaluated, speed
    <out>/success_rates.png    bar chart of the per-task success rates
    <out>/<suite>_<task>.png   the final agentview frame of every trial, green border = success, red = failure
    <out>/<suite>_<task>.gif   the first trials' agentview at every policy query
"""
from __future__ import annotations

import json
import pathlib
from typing import Iterable

import numpy as np

RESULTS_FILE = "results.jsonl"
SUMMARY_FILE = "summary.json"


def task_key(suite: str, task_id: int) -> str:
    return f"{suite}_{task_id:02d}"


def read_results(out: pathlib.Path) -> dict[str, dict]:
    """{task key: its result line} of the tasks already finished in `out` (a torn last line is ignored)."""
    path = out / RESULTS_FILE
    done = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except ValueError:
                continue  # a line cut off when the previous run was killed: that task runs again
            done[task_key(row["suite"], row["task_id"])] = row
    return done


def append_result(out: pathlib.Path, row: dict) -> None:
    with open(out / RESULTS_FILE, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()


def summarize(rows: Iterable[dict], meta: dict) -> dict:
    rows = sorted(rows, key=lambda r: (r["suite"], r["task_id"]))
    suites = {}
    for row in rows:
        s = suites.setdefault(row["suite"], {"trials": 0, "successes": 0, "tasks": 0})
        s["trials"] += row["trials"]
        s["successes"] += row["successes"]
        s["tasks"] += 1
    for s in suites.values():
        s["success_rate"] = s["successes"] / max(s["trials"], 1)
    trials = sum(r["trials"] for r in rows)
    successes = sum(r["successes"] for r in rows)
    steps = sum(r["env_steps"] for r in rows)
    seconds = sum(r["seconds"] for r in rows)
    return {**meta, "success_rate": successes / max(trials, 1), "trials": trials, "successes": successes,
            "suites": suites, "tasks": [{k: r[k] for k in ("suite", "task_id", "task", "success_rate", "trials")}
                                        for r in rows],
            "env_steps": steps, "rollout_seconds": seconds, "env_steps_per_s": steps / seconds if seconds else None}


def write_summary(out: pathlib.Path, summary: dict) -> pathlib.Path:
    path = out / SUMMARY_FILE
    path.write_text(json.dumps(summary, indent=1) + "\n")
    return path


def plot_success_rates(out: pathlib.Path, rows: list[dict]) -> pathlib.Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(rows, key=lambda r: (r["suite"], r["task_id"]))
    labels = [f"{r['suite']}/{r['task_id']}" for r in rows]
    rates = [100.0 * r["success_rate"] for r in rows]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.45 * len(rows) + 1.5), 3.2), dpi=120)
    ax.bar(range(len(rows)), rates, color="#3a7bd5")
    ax.set_xticks(range(len(rows)), labels, rotation=60, ha="right", fontsize=7)
    ax.set_ylim(0, 100)
    ax.set_ylabel("success rate (%)")
    total = sum(r["successes"] for r in rows) / max(sum(r["trials"] for r in rows), 1)
    ax.set_title(f"LIBERO success: {100 * total:.1f}% over {sum(r['trials'] for r in rows)} trials", fontsize=9)
    fig.tight_layout()
    path = out / "success_rates.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def frame_grid(frames: np.ndarray, success: np.ndarray, columns: int = 10, border: int = 3) -> np.ndarray:
    """uint8 [N, H, W, 3] + bool [N] -> one uint8 image: a grid with a green (success) / red border each."""
    n, h, w, _ = frames.shape
    columns = max(1, min(columns, n))
    rows = -(-n // columns)
    cell_h, cell_w = h + 2 * border, w + 2 * border
    grid = np.full((rows * cell_h, columns * cell_w, 3), 255, np.uint8)
    for i in range(n):
        r, c = divmod(i, columns)
        cell = grid[r * cell_h:(r + 1) * cell_h, c * cell_w:(c + 1) * cell_w]
        cell[:] = (40, 170, 60) if success[i] else (200, 40, 40)
        cell[border:border + h, border:border + w] = frames[i]
    return grid


def save_task_pictures(out: pathlib.Path, key: str, final_frames: np.ndarray, success: np.ndarray,
                       video: np.ndarray) -> list[pathlib.Path]:
    """The frame grid PNG and, when video frames were kept, a GIF of the first trials side by side."""
    import imageio.v3 as iio

    paths = [out / f"{key}.png"]
    iio.imwrite(paths[0], frame_grid(final_frames, success))
    if video.size:
        side_by_side = np.concatenate(list(np.moveaxis(video, 1, 0)), axis=2)  # [queries, H, n * W, 3]
        paths.append(out / f"{key}.gif")
        iio.imwrite(paths[1], side_by_side, duration=200, loop=0)
    return paths
