"""The training data pipeline: RLDS datasets -> deterministic host-local numpy batches in the model's layout.

    pipeline = DataPipeline(DataConfig.from_mapping(config.data))        # reads this process's shard
    pipeline.save(checkpoint_dir)                                        # statistics + tokenizers
    for batch in pipeline.iterator(start_step=step):                     # numpy, local batch
        batch = place_on_mesh(batch, mesh)                               # svla_jax.data.placement
    # resuming: DataPipeline.from_saved(config, checkpoint_dir).iterator(start_step=restored_step)

Batch layout (B = batch_size / process_count on each process, V = 2 views [image, wrist_image],
S = image_size, K = chunk_size, P = prompt_len, M = text_len):

    images        uint8   [B, V, S, S, 3]  decoded, resized (train: SPEC's augmentation)
                                           (augment_on = "device": at the stored size, with augment_crop and
                                           augment_color [B, V, 4], for svla_jax.data.device_augment)
    proprio       float32 [B, 8]           observation/state, bounds_q99-normalised (all 8 dims)
    prompt_tokens int32   [B, P]           LLM ids of OpenVLA's prompt, no BOS / EOS, right-padded
    prompt_mask   bool    [B, P]
    text_tokens   int32   [B, M]           SigLIP-tokenizer ids of the raw instruction, right-padded
    text_mask     bool    [B, M]
    actions       float32 [B, K, 7]        actions t..t+K-1 (last action repeated past the episode's end):
                                           gripper clip [0, 1] and inverted (1 = open), arm dims
                                           bounds_q99-normalised with the dataset's own statistics

At construction the pipeline reads its shard of every dataset into memory (images stay encoded),
normalises every step's action and state with the statistics (given, or from the fingerprint-keyed
cache, computed over the WHOLE dataset so that all processes agree), and tokenises every distinct
instruction (an over-long one is an error now, not mid-run). A batch is then a function of
(seed, step, process) only (`sampling.py`): `batch(step)` computes it; `iterator(start_step)` yields
batch(start_step), batch(start_step + 1), ... with image decoding and augmentation running on a thread
pool `prefetch` batches ahead.
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import os
import pathlib
import threading
from typing import Mapping

import numpy as np

from svla_jax.data import image_transforms
from svla_jax.data.chunking import chunk_rows
from svla_jax.data.config import DataConfig
from svla_jax.data.errors import DataConfigError, ImageDecodeError, StatisticsError
from svla_jax.data.gripper import gripper_to_open_fraction
from svla_jax.data.mixture import expand_datasets, sampling_probabilities
from svla_jax.data.normalization import Bounds, normalize
from svla_jax.data.rlds import EpisodeTable, locate_dataset, read_episodes
from svla_jax.data.sampling import SamplePlan, draw_plan, step_generator
from svla_jax.data.statistics import check_statistics_entry, dataset_statistics, load_statistics, save_statistics
from svla_jax.data.tokenization import (
    Tokenizers,
    load_tokenizer,
    load_tokenizers,
    resolve_pad_id,
    save_tokenizers,
    tokenize_instructions,
    tokenize_prompts,
    word_tokenizers,
)

VIEWS = ("image", "wrist_image")


@dataclasses.dataclass
class _PendingBatch:
    """A batch whose arrays are being filled by the image workers."""

    step: int
    arrays: dict[str, np.ndarray]
    futures: list[concurrent.futures.Future]

    def result(self) -> dict[str, np.ndarray]:
        for future in self.futures:
            future.result()  # re-raises a worker's error (e.g. ImageDecodeError naming the sample)
        return self.arrays


class BatchIterator:
    """Yields pipeline.batch(step) for step = start_step, start_step + 1, ...; `step` is the next one."""

    def __init__(self, pipeline: "DataPipeline", start_step: int):
        if start_step < 0:
            raise ValueError(f"start_step must be >= 0, got {start_step}")
        self._pipeline = pipeline
        self.step = start_step
        self._submitted = start_step
        self._pending: collections.deque[_PendingBatch] = collections.deque()

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        while len(self._pending) <= self._pipeline.config.prefetch:
            self._pending.append(self._pipeline._start_batch(self._submitted))
            self._submitted += 1
        batch = self._pending.popleft().result()
        self.step += 1
        return batch

    def close(self) -> None:
        """Drop the batches prepared ahead (their work is cancelled where not started)."""
        for pending in self._pending:
            for future in pending.futures:
                future.cancel()
        self._pending.clear()
        self._submitted = self.step


class DataPipeline:
    """See the module docstring. Attributes: config, process_index, process_count, local_batch_size,
    dataset_names, tables (one rlds.EpisodeTable per dataset), statistics ({name: OpenVLA entry}),
    tokenizers, probabilities (float64 [D] of drawing each dataset)."""

    def __init__(
        self,
        config: DataConfig,
        *,
        statistics: Mapping[str, Mapping] | None = None,
        tokenizers: Tokenizers | None = None,
        process_index: int | None = None,
        process_count: int | None = None,
    ):
        if process_index is None or process_count is None:
            import jax  # noqa: PLC0415  (only to learn the process layout)

            process_index = jax.process_index() if process_index is None else process_index
            process_count = jax.process_count() if process_count is None else process_count
        if not 0 <= process_index < process_count:
            raise DataConfigError(f"process_index {process_index} is not in [0, process_count={process_count})")
        if config.batch_size % process_count:
            raise DataConfigError(
                f"data.batch_size = {config.batch_size} is not divisible by the {process_count} processes; "
                f"use a multiple of {process_count}"
            )
        self.config = config
        self.process_index = process_index
        self.process_count = process_count
        self.local_batch_size = config.batch_size // process_count
        # All datasets are located before any is read, so that a missing one fails at once.
        locations = [locate_dataset(config.data_dir, spec) for spec in expand_datasets(config.datasets)]
        self.dataset_names = tuple(loc.name for loc in locations)  # without ':version'
        if len(set(self.dataset_names)) != len(self.dataset_names):
            raise DataConfigError(f"data.datasets names a dataset twice (in two versions?): {list(config.datasets)}")
        self.tables: tuple[EpisodeTable, ...] = tuple(
            read_episodes(loc, split=config.split, process_index=process_index, process_count=process_count)
            for loc in locations
        )

        summaries = {}
        needs_embedded_tokenizer = tokenizers is None and not (config.llm_tokenizer_dir and config.text_tokenizer_dir)
        if statistics is None or needs_embedded_tokenizer:
            summaries = {
                loc.name: dataset_statistics(
                    loc, cache_dir=config.stats_cache_dir, table=table if process_count == 1 else None
                )
                for loc, table in zip(locations, self.tables)
            }
        if statistics is None:
            statistics = {name: summary["normalization"] for name, summary in summaries.items()}
        missing = [n for n in self.dataset_names if n not in statistics]
        if missing:
            raise StatisticsError(
                f"the given statistics cover {sorted(statistics)} but not {missing}; pass statistics for every "
                f"dataset of data.datasets, or none to compute them"
            )
        for name in self.dataset_names:
            check_statistics_entry(statistics[name], name)
        self.statistics = {name: dict(statistics[name]) for name in self.dataset_names}
        self.tokenizers = self._configured_tokenizers(summaries) if tokenizers is None else tokenizers
        self.probabilities = sampling_probabilities(
            config.weights, [self.statistics[n]["num_transitions"] for n in self.dataset_names], self.dataset_names
        )
        self._prepare_arrays()
        self.on_device = config.augment and (config.augment_on == "device" or (
            config.augment_on == "auto" and __import__("jax").default_backend() != "cpu"))
        # device augmentation takes every image at one size: the first stored image's (others are resized to it)
        self.stored_size = self._stored_size() if self.on_device else None
        self.num_workers = config.num_workers or os.cpu_count() or 1
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()

    @classmethod
    def from_saved(cls, config: DataConfig, directory: str | os.PathLike, **kwargs) -> "DataPipeline":
        """A pipeline using the statistics and tokenizers that `save(directory)` wrote (for resuming)."""
        return cls(config, statistics=load_statistics(directory), tokenizers=load_tokenizers(directory), **kwargs)

    def save(self, directory: str | os.PathLike) -> pathlib.Path:
        """Write dataset_statistics.json and the two tokenizers into `directory` (e.g. a checkpoint)."""
        save_statistics(self.statistics, directory)
        save_tokenizers(self.tokenizers, directory)
        return pathlib.Path(directory)

    def _configured_tokenizers(self, summaries: Mapping[str, dict]) -> Tokenizers:
        config = self.config
        llm = load_tokenizer(config.llm_tokenizer_dir) if config.llm_tokenizer_dir else None
        text = load_tokenizer(config.text_tokenizer_dir) if config.text_tokenizer_dir else None
        if llm is None or text is None:
            # Vocabulary from the instructions of the WHOLE datasets (from the statistics pass), so that
            # every process builds the same tokenizer.
            instructions = sorted({i for s in summaries.values() for i in s["instructions"]})
            embedded = word_tokenizers(
                instructions,
                llm_pad_id=0 if config.llm_pad_id is None else config.llm_pad_id,
                text_pad_id=0 if config.text_pad_id is None else config.text_pad_id,
            )
            llm = embedded.llm if llm is None else llm
            text = embedded.text if text is None else text
        return Tokenizers(llm=llm, text=text)

    def _prepare_arrays(self) -> None:
        """Per-row arrays over all datasets' rows (dataset d's rows start at self._offsets[d])."""
        config = self.config
        self._num_rows = np.array([t.num_steps for t in self.tables], np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(self._num_rows)[:-1]]).astype(np.int64)
        actions, proprio, last_rows, instruction_rows, instructions = [], [], [], [], []
        for table, name, offset in zip(self.tables, self.dataset_names, self._offsets):
            stats = self.statistics[name]
            actions.append(normalize(gripper_to_open_fraction(table.actions), Bounds.from_statistics(stats["action"])))
            proprio.append(normalize(table.states, Bounds.from_statistics(stats["proprio"])))
            ends = table.episode_starts + table.episode_lengths - 1 + offset
            last_rows.append(np.repeat(ends, table.episode_lengths))
            instruction_rows.append(table.instruction_ids.astype(np.int64) + len(instructions))
            instructions.extend(table.instructions)
        self._actions = np.concatenate(actions)  # float32 [N, 7]
        self._proprio = np.concatenate(proprio)  # float32 [N, 8]
        self._last_rows = np.concatenate(last_rows)  # int64 [N]
        self._instruction_rows = np.concatenate(instruction_rows)  # int64 [N] into the token tables
        self._images = [  # in VIEWS order: object [N] encoded bytes each
            np.concatenate([t.images for t in self.tables]),
            np.concatenate([t.wrist_images for t in self.tables]),
        ]
        llm_pad = resolve_pad_id(self.tokenizers.llm, config.llm_pad_id, "llm_pad_id")
        text_pad = resolve_pad_id(self.tokenizers.text, config.text_pad_id, "text_pad_id")
        self._prompt_tokens, self._prompt_mask = tokenize_prompts(self.tokenizers.llm, instructions, config.prompt_len, llm_pad)
        self._text_tokens, self._text_mask = tokenize_instructions(self.tokenizers.text, instructions, config.text_len, text_pad)

    def _stored_size(self) -> int:
        """The side of the first stored image of each view, for data.augment_on = "device"; both must agree."""
        shapes = {VIEWS[v]: image_transforms.decode_image(column[0]).shape[:2] for v, column in enumerate(self._images)}
        sides = {side for shape in shapes.values() for side in shape}  # one side: square views of one size
        if len(sides) != 1:
            raise DataConfigError(f"data.augment_on = 'device' needs square views of one size; the first stored "
                                  f"images are {shapes}: use data.augment_on = 'host'")
        return int(sides.pop())

    # ----------------------------------------------------------------------------------------- batches

    def _draw(self, step: int):
        rng = step_generator(self.config.seed, step, self.process_index)
        plan = draw_plan(rng, self.probabilities, self._num_rows, self.local_batch_size)
        params = (
            image_transforms.sample_augmentation(rng, self.local_batch_size * len(VIEWS))
            if self.config.augment else None
        )
        return plan, params

    def sample_plan(self, step: int) -> SamplePlan:
        """Dataset index [B] and row within that dataset's table [B] of each sample of `step`."""
        return self._draw(step)[0]

    def describe_sample(self, dataset: int, row: int) -> str:
        """'dataset X (path), episode E (file_path), step T' of a sample, for messages."""
        return self.tables[dataset].describe_row(row)

    def _executor(self) -> concurrent.futures.ThreadPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                if self.config.opencv_threads is not None:
                    import cv2  # noqa: PLC0415

                    cv2.setNumThreads(self.config.opencv_threads)
                self._pool = concurrent.futures.ThreadPoolExecutor(self.num_workers, thread_name_prefix="svla-data")
            return self._pool

    def _start_batch(self, step: int) -> _PendingBatch:
        config = self.config
        plan, params = self._draw(step)
        rows = self._offsets[plan.dataset] + plan.row
        instruction = self._instruction_rows[rows]
        size = self.stored_size if self.on_device else config.image_size
        arrays = {
            "images": np.empty((len(rows), len(VIEWS), size, size, 3), np.uint8),
            "proprio": self._proprio[rows],
            "prompt_tokens": self._prompt_tokens[instruction],
            "prompt_mask": self._prompt_mask[instruction],
            "text_tokens": self._text_tokens[instruction],
            "text_mask": self._text_mask[instruction],
            "actions": self._actions[chunk_rows(rows, self._last_rows[rows], config.chunk_size)],
        }
        if self.on_device:  # the draws travel with the batch; the images are only decoded here
            shape = (len(rows), len(VIEWS), 4)
            arrays["augment_crop"] = params.crop.reshape(shape)
            arrays["augment_color"] = np.stack([params.brightness, params.contrast, params.saturation, params.hue],
                                               axis=-1).reshape(shape)
        encoded = [column[rows] for column in self._images]
        executor = self._executor()
        tasks = min(len(rows), self.num_workers * 4)
        bounds = np.linspace(0, len(rows), tasks + 1).astype(int)
        futures = [
            executor.submit(self._fill_images, arrays["images"], encoded, params, plan, start, stop)
            for start, stop in zip(bounds[:-1], bounds[1:]) if stop > start
        ]
        return _PendingBatch(step, arrays, futures)

    def _fill_images(self, out, encoded, params, plan: SamplePlan, start: int, stop: int) -> None:
        size = self.config.image_size
        for i in range(start, stop):
            for v, view in enumerate(VIEWS):
                try:
                    image = image_transforms.decode_image(encoded[v][i])
                except ImageDecodeError as error:
                    where = self.describe_sample(int(plan.dataset[i]), int(plan.row[i]))
                    raise ImageDecodeError(f"{where}, observation/{view}: {error}") from None
                if self.on_device:
                    out[i, v] = (image if image.shape[:2] == (self.stored_size,) * 2
                                 else image_transforms.resize_image(image, self.stored_size))
                elif params is None:
                    out[i, v] = image_transforms.resize_image(image, size)
                else:
                    out[i, v] = image_transforms.augment_image(image, params, i * len(VIEWS) + v, size)

    def batch(self, step: int) -> dict[str, np.ndarray]:
        """The host-local batch of training step `step` (see the module docstring for the layout)."""
        return self._start_batch(step).result()

    def iterator(self, start_step: int = 0) -> BatchIterator:
        """batch(start_step), batch(start_step + 1), ..., prepared `config.prefetch` batches ahead."""
        return BatchIterator(self, start_step)

    def close(self) -> None:
        """Stop the image worker threads (a later batch starts new ones)."""
        with self._pool_lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None

    def __enter__(self) -> "DataPipeline":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
