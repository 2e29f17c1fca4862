"""The training loop on a generated dataset: convergence and logs; SIGKILL + resume and SIGTERM + resume
equal a straight run; a corrupt checkpoint falls back to the previous one; a NaN loss stops the run naming
the step."""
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


@pytest.fixture(scope="module")
def long_run(data_dir, tmp_path_factory):
    """The tiny config for up to 200 steps, stopped once the mean of the last 5 losses is below half the first;
    also keeps the trainable params after 6 steps (the straight run of the SIGKILL test)."""
    root = tmp_path_factory.mktemp("long")
    config = _config(data_dir, root / "cache", **{"checkpoint.every_steps": 1000})
    losses, after6 = [], {}

    def watch(step, state, metrics):
        losses.append(metrics["loss"])
        if step == 6:
            after6.update(_params(state))
        return step > 6 and np.mean(losses[-5:]) < 0.5 * losses[0]

    result = loop.train(config, root / "run", callbacks=[watch], progress=False, report=lambda m: None)
    return root / "run", result, after6


def test_tiny_config_loss_halves_within_200_steps_and_logs(long_run):
    workdir, result, _ = long_run
    steps = len(result.losses)
    assert steps < 200 and np.mean(result.losses[-5:]) < 0.5 * result.losses[0], result.losses[::10]
    records = read_metrics(workdir / "metrics.jsonl")
    assert [r["step"] for r in records] == list(range(steps))
    assert {"loss", "learning_rate", "grad_norm", "samples_per_s"} <= set(records[0])
    assert records[0]["learning_rate"] == 0.0 and records[10]["learning_rate"] == pytest.approx(1e-3, rel=1e-4)
    assert (workdir / "training_curve.png").stat().st_size > 1000
    assert list((workdir / "tensorboard").glob("events.out.tfevents.*"))
    step_dir = workdir / "checkpoints" / str(steps)  # saved where the run stopped
    assert {p.name for p in step_dir.iterdir()} >= {"train_state", "params", "assets"}
    assert {"dataset_statistics.json", "config.json", "llm_tokenizer", "text_tokenizer"} <= \
        {p.name for p in (step_dir / "assets").iterdir()}


KILL_SCRIPT = """
import functools, os, signal, sys
sys.path.insert(0, {tests!r})
import conftest  # same XLA flags and compile cache as the test process
from train import loop, main
def kill(step, state, metrics):
    if step == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # no clean-up: the async save of step 3 may be half written
loop.train = functools.partial(loop.train, callbacks=[kill])
sys.exit(main.main({argv!r}))  # the CLI, as a user runs it
"""


def _params(state):
    return {k: np.asarray(v) for k, v in traverse_util.flatten_dict(jax.device_get(state.trainable)).items()}


def _assert_params_equal(state, expected):
    """state's trainable parameters are those of `expected` (a _params dict), equal within 1e-6."""
    params = _params(state)
    assert params.keys() == expected.keys()
    for path, value in expected.items():
        np.testing.assert_allclose(params[path], value, atol=1e-6, rtol=0, err_msg="/".join(path))


def _run_cli(script: str, workdir, overrides) -> subprocess.CompletedProcess:
    """`script` (a template over {tests} and {argv}, ending in main.main(argv)) run in a fresh process:
    python -m train.main's argv for the tiny config with `overrides`, in `workdir`."""
    argv = ["--config", config_path("semanticvla"), "--workdir", str(workdir), "--no_progress"] + \
        [f"--config.{o}" for o in overrides]
    return subprocess.run([sys.executable, "-c", script.format(tests=str(ROOT / "tests"), argv=argv)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def killed_and_resumed(data_dir, long_run, tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    extra = {"train.num_steps": 6, "checkpoint.every_steps": 1, "checkpoint.keep_last": 10}
    overrides = _overrides(data_dir, long_run[0].parent / "cache", **extra)
    proc = _run_cli(KILL_SCRIPT, root / "killed", overrides)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    messages = []
    config = load_config(config_path("semanticvla"), overrides)
    resumed = loop.train(config, root / "killed", progress=False, report=messages.append)
    return root / "killed", config, resumed, messages


def test_sigkill_then_resume_equals_straight_run(long_run, killed_and_resumed):
    straight_dir, _, straight_params = long_run
    workdir, _, resumed, messages = killed_and_resumed
    assert 1 <= resumed.start_step <= 3 and any("resuming from checkpoint step" in m for m in messages)
    _assert_params_equal(resumed.state, straight_params)
    curve = lambda d: [r["loss"] for r in read_metrics(d / "metrics.jsonl")][:6]
    np.testing.assert_allclose(curve(workdir), curve(straight_dir), atol=1e-6, rtol=0)


def test_corrupt_checkpoint_falls_back_to_the_previous(long_run, killed_and_resumed):
    _, _, straight_params = long_run
    workdir, config, _, _ = killed_and_resumed
    arrays = [p for p in (workdir / "checkpoints" / "6" / "train_state").rglob("*") if p.is_file()
              and p.stat().st_size > 0 and not p.name.startswith(("_", "."))]
    assert arrays
    for path in arrays:  # truncate the array data of the latest checkpoint
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    (workdir / "checkpoints" / "7.orbax-checkpoint-tmp-123").mkdir()  # a save that never finished
    messages = []
    result = loop.train(config, workdir, progress=False, report=messages.append)
    assert any("checkpoint step 6" in m and "corrupt" in m for m in messages), messages
    assert any("partial" in m and "7.orbax-checkpoint-tmp-123" in m for m in messages), messages
    assert result.start_step == 5 and (workdir / "checkpoints" / "6.corrupt").is_dir()
    _assert_params_equal(result.state, straight_params)  # step 6 redone from checkpoint 5: the same params again


TERM_SCRIPT = """
import os, signal, sys
sys.path.insert(0, {tests!r})
import conftest  # same XLA flags and compile cache as the test process
import svla_jax.data.placement as placement
from train import main
place, calls = placement.place_on_mesh, []
def place_and_signal(batch, mesh):
    calls.append(1)
    if len(calls) == 4:  # the batch of step 3: SIGTERM arrives while steps are in flight
        os.kill(os.getpid(), signal.SIGTERM)
    return place(batch, mesh)
placement.place_on_mesh = place_and_signal  # no callbacks: the loop's pipelined path, as a user runs it
sys.exit(main.main({argv!r}))
"""


def test_sigterm_saves_the_step_in_flight_then_resume_equals_straight_run(data_dir, long_run, tmp_path):
    straight_dir, _, straight_params = long_run
    extra = {"train.num_steps": 6, "checkpoint.every_steps": 1000}  # no checkpoint is due before the end
    overrides = _overrides(data_dir, straight_dir.parent / "cache", **extra)
    workdir = tmp_path / "preempted"
    proc = _run_cli(TERM_SCRIPT, workdir, overrides)
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr[-3000:]
    assert "SIGTERM: stopped after step 4, saved as checkpoint 4" in proc.stdout, proc.stdout[-3000:]
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["4"]
    assert [r["step"] for r in read_metrics(workdir / "metrics.jsonl")] == [0, 1, 2, 3]
    messages = []
    resumed = loop.train(load_config(config_path("semanticvla"), overrides), workdir, progress=False,
                         report=messages.append)
    assert resumed.start_step == 4 and resumed.stop_signal is None, messages
    _assert_params_equal(resumed.state, straight_params)


def test_second_ctrl_c_quits_at_once_and_handlers_are_restored():
    from train.stop_request import StopRequest

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    messages = []
    with StopRequest(messages.append) as stop:
        assert not stop.requested(1)
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.requested(2) and stop.signal_name == "SIGINT" and "SIGINT received" in messages[0]
        os.kill(os.getpid(), signal.SIGTERM)  # a later SIGTERM changes nothing
        assert stop.signal_name == "SIGINT" and len(messages) == 1
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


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


def test_nan_found_a_step_late_still_names_its_step_and_saves_nothing_after(data_dir, tmp_path):
    # no callbacks, checkpoints every 3 steps: step 4's metrics are read only after step 5 is dispatched
    config = _config(data_dir, tmp_path / "cache", **{"train.num_steps": 6, "checkpoint.every_steps": 3})
    from svla_jax.data.pipeline import DataPipeline

    pipeline = DataPipeline(loop.data_config(config))
    dispatched = []

    def batches(start):
        for step in range(start, 10**6):
            batch = pipeline.batch(step)
            if step == 4:
                batch["proprio"] = np.full_like(batch["proprio"], np.nan)
            dispatched.append(step)
            yield batch

    with pytest.raises(loop.NonFiniteLossError, match="at step 4") as info:
        loop.train(config, tmp_path / "run", batches=batches, progress=False)
    assert dispatched[-1] == 5  # step 5 ran before step 4's loss was read
    assert "step 3 in" in str(info.value)
    steps = sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [3]  # the end-of-run checkpoint (6) was never written
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [0, 1, 2, 3]  # every finite step logged, in order
    pipeline.close()


def test_cli_reports_a_bad_config_key(tmp_path, capsys):
    from train import main

    code = main.main(["--config", config_path("semanticvla"), "--workdir", str(tmp_path), "--config.train.nope=1"])
    assert code == 2 and "unknown config key 'train.nope'" in capsys.readouterr().err
    code = main.main(["--config", config_path("semanticvla", "tiyn"), "--workdir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and "valid variants: ['', 'small', 'tiny']" in err
    assert "Traceback" not in err
    # values checked where they are used (the mesh, the optimizer) are config errors too
    code = main.main(["--config", config_path("semanticvla"), "--workdir", str(tmp_path), "--config.mesh.fsdp=3"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and "do not split into mesh axes of size 3" in err, err


def test_cli_reports_a_missing_dataset_and_a_missing_init_from(tmp_path, capsys):
    """Input errors found once training starts end with `error: ...` and exit 2, not a traceback."""
    from train import main

    base = ["--config", config_path("semanticvla"), "--workdir", str(tmp_path / "run")]
    code = main.main(base + [f"--config.data.data_dir={tmp_path / 'nodata'}", "--no_progress"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: data directory ") and "set data.data_dir" in err, err
    assert "Traceback" not in err
    setup = loop.build(load_config(config_path("semanticvla")), sharding_mesh())
    with pytest.raises(loop.InitFromError, match=r"config.init_from=.*noport: .* is not a ported checkpoint"):
        loop.load_init_from(str(tmp_path / "noport"), setup, setup.init(jax.random.PRNGKey(0)))


def test_init_from_a_ported_checkpoint(tmp_path):
    from svla_jax.port.checkpoint import save_ported

    config = load_config(config_path("semanticvla"))
    setup = loop.build(config, sharding_mesh())
    state = setup.init(jax.random.PRNGKey(0))
    # a port of the LLM's base weights and of one trainable projector leaf, with recognisable values
    flat = {}
    for half in ("frozen", "trainable"):
        for path, leaf in traverse_util.flatten_dict(jax.device_get(getattr(state, half))).items():
            if path[0] == "llm" and path[-1] != "lora_a" and path[-1] != "lora_b" or path[:2] == ("projector", "fc1"):
                flat["/".join(path)] = np.full(leaf.shape, 0.25, np.float32)
    save_ported(tmp_path / "port", flat, {"format": "test", "lora": None})
    loaded = loop.load_init_from(str(tmp_path / "port"), setup, state)
    for half in ("frozen", "trainable"):
        before = traverse_util.flatten_dict(jax.device_get(getattr(state, half)))
        after = traverse_util.flatten_dict(jax.device_get(getattr(loaded, half)))
        for path, value in after.items():
            expected = 0.25 if "/".join(path) in flat else before[path]
            np.testing.assert_array_equal(np.asarray(value, np.float32), np.broadcast_to(
                np.asarray(expected, np.float32), value.shape), err_msg="/".join(path))
            assert value.dtype == before[path].dtype
    assert any(k.startswith("projector/fc1") for k in flat) and any(k.startswith("llm/layers_0") for k in flat)


def sharding_mesh():
    from svla_jax import sharding

    return sharding.make_mesh({"data": 1, "fsdp": 1})


def test_augmentation_on_the_device_trains_as_on_the_host(data_dir, tmp_path):
    # data.augment_on = "device": the pipeline only decodes, the loop augments each placed batch in JAX; the
    # images differ from OpenCV's by a level here and there (tests/test_data_device_augment.py), the losses barely
    losses = {}
    for where in ("host", "device"):
        config = _config(data_dir, tmp_path / "cache", **{"train.num_steps": 3, "checkpoint.every_steps": 1000,
                                                          "data.augment_on": where})
        losses[where] = loop.train(config, tmp_path / where, progress=False, report=lambda m: None).losses
    assert len(losses["device"]) == 3
    np.testing.assert_allclose(losses["device"], losses["host"], rtol=2e-3)
