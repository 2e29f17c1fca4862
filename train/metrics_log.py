"""Training logs: a progress bar, <workdir>/metrics.jsonl, TensorBoard events, and training_curve.png.

metrics.jsonl: one JSON object per logged step: {"step": s, "loss", "learning_rate", "grad_norm",
"samples_per_s", "input_wait", "time"} where `step` is the index of the batch the loss was computed on (0-based,
before update s) and `input_wait` the fraction of the wall time since the previous line that the loop spent
waiting for batches (near 1: the data pipeline, not the device, sets the pace). Resuming from step r drops the lines with step >= r first, so the file keeps one
continuous curve. Evaluations during training (train/evaluation.py) add lines {"step", "success_rate",
"success/<suite>_<task>", "eval_seconds", "time"} without a loss. TensorBoard scalars go to
<workdir>/tensorboard (purged from step r on resume).
Only process 0 writes.
"""
from __future__ import annotations

import json
import math
import pathlib
import time

import jax

METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "training_curve.png"


class MetricsLogger:
    def __init__(self, workdir: str | pathlib.Path, start_step: int, num_steps: int, batch_size: int,
                 log_every: int = 1, progress: bool = True):
        self.workdir = pathlib.Path(workdir)
        self.path = self.workdir / METRICS_FILE
        self.start_step, self.num_steps, self.batch_size = start_step, num_steps, batch_size
        self.log_every = max(1, int(log_every))
        self.active = jax.process_index() == 0
        self._last_time, self._last_step = time.time(), start_step
        self._input_wait = 0.0
        self._bar = self._writer = None
        if not self.active:
            return
        self.workdir.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line)["step"] < start_step]
            self.path.write_text("".join(line + "\n" for line in kept))
        self._file = self.path.open("a")
        from tensorboardX import SummaryWriter

        self._writer = SummaryWriter(str(self.workdir / "tensorboard"), purge_step=start_step or None)
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=num_steps, initial=start_step, unit="step", dynamic_ncols=True)

    def add_input_wait(self, seconds: float) -> None:
        """Time the loop spent blocked on the next batch (reported per logged line as a fraction)."""
        self._input_wait += seconds

    def log(self, step: int, metrics: dict) -> None:
        """`metrics` of the update on batch `step` (host floats)."""
        if not self.active:
            return
        now = time.time()
        done = step + 1 - self._last_step
        if (step + 1) % self.log_every and step + 1 != self.num_steps:
            if self._bar is not None:
                self._bar.update(1)
            return
        elapsed = max(now - self._last_time, 1e-9)
        rate = done * self.batch_size / elapsed
        record = {"step": step, **{k: float(v) for k, v in metrics.items()}, "samples_per_s": round(rate, 3),
                  "input_wait": round(min(1.0, self._input_wait / elapsed), 3), "time": round(now, 3)}
        self._last_time, self._last_step, self._input_wait = now, step + 1, 0.0
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        for key, value in record.items():
            if key not in ("step", "time"):
                self._writer.add_scalar(f"train/{key}", value, step)
        if self._bar is not None:
            self._bar.set_postfix(loss=f"{record['loss']:.4f}", lr=f"{record['learning_rate']:.2e}",
                                  samples_s=f"{rate:.1f}", refresh=False)
            self._bar.update(1)

    def log_eval(self, record: dict) -> None:
        """An evaluation's line (train/evaluation.py): metrics.jsonl and TensorBoard's eval/ scalars."""
        if not self.active:
            return
        record = {**record, "time": round(time.time(), 3)}
        # the next training line's pace counts from here, not across the evaluation
        self._last_time, self._input_wait = time.time(), 0.0
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        for key, value in record.items():
            if key not in ("step", "time"):
                self._writer.add_scalar(f"eval/{key}", value, record["step"])

    def close(self) -> pathlib.Path | None:
        """Flushes everything and draws training_curve.png from metrics.jsonl; returns its path."""
        if not self.active:
            return None
        if self._bar is not None:
            self._bar.close()
        self._writer.close()
        self._file.close()
        return plot_curve(self.path, self.workdir / CURVE_FILE)


def read_metrics(path: str | pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line.strip()]


def plot_curve(metrics_path: str | pathlib.Path, out: str | pathlib.Path) -> pathlib.Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_path)
    records = [r for r in rows if "loss" in r and math.isfinite(r["loss"])]
    evals = [r for r in rows if "success_rate" in r]
    if not records:
        return None
    steps = [r["step"] for r in records]
    fig, axes = plt.subplots(3 if evals else 2, 1, figsize=(7, 8.5 if evals else 6), sharex=True)
    ax_loss, ax_lr = axes[0], axes[1]
    ax_loss.plot(steps, [r["loss"] for r in records])
    ax_loss.set_ylabel("L1 loss")
    ax_loss.set_yscale("log")
    ax_loss.grid(alpha=0.3)
    ax_lr.plot(steps, [r["learning_rate"] for r in records], color="tab:orange")
    ax_lr.set_ylabel("learning rate")
    ax_lr.grid(alpha=0.3)
    if evals:  # the evaluations during training: mean and per-task success against the step
        ax_success = axes[2]
        eval_steps = [r["step"] for r in evals]
        for key in sorted({k for r in evals for k in r if k.startswith("success/")}):
            ax_success.plot(eval_steps, [100 * r.get(key, math.nan) for r in evals], lw=0.8, alpha=0.5)
        ax_success.plot(eval_steps, [100 * r["success_rate"] for r in evals], "o-", color="black", label="mean")
        ax_success.set_ylabel("success (%)")
        ax_success.set_ylim(-3, 103)
        ax_success.legend(loc="upper left", frameon=False)
        ax_success.grid(alpha=0.3)
    axes[-1].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return pathlib.Path(out)
