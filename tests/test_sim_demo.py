"""`python -m train.demo` (the README's `make demo`) end to end, shortened, as a user runs it: a fresh
process, generated data, training, an MJX evaluation, the success rate; then the same command again,
which resumes every stage instead of redoing it."""
import json
import os
import re
import subprocess
import sys

from model_helpers import ROOT

# shortened from the demo's defaults (8 episodes, 200 steps, 4 trials of 40 control steps)
ARGS = ["--episodes", "2", "--steps", "20", "--trials", "2", "--max-steps", "6", "--image-size", "56",
        "--no-progress"]


def _demo(workdir) -> subprocess.CompletedProcess:
    # the user's environment: not the test session's 8 fake CPU devices and XLA flags (conftest)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-m", "train.demo", "--workdir", str(workdir), *ARGS], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    return proc


def test_demo_trains_evaluates_and_resumes(tmp_path):
    first = _demo(tmp_path).stdout
    assert f"dataset: wrote 2 episodes to {tmp_path / 'data' / 'libero_spatial_no_noops'}" in first
    losses = re.search(r"training: loss ([\d.]+) -> ([\d.]+)", first)
    assert losses, first
    rate = re.search(r"success rate ([\d.]+)% \((\d+)/(\d+); spatial: ([\d.]+)%\)", first)
    assert rate and rate.group(3) == "2", first
    run = tmp_path / "run"
    assert (run / "training_curve.png").stat().st_size > 0 and (run / "metrics.jsonl").stat().st_size > 0
    summary = json.loads((run / "eval" / "summary.json").read_text())
    assert summary["trials"] == 2 and summary["successes"] == int(rate.group(2))
    assert abs(100 * summary["success_rate"] - float(rate.group(1))) < 0.05

    # rerun: the dataset is kept, training has nothing left to do, the finished task is not rolled out again
    second = _demo(tmp_path).stdout
    assert "(exists)" in second and "training: loss" not in second, second
    assert "resuming in" in second and "1 of 1 tasks already evaluated" in second, second
    assert f"success rate {rate.group(1)}% ({rate.group(2)}/2" in second, second
