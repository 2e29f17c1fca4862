"""Training checkpoints: an Orbax CheckpointManager (asynchronous) with three items per step.

Layout: <workdir>/checkpoints/<step>/
  train_state/  Orbax PyTree: {'step': int32 [], 'trainable': fp32 masters, 'opt_state': optimizer state}
  params/       Orbax PyTree: the full param tree (frozen leaves in their stored dtype, trainable fp32):
                what evaluation loads, and where a resumed run takes its frozen params from
  assets/       plain files: dataset_statistics.json, llm_tokenizer/, text_tokenizer/ (DataPipeline.save)
                and config.json, so `DataPipeline.from_saved(cfg, <step>/assets)` rebuilds the data side

Retention: the last `keep_last` steps, plus every step that is a multiple of `keep_every` (if set).
A save in progress when the process dies leaves a '<step>.orbax-checkpoint-tmp-*' directory, never a
step directory: it is reported (`partial_checkpoints`) and removed. A step directory that fails to
restore (truncated or missing files) is reported, moved aside to '<step>.corrupt', and the previous
step is tried.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil
from typing import Any, Callable

import jax
import orbax.checkpoint as ocp
from etils import epath

ITEMS = ("train_state", "params", "assets")
TMP_MARKER = ".orbax-checkpoint-tmp"


class AssetsHandler(ocp.CheckpointHandler):
    """Copies a directory of plain files into the checkpoint; restoring returns the stored directory."""

    def save(self, directory: epath.Path, args: "AssetsSave") -> None:
        if jax.process_index() == 0:
            shutil.copytree(args.source, pathlib.Path(directory), dirs_exist_ok=True)

    def restore(self, directory: epath.Path, args: "AssetsRestore | None" = None) -> pathlib.Path:
        directory = pathlib.Path(directory)
        if not directory.is_dir():
            raise FileNotFoundError(f"assets directory {directory} is missing")
        return directory

    def metadata(self, directory: epath.Path):
        return None

    def finalize(self, directory: epath.Path) -> None:
        pass

    def close(self) -> None:
        pass


@ocp.args.register_with_handler(AssetsHandler, for_save=True)
@dataclasses.dataclass
class AssetsSave(ocp.args.CheckpointArgs):
    source: str  # directory whose files are copied into <step>/assets


@ocp.args.register_with_handler(AssetsHandler, for_restore=True)
@dataclasses.dataclass
class AssetsRestore(ocp.args.CheckpointArgs):
    pass


@dataclasses.dataclass
class Restored:
    step: int
    train_state: dict  # {'step', 'trainable', 'opt_state'}
    params: dict
    assets: pathlib.Path


class Checkpoints:
    """save(step, train_state, params, assets_dir) / restore_latest(targets) over <directory>.

    report: called with one line per event worth telling the user (partial or corrupt checkpoints).
    """

    def __init__(self, directory: str | os.PathLike, keep_last: int = 3, keep_every: int | None = None,
                 asynchronous: bool = True, report: Callable[[str], None] = print):
        if keep_last < 1:
            raise ValueError(f"checkpoint.keep_last must be >= 1, got {keep_last}")
        if keep_every is not None and keep_every < 1:
            raise ValueError(f"checkpoint.keep_every must be >= 1 or None, got {keep_every}")
        self.directory = pathlib.Path(directory).absolute()
        self.report = report
        self.directory.mkdir(parents=True, exist_ok=True)
        self.partial_checkpoints = sorted(p.name for p in self.directory.iterdir() if TMP_MARKER in p.name)
        for name in self.partial_checkpoints:
            self.report(f"checkpoint {self.directory / name} is partial (the run stopped while saving it); "
                        f"removing it")
            if jax.process_index() == 0:
                shutil.rmtree(self.directory / name, ignore_errors=True)
        self._options = ocp.CheckpointManagerOptions(
            max_to_keep=keep_last, keep_period=keep_every, enable_async_checkpointing=asynchronous, create=True)
        self.manager = self._new_manager()

    def _new_manager(self) -> ocp.CheckpointManager:
        return ocp.CheckpointManager(self.directory, options=self._options, item_names=ITEMS)

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, train_state: Any, params: Any, assets_dir: str | os.PathLike) -> bool:
        """Starts an asynchronous save of `step` (returns at once; the arrays are copied first)."""
        return self.manager.save(step, args=ocp.args.Composite(
            train_state=ocp.args.StandardSave(train_state), params=ocp.args.StandardSave(params),
            assets=AssetsSave(str(assets_dir))), force=True)

    def wait(self) -> None:
        """Blocks until every started save is on disk."""
        self.manager.wait_until_finished()

    def restore_latest(self, train_state_target: Any, params_target: Any,
                       required_assets: tuple[str, ...] = ("config.json",)) -> Restored | None:
        """The newest step that restores cleanly into the targets (ShapeDtypeStructs with shardings) and
        whose assets hold `required_assets`, or None when there is none. Unreadable steps are reported and
        moved aside."""
        for step in reversed(self.steps()):
            try:
                restored = self.manager.restore(step, args=ocp.args.Composite(
                    train_state=ocp.args.StandardRestore(train_state_target),
                    params=ocp.args.StandardRestore(params_target), assets=AssetsRestore()))
                stored_step = int(jax.device_get(restored["train_state"]["step"]))
                if stored_step != step:
                    raise ValueError(f"its train_state records step {stored_step}")
                for name in required_assets:
                    if not (restored["assets"] / name).is_file():
                        raise FileNotFoundError(f"assets/{name} is missing")
            except Exception as error:  # noqa: BLE001  (any failure to read means this step is unusable)
                message = f"{type(error).__name__}: {error}".splitlines()[0][:500]
                self.report(f"checkpoint step {step} in {self.directory} is corrupt or incomplete ({message}); "
                            f"moved to {step}.corrupt, trying the previous checkpoint")
                self._move_aside(step)
                continue
            return Restored(step, restored["train_state"], restored["params"], restored["assets"])
        return None

    def _move_aside(self, step: int) -> None:
        self.manager.close()
        if jax.process_index() == 0:
            target = self.directory / f"{step}.corrupt"
            if target.exists():
                shutil.rmtree(target)
            os.replace(self.directory / str(step), target)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(f"svla_checkpoint_move_{step}")
        self.manager = self._new_manager()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
