"""Evaluation during training (train/evaluation.py): the tiny config trained a few steps with config.eval on,
its parameters rolled out in MJX LIBERO worlds in the training process, each evaluation logged beside the loss."""
import json
import re

import pytest

from svla_jax.config_loader import ConfigError, load_config
from svla_jax.data.synthetic import synthetic_episodes
from svla_jax.data.write import write_dataset
from train import loop
from train.evaluation import EvalSchedule

from model_helpers import config_path

pytestmark = pytest.mark.xdist_group("sim_memory")


def test_training_evaluates_its_parameters_in_mjx_and_logs_the_success(tmp_path):
    write_dataset(synthetic_episodes(seed=8, num_episodes=2, steps=(8, 10), image_size=64), tmp_path / "data",
                  "suite_a", episodes_per_shard=2)
    overrides = {"data.data_dir": str(tmp_path / "data"), "data.datasets": "suite_a", "data.num_workers": 1,
                 "data.stats_cache_dir": str(tmp_path / "cache"), "mesh.data": 1, "mesh.fsdp": 1,
                 "train.num_steps": 4, "checkpoint.every_steps": 1000, "eval.every_steps": 2, "eval.tasks": "0,1",
                 "eval.trials": 2, "eval.max_steps": 4, "eval.image_size": 32}
    config = load_config(config_path("semanticvla"), [f"{k}={v}" for k, v in overrides.items()])
    messages = []
    loop.train(config, tmp_path / "run", progress=False, report=messages.append)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "success_rate" in r]
    assert [r["step"] for r in evals] == [1, 3], rows  # after 2 and after 4 steps (the step index of the last batch)
    for record in evals:
        assert set(record) >= {"success/spatial_00", "success/spatial_01", "eval_seconds"}
        assert 0.0 <= record["success_rate"] <= 1.0
        assert record["success_rate"] == (record["success/spatial_00"] + record["success/spatial_01"]) / 2
    # both tasks in one program, compiled once, before the first step
    compiled = [m for m in messages if m.startswith("evaluation during training:")]
    assert len(compiled) == 1 and "tasks [0, 1], 2 trials each, in 1 program(s)" in compiled[0], messages
    compile_seconds = float(re.search(r"compiled in (\d+) s", compiled[0]).group(1))
    assert max(r["eval_seconds"] for r in evals) < max(compile_seconds, 1.0), (evals, compile_seconds)
    assert sum(m.startswith("step ") and "success" in m for m in messages) == 2, messages
    assert (tmp_path / "run" / "training_curve.png").stat().st_size > 0
    assert len([r for r in rows if "loss" in r]) == 4


def test_bad_eval_settings_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown eval config key\(s\) \['every'\]"):
        EvalSchedule.from_config({"eval": {"every": 3}})
    with pytest.raises(ConfigError, match="eval.every_steps must be >= 0"):
        EvalSchedule.from_config({"eval": {"every_steps": -1}})
    assert not EvalSchedule.from_config({}).due(10, 10)
    # a setting the simulator refuses fails before the first step, naming it
    write_dataset(synthetic_episodes(seed=9, num_episodes=1, steps=(6, 7), image_size=64), tmp_path / "data",
                  "suite_a", episodes_per_shard=1)
    overrides = {"data.data_dir": str(tmp_path / "data"), "data.datasets": "suite_a", "data.num_workers": 1,
                 "data.stats_cache_dir": str(tmp_path / "cache"), "mesh.data": 1, "mesh.fsdp": 1,
                 "train.num_steps": 2, "eval.every_steps": 1, "eval.tasks": "0", "eval.trials": 51}
    config = load_config(config_path("semanticvla"), [f"{k}={v}" for k, v in overrides.items()])
    with pytest.raises(ConfigError, match="config.eval: --trials 51 exceeds the 50 packaged initial states"):
        loop.train(config, tmp_path / "run", progress=False, report=lambda m: None)
    assert not (tmp_path / "run" / "metrics.jsonl").exists()  # no step was taken, no log opened
