"""`python -m train.demo` (the README's `make demo`) end to end, shortened, as a user runs it: a fresh
process, expert demonstrations generated in MJX, training, an MJX evaluation of the tiny policy and of the
shipped checkpoint, the success rates; then the same command again, which resumes every stage instead of
redoing it."""
import json
import os
import re
import subprocess
import sys

from model_helpers import ROOT

# shortened from the demo's defaults (4 expert episodes, 200 steps, 4 trials of 40 control steps; the shipped
# policy: 2 trials at the protocol's 220 steps and 256 px)
ARGS = ["--episodes", "1", "--steps", "10", "--trials", "1", "--max-steps", "4", "--image-size", "32",
        "--shipped-trials", "1", "--shipped-max-steps", "4", "--shipped-image-size", "64", "--no-progress"]


def _demo(workdir) -> subprocess.CompletedProcess:
    # the user's environment: not the test session's 8 fake CPU devices and XLA flags (conftest)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-m", "train.demo", "--workdir", str(workdir), *ARGS], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    return proc


def test_demo_trains_evaluates_and_resumes(tmp_path):
    first = _demo(tmp_path).stdout
    assert f"dataset: wrote 1 expert episodes to {tmp_path / 'data' / 'libero_spatial_no_noops'}" in first, first
    report = json.loads((tmp_path / "data" / "demos_spatial.json").read_text())
    assert report["tasks"]["0"]["successes"] == 1
    losses = re.search(r"training: loss ([\d.]+) -> ([\d.]+)", first)
    assert losses, first
    rates = re.findall(r"success rate ([\d.]+)% \((\d+)/(\d+); spatial: ([\d.]+)%\)", first)
    assert len(rates) == 2 and rates[0][2] == rates[1][2] == "1", first  # the tiny policy, then the shipped one
    run = tmp_path / "run"
    assert (run / "training_curve.png").stat().st_size > 0 and (run / "metrics.jsonl").stat().st_size > 0
    summary = json.loads((run / "eval" / "summary.json").read_text())
    assert summary["trials"] == 1 and summary["successes"] == int(rates[0][1])
    shipped = json.loads((tmp_path / "shipped_eval" / "summary.json").read_text())
    assert shipped["trials"] == 1 and re.search(r"shipped small policy \S+ on LIBERO-Spatial task 0 ", first), first

    # rerun: the dataset is kept, training has nothing left to do, the finished tasks are not rolled out again
    second = _demo(tmp_path).stdout
    assert "(exists)" in second and "training: loss" not in second, second
    assert second.count("1 of 1 tasks already evaluated") == 2, second
    assert f"success rate {rates[0][0]}% ({rates[0][1]}/1" in second, second
