"""The training loop on a generated dataset: convergence and logs; SIGKILL + resume equals a straight run;
a corrupt checkpoint falls back to the previous one; a NaN loss stops the run naming the step."""
import json
import os
import pathlib
import signal
import subprocess
import sys

import flax.traverse_util as traverse_util
import jax
import numpy as np
import pytest

from svla_jax.config_loader import load_config
from svla_jax.data.synthetic import synthetic_episodes
from svla_jax.data.write import write_dataset
from train import loop
from train.metrics_log import read_metrics

from model_helpers import ROOT, config_path


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_data")
    # Few, short episodes: a dataset the tiny model can fit within 200 steps.
    write_dataset(synthetic_episodes(seed=5, num_episodes=2, steps=(10, 14), image_size=64), root, "suite_a",
                  episodes_per_shard=2)
    return root


def _overrides(data_dir, cache, **extra):
    values = {"data.data_dir": str(data_dir), "data.datasets": "suite_a", "data.stats_cache_dir": str(cache),
              "data.num_workers": 1, "mesh.data": 1, "mesh.fsdp": 1, **extra}
    return [f"{k}={v}" for k, v in values.items()]


def _config(data_dir, cache, **extra):
    return load_config(config_path("semanticvla"), _overrides(data_dir, cache, **extra))


def test_tiny_config_converges_and_logs(data_dir, tmp_path):
    workdir = tmp_path / "run"
    config = _config(data_dir, tmp_path / "cache", **{"checkpoint.every_steps": 100})
    result = loop.train(config, workdir, progress=False, report=lambda m: None)
    assert len(result.losses) == 200
    initial, final = result.losses[0], float(np.mean(result.losses[-10:]))
    assert final < 0.5 * initial, (initial, final)
    records = read_metrics(workdir / "metrics.jsonl")
    assert [r["step"] for r in records] == list(range(200))
    assert {"loss", "learning_rate", "grad_norm", "samples_per_s"} <= set(records[0])
    assert records[0]["learning_rate"] == 0.0 and records[10]["learning_rate"] == pytest.approx(1e-3, rel=1e-4)
    assert (workdir / "training_curve.png").stat().st_size > 1000
    assert list((workdir / "tensorboard").glob("events.out.tfevents.*"))
    step_dir = workdir / "checkpoints" / "200"
    assert {p.name for p in step_dir.iterdir()} >= {"train_state", "params", "assets"}
    assert {"dataset_statistics.json", "config.json", "llm_tokenizer", "text_tokenizer"} <= \
        {p.name for p in (step_dir / "assets").iterdir()}


KILL_SCRIPT = """
import os, signal, sys
sys.path.insert(0, {tests!r})
import conftest  # same XLA flags and compile cache as the test process
from svla_jax.config_loader import load_config
from train import loop
config = load_config({config!r}, {overrides!r})
def kill(step, metrics):
    if step == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # no clean-up: an async save may be half written
loop.train(config, {workdir!r}, callbacks=[kill], progress=False)
"""


def _params(state):
    return traverse_util.flatten_dict(jax.device_get(state.trainable))


@pytest.fixture(scope="module")
def straight_and_resumed(data_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    extra = {"train.num_steps": 6, "checkpoint.every_steps": 1, "checkpoint.keep_last": 10}
    straight = loop.train(_config(data_dir, root / "cache", **extra), root / "straight", progress=False)
    script = KILL_SCRIPT.format(tests=str(ROOT / "tests"), config=config_path("semanticvla"),
                                overrides=_overrides(data_dir, root / "cache", **extra), workdir=str(root / "killed"))
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    messages = []
    resumed = loop.train(_config(data_dir, root / "cache", **extra), root / "killed", progress=False,
                         report=messages.append)
    return root, straight, resumed, messages, extra


def test_sigkill_then_resume_equals_straight_run(straight_and_resumed):
    root, straight, resumed, messages, _ = straight_and_resumed
    assert 1 <= resumed.start_step <= 3 and any("resuming from checkpoint step" in m for m in messages)
    a, b = _params(straight.state), _params(resumed.state)
    assert a.keys() == b.keys()
    for path in a:
        np.testing.assert_allclose(b[path], a[path], atol=1e-6, rtol=0, err_msg="/".join(path))
    curve = lambda name: [r["loss"] for r in read_metrics(root / name / "metrics.jsonl")]
    np.testing.assert_allclose(curve("killed"), curve("straight"), atol=1e-6, rtol=0)


def test_corrupt_checkpoint_falls_back_to_the_previous(straight_and_resumed, data_dir):
    root, straight, _, _, extra = straight_and_resumed
    workdir = root / "straight"
    arrays = [p for p in (workdir / "checkpoints" / "6" / "train_state").rglob("*") if p.is_file()
              and p.stat().st_size > 0 and not p.name.startswith(("_", "."))]
    assert arrays
    for path in arrays:  # truncate the array data of the latest checkpoint
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    (workdir / "checkpoints" / "7.orbax-checkpoint-tmp-123").mkdir()  # a save that never finished
    messages = []
    result = loop.train(_config(data_dir, root / "cache", **extra), workdir, progress=False, report=messages.append)
    assert any("checkpoint step 6" in m and "corrupt" in m for m in messages), messages
    assert any("partial" in m and "7.orbax-checkpoint-tmp-123" in m for m in messages), messages
    assert result.start_step == 5 and (workdir / "checkpoints" / "6.corrupt").is_dir()
    a, b = _params(straight.state), _params(result.state)
    for path in a:  # step 6 redone from checkpoint 5 gives the same parameters again
        np.testing.assert_allclose(b[path], a[path], atol=1e-6, rtol=0, err_msg="/".join(path))


def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(data_dir, tmp_path):
    config = _config(data_dir, tmp_path / "cache", **{"train.num_steps": 6, "checkpoint.every_steps": 1})
    from svla_jax.data.config import DataConfig  # noqa: F401  (the pipeline's config type)
    from svla_jax.data.pipeline import DataPipeline

    pipeline = DataPipeline(loop.data_config(config))

    def batches(start):
        for step in range(start, 10**6):
            batch = pipeline.batch(step)
            if step == 4:
                batch["proprio"] = np.full_like(batch["proprio"], np.nan)
            yield batch

    with pytest.raises(loop.NonFiniteLossError, match="at step 4") as info:
        loop.train(config, tmp_path / "run", batches=batches, progress=False)
    assert "step 4 in" in str(info.value)  # names the last good checkpoint (after 4 steps)
    steps = sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == 4
    messages = []
    resumed = loop.train(config, tmp_path / "run",
                         batches=lambda start: iter([pipeline.batch(s) for s in range(start, 6)]), progress=False,
                         report=messages.append)
    assert resumed.start_step == 4 and all(np.isfinite(resumed.losses)), "\n".join(messages)
    pipeline.close()
