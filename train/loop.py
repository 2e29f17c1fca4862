"""The training loop: build (model, mesh, shardings, state), resume or start, step, log, checkpoint.

    result = train(config, workdir)      # config: an ml_collections ConfigDict (configs/*.py)

config fields used (besides config.model, config.prompt_len, config.text_len):
  train.num_steps, accum_steps, seed, frozen_dtype (None: model.dtype), log_every and the optimizer
        fields of svla_jax/optim.py; train.global_batch_size is the global batch B
  data  the data-specific DataConfig fields (data_dir, datasets, weights, augment, tokenizer dirs,
        stats_cache_dir, num_workers, prefetch); image_size, chunk_size, prompt_len, text_len,
        batch_size and seed come from the model / train config
  mesh  svla_jax/sharding.py;  checkpoint: every_steps, keep_last, keep_every, asynchronous
  init_from  None or a directory made by `python -m svla_jax.port` (its leaves replace the fresh ones)

Resuming: when <workdir>/checkpoints has a readable step, the state, the frozen params and the data
side (statistics, tokenizers) come from it and the data iterator restarts at that step, so the run
continues the same loss curve (the batch of step s is a function of (seed, s, process)).
A non-finite loss stops the run (NonFiniteLossError naming the step); nothing is saved after it, so
the last good checkpoint stays the latest. SIGTERM or Ctrl-C ends the run after the step in flight, with
a checkpoint of that step (train/stop_request.py); TrainResult.stop_signal names the signal.
"""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from typing import Any, Callable, Iterable, Iterator

import flax.traverse_util as traverse_util
import jax
import jax.numpy as jnp
import numpy as np

from svla_jax import optim, sharding
from svla_jax.checkpoint import Checkpoints
from svla_jax.models.policy import SemanticVLA, SemanticVLAConfig, example_batch, init_params
from svla_jax.trainable import trainable_mask
from train import distributed
from train.metrics_log import MetricsLogger
from train.state import TrainState, create_state, merge_params, resolve_dtype, split_params
from train.step import jit_train_step, make_train_step
from train.stop_request import StopRequest

DERIVED_DATA_FIELDS = ("image_size", "chunk_size", "prompt_len", "text_len", "batch_size", "seed")


class NonFiniteLossError(RuntimeError):
    pass


@dataclasses.dataclass
class Setup:
    """Everything the step needs, built from the config (identical on every process)."""

    model: SemanticVLA
    model_config: SemanticVLAConfig
    mesh: jax.sharding.Mesh
    optimizer: Any
    schedule: Any
    abstract_state: TrainState
    shardings: TrainState  # NamedShardings shaped like the state
    init: Callable[[jax.Array], TrainState]  # key -> fresh state, sharded
    step: Callable  # jitted train_step(state, batch, rng) -> (state, metrics), state donated


def _cfg(node, name, default=None):
    value = node.get(name, default) if node is not None and hasattr(node, "get") else default
    return default if value is None else value


def build(config, mesh: jax.sharding.Mesh | None = None) -> Setup:
    model_config = SemanticVLAConfig.from_dict(config.model)
    model = SemanticVLA(model_config)
    mesh = sharding.make_mesh(config.get("mesh")) if mesh is None else mesh
    optimizer, schedule = optim.make_optimizer(config.train), optim.learning_rate_schedule(config.train)
    frozen_dtype = resolve_dtype(_cfg(config.train, "frozen_dtype"), model_config.dtype)
    init_batch = example_batch(model_config, 1, 4)
    abstract_params = jax.eval_shape(lambda k: init_params(model, k, init_batch), jax.random.PRNGKey(0))
    mask = trainable_mask(abstract_params, model_config)

    to_state = lambda params: create_state(params, mask, optimizer, frozen_dtype)
    abstract_state = jax.eval_shape(to_state, abstract_params)
    shardings = sharding.tree_shardings(abstract_state, mesh, config.get("mesh"))
    param_shardings = sharding.tree_shardings(abstract_params, mesh, config.get("mesh"))
    to_state = jax.jit(to_state, in_shardings=(param_shardings,), out_shardings=shardings, donate_argnums=0)

    def fresh(key):
        # The initialiser runs op by op, not under one jit: at full size its ~2,300 random leaves in one
        # program take many minutes to compile (XLA's slow-compile alarm on the CPU; over 7 minutes on
        # an H100 for the random draws alone), while op by op one compiled kernel serves every leaf of a
        # shape. Every process draws the same values from the same key and keeps its own shards.
        params = init_params(model, key, init_batch)
        return to_state(sharding.global_arrays(params, param_shardings))

    step_fn = make_train_step(model, optimizer, schedule, int(_cfg(config.train, "accum_steps", 1)))
    return Setup(model, model_config, mesh, optimizer, schedule, abstract_state, shardings, fresh,
                 jit_train_step(step_fn, mesh, shardings))


def data_config(config):
    """DataConfig from config.data plus the sizes the model and train config fix."""
    from svla_jax.data.config import DataConfig

    values = config.data.to_dict() if hasattr(config.data, "to_dict") else dict(config.data)
    derived = dict(image_size=int(config.model.dino.image_size), chunk_size=int(config.model.action_chunk),
                   prompt_len=int(config.prompt_len), text_len=int(config.text_len),
                   batch_size=int(config.train.global_batch_size), seed=int(config.train.seed))
    for name, value in derived.items():
        if values.get(name) is not None and values[name] != value:
            raise ValueError(f"config.data.{name} = {values[name]} disagrees with the model / train config's {value}; "
                             f"remove data.{name} (it is derived) or change the model / train value")
        values[name] = value
    return DataConfig.from_mapping(values)


class InitFromError(ValueError):
    """config.init_from names no usable `svla_jax.port` checkpoint: missing, or not one for this model."""


def load_init_from(directory: str, setup: Setup, state: TrainState) -> TrainState:
    """Overlays a `svla_jax.port` checkpoint onto a fresh state (trainable leaves cast to fp32)."""
    from svla_jax.port import load_ported, merge_into

    abstract = merge_params(setup.abstract_state.trainable, setup.abstract_state.frozen)
    try:
        ported, meta = load_ported(directory)
        merged = traverse_util.flatten_dict(merge_into(abstract, ported, lora_scale=(
            setup.model_config.lora.scale if setup.model_config.lora.enabled else None), meta=meta))
    except (FileNotFoundError, ValueError) as error:  # load_ported / merge_into name the problem
        raise InitFromError(f"config.init_from={directory}: {error}") from error
    halves = {"trainable": traverse_util.flatten_dict(state.trainable), "frozen": traverse_util.flatten_dict(state.frozen)}
    target_shardings = {"trainable": traverse_util.flatten_dict(setup.shardings.trainable),
                        "frozen": traverse_util.flatten_dict(setup.shardings.frozen)}
    replaced = 0
    for path, value in merged.items():
        if not isinstance(value, np.ndarray):
            continue  # not in the port: keeps its fresh value
        half = "trainable" if path in halves["trainable"] else "frozen"
        dtype = halves[half][path].dtype
        halves[half][path] = jax.device_put(value.astype(dtype), target_shardings[half][path])
        replaced += 1
    if replaced == 0:
        raise InitFromError(f"config.init_from={directory} ({meta.get('format')}) replaced no parameter of the model")
    return state.replace(trainable=traverse_util.unflatten_dict(halves["trainable"]),
                         frozen=traverse_util.unflatten_dict(halves["frozen"]))


def _targets(setup: Setup):
    """ShapeDtypeStructs with shardings for the checkpoint items."""
    with_sharding = lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s)
    state = jax.tree.map(with_sharding, setup.abstract_state, setup.shardings)
    train_state = {"step": state.step, "trainable": state.trainable, "opt_state": state.opt_state}
    return train_state, merge_params(state.trainable, state.frozen)


def _write_assets(directory: pathlib.Path, config, pipeline) -> pathlib.Path:
    if jax.process_index() == 0:
        directory.mkdir(parents=True, exist_ok=True)
        if pipeline is not None:
            pipeline.save(directory)
        (directory / "config.json").write_text(config.to_json_best_effort(indent=1, sort_keys=True)
                                               if hasattr(config, "to_json_best_effort") else json.dumps(config))
    return directory


@dataclasses.dataclass
class TrainResult:
    state: TrainState
    start_step: int  # where this run began (0, or the restored checkpoint's step)
    losses: list[float]  # of this run's steps
    workdir: pathlib.Path
    stop_signal: str | None = None  # 'SIGTERM' / 'SIGINT' when a signal ended the run (its step was saved)


def train(config, workdir: str | pathlib.Path, *, batches: Callable[[int], Iterator[dict]] | None = None,
          callbacks: Iterable[Callable[[int, TrainState, dict], bool | None]] = (),
          report: Callable[[str], None] = print,
          progress: bool = True) -> TrainResult:
    """Trains to config.train.num_steps in `workdir` (resuming from its latest checkpoint).

    batches: start_step -> iterator of host-local numpy batches (default: the data pipeline of
    config.data); callbacks: called as cb(step, state, metrics) after every step (step = batches done;
    `state` is donated to the next step, so copy what you keep); one returning True ends the run there,
    with a checkpoint of that step.
    """
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    setup = build(config)
    num_steps = int(config.train.num_steps)
    ckpt_cfg = config.get("checkpoint") or {}
    checkpoints = Checkpoints(workdir / "checkpoints", keep_last=int(_cfg(ckpt_cfg, "keep_last", 3)),
                              keep_every=_cfg(ckpt_cfg, "keep_every"),
                              asynchronous=bool(_cfg(ckpt_cfg, "asynchronous", True)), report=report)
    every = int(_cfg(ckpt_cfg, "every_steps", 1000))
    required = ("config.json",) + (("dataset_statistics.json",) if batches is None else ())
    restored = checkpoints.restore_latest(*_targets(setup), required_assets=required)
    pipeline = None
    if restored is not None:
        frozen = split_params(restored.params, trainable_mask(restored.params, setup.model_config))[1]
        ts = restored.train_state
        state = TrainState(step=ts["step"], trainable=ts["trainable"], frozen=frozen, opt_state=ts["opt_state"])
        state = jax.device_put(state, setup.shardings)
        start = restored.step
        report(f"resuming from checkpoint step {start} in {checkpoints.directory}")
        if batches is None:
            from svla_jax.data.pipeline import DataPipeline

            pipeline = DataPipeline.from_saved(data_config(config), restored.assets)
        assets_dir = workdir / "assets"
        if not (assets_dir / "config.json").exists():
            import shutil

            if jax.process_index() == 0:
                shutil.copytree(restored.assets, assets_dir, dirs_exist_ok=True)
    else:
        state = setup.init(jax.random.PRNGKey(int(config.train.seed)))
        init_from = config.get("init_from")
        if init_from:
            state = load_init_from(str(init_from), setup, state)
            report(f"initialised from {init_from}")
        start = 0
        if batches is None:
            from svla_jax.data.pipeline import DataPipeline

            pipeline = DataPipeline(data_config(config))
    assets_dir = _write_assets(workdir / "assets", config, pipeline)
    iterator = pipeline.iterator(start_step=start) if batches is None else batches(start)
    rng = jax.random.PRNGKey(int(config.train.seed) + 1)
    from train.evaluation import make_evaluator, on_one_device

    evaluator = make_evaluator(config, setup.model, setup.model_config, pipeline, workdir, report)
    if evaluator is not None:
        try:
            seconds = evaluator.prepare(on_one_device(merge_params(state.trainable, state.frozen)))
        except (ValueError, KeyError) as error:  # an unknown task, more trials than initial states...
            from svla_jax.config_loader import ConfigError

            raise ConfigError(f"config.eval: {error}") from None
        report(f"evaluation during training: {evaluator.describe()}, compiled in {seconds:.0f} s")
    logger = MetricsLogger(workdir, start, num_steps, int(config.train.global_batch_size),
                           int(_cfg(config.train, "log_every", 1)), progress=progress)
    from svla_jax.data.device_augment import augment_batch, needs_device_augmentation
    from svla_jax.data.placement import place_on_mesh

    image_size = int(setup.model_config.dino.image_size)

    def placed(host_batch):
        batch = place_on_mesh(host_batch, setup.mesh)
        # data.augment_on = "device": the pipeline decoded, the accelerator crops, resizes and jitters
        return augment_batch(batch, image_size) if needs_device_augmentation(batch) else batch

    losses = []

    def eval_due(done: int) -> bool:
        return evaluator is not None and evaluator.schedule.due(done, num_steps)

    def checkpoint_due(done: int) -> bool:
        return done % every == 0 or done == num_steps

    def finish(step: int, metrics, state, save: bool = False) -> bool:
        """The host side of a dispatched step: check, log, callbacks, checkpoint (when due or `save`).
        True: stop. `state` is the state after `step`, or None for a step finished late (no callbacks, no
        checkpoint due)."""
        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
        if not math.isfinite(metrics["loss"]):
            checkpoints.wait()
            raise NonFiniteLossError(
                f"the loss is {metrics['loss']} at step {step}: training stopped. The last good checkpoint is "
                f"step {checkpoints.latest_step()} in {checkpoints.directory} (kept); lower "
                f"train.learning_rate or check the data of step {step}, then rerun to resume from it")
        losses.append(metrics["loss"])
        logger.log(step, metrics)
        done = step + 1
        stop = any([bool(callback(done, state, metrics)) for callback in callbacks])
        if checkpoint_due(done) or stop or save:
            checkpoints.save(done, {"step": state.step, "trainable": state.trainable, "opt_state": state.opt_state},
                             merge_params(state.trainable, state.frozen), assets_dir)
        if stop:
            report(f"stopped by a callback after step {done}")
        return stop

    stop_request, stop_signal = StopRequest(report), None
    try:
        # A step's metrics are read after the next step is dispatched, so the host's work (reading them,
        # logging, the next batch) overlaps the device's instead of idling it between steps. A step that
        # saves a checkpoint, or any step when callbacks watch the state, is finished before the next
        # dispatch (the next step donates this step's state). A non-finite loss found one step late has
        # only reached an unsaved state: the last checkpoint saved is still a good one.
        pending = None
        with stop_request:
            for step in range(start, num_steps):
                waited = time.perf_counter()
                batch = placed(next(iterator))
                logger.add_input_wait(time.perf_counter() - waited)
                if step == start:
                    distributed.compile_together(setup.step, state, batch, rng, name=f"svla_train_step_{start}")
                state, metrics = setup.step(state, batch, rng)
                if pending is not None:
                    finish(*pending, None)  # never stops: a stopping step is finished at once (below)
                    pending = None
                if stop_request.requested(step + 1):
                    finish(step, metrics, state, save=True)
                    stop_signal = stop_request.signal_name
                    report(f"{stop_signal}: stopped after step {step + 1}, saved as checkpoint "
                           f"{step + 1} in {checkpoints.directory}; rerun the same command to resume")
                    break
                if callbacks or checkpoint_due(step + 1) or eval_due(step + 1):
                    if finish(step, metrics, state):
                        break
                    if eval_due(step + 1):  # before the next step donates this state
                        record = evaluator(on_one_device(merge_params(state.trainable, state.frozen)), step)
                        logger.log_eval(record)
                        report(f"step {step + 1}: success {100 * record['success_rate']:.1f}% "
                               f"({record['eval_seconds']:.0f} s of evaluation)")
                else:
                    pending = (step, metrics)
    finally:
        checkpoints.close()
        curve = logger.close()
        if pipeline is not None:
            pipeline.close()
    if curve is not None:
        report(f"training curve: {curve}")
    return TrainResult(state, start, losses, workdir, stop_signal)
