"""Reader of TFDS RLDS datasets in OpenVLA's LIBERO layout, into an in-memory table of steps.

A dataset lives at `<data_dir>/<name>/<version>/` (dataset_info.json, features.json, TFRecord shards),
e.g. `modified_libero_rlds/libero_spatial_no_noops/1.0.0/`. `locate_dataset` finds it (the newest
version unless `name:version` pins one); `read_episodes` reads the episodes of one process's shard
(`tfds.split_for_jax_process`: process p of n reads a contiguous 1/n of the episodes, touching only
the TFRecord files that hold them) into an `EpisodeTable`: actions and states as float arrays, images
kept as their stored JPEG/PNG bytes (decoded per sample later), per-step instruction ids. No TensorFlow:
shards are read by svla_jax.data.tfrecord and parsed by tfds' NumPy example parser, in a thread pool.

Every failure is an error, never a skip: a missing directory or dataset (DatasetNotFoundError lists
the paths searched and the datasets found), a feature missing or mis-declared in features.json
(FeatureSpecError names it and the expected spec), an unreadable shard (ShardReadError names the
file), arrays of different lengths within an episode (EpisodeFormatError), a NaN / inf action or
state (NonFiniteValueError names dataset, episode, step and dimension).
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import pathlib

import numpy as np

from svla_jax.data import features as spec
from svla_jax.data.errors import (
    DataError,
    DatasetNotFoundError,
    EpisodeFormatError,
    FeatureSpecError,
    NonFiniteValueError,
    ShardReadError,
)
from svla_jax.data.tfrecord import read_records

import tensorflow_datasets as tfds  # noqa: E402  (metadata and NumPy example parsing; no TensorFlow needed)
from tensorflow_datasets.core import example_parser  # noqa: E402


@dataclasses.dataclass(frozen=True)
class DatasetLocation:
    """Where one dataset version is: `path` = <data_dir>/<name>/<version>."""

    name: str
    version: str
    path: pathlib.Path


@dataclasses.dataclass(frozen=True)
class EpisodeTable:
    """The steps of the episodes one process read from one dataset, concatenated in episode order.

    N = steps, E = episodes (this process's shard only).
      actions:          float32 [N, 7]  as stored (before the gripper transform / normalisation)
      states:           float32 [N, 8]  observation/state as stored
      images:           object  [N]     encoded bytes of observation/image (None if read without images)
      wrist_images:     object  [N]     encoded bytes of observation/wrist_image (idem)
      instruction_ids:  int32   [N]     index into `instructions`
      instructions:     the distinct language instructions of this shard, sorted
      episode_starts:   int64   [E]     row of each episode's first step
      episode_lengths:  int64   [E]
      episode_indices:  int64   [E]     position of each episode in the whole dataset (file order)
      episode_paths:    str     [E]     episode_metadata/file_path ('' when the dataset has none)
      image_shape:      (H, W, 3) declared in features.json (H, W may be None: variable)
      episode_metadata: {key: int64 [E]} the integer episode_metadata fields besides file_path (e.g. the
                        task_index and init_state_index of svla_jax.sim.demos episodes); empty if none
    """

    location: DatasetLocation
    actions: np.ndarray
    states: np.ndarray
    images: np.ndarray | None
    wrist_images: np.ndarray | None
    instruction_ids: np.ndarray
    instructions: tuple[str, ...]
    episode_starts: np.ndarray
    episode_lengths: np.ndarray
    episode_indices: np.ndarray
    episode_paths: tuple[str, ...]
    image_shape: tuple
    episode_metadata: dict = dataclasses.field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return len(self.actions)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_starts)

    def step_episodes(self) -> np.ndarray:
        """int64 [N]: the (local) episode of every row."""
        return np.repeat(np.arange(self.num_episodes), self.episode_lengths)

    def describe_row(self, row: int) -> str:
        """'dataset libero_x (path), episode 12 (file_path), step 5' for error messages."""
        episode = int(np.searchsorted(self.episode_starts, row, side="right") - 1)
        step = row - int(self.episode_starts[episode])
        path = self.episode_paths[episode]
        return (
            f"dataset {self.location.name} ({self.location.path}), episode {int(self.episode_indices[episode])}"
            + (f" ({path})" if path else "")
            + f", step {step}"
        )


def _datasets_in(data_dir: pathlib.Path) -> list[str]:
    """'name/version' of every dataset (a directory with dataset_info.json) under data_dir."""
    found = []
    for info in sorted(data_dir.glob("*/*/dataset_info.json")):
        found.append(f"{info.parent.parent.name}/{info.parent.name}")
    return found


def locate_dataset(data_dir: str | os.PathLike, name: str) -> DatasetLocation:
    """Find `<data_dir>/<name>/<version>/`; `name` may be 'name:1.0.0', else the newest version is taken.

    Raises DatasetNotFoundError listing the paths searched and the datasets present in data_dir.
    """
    root = pathlib.Path(data_dir).expanduser().absolute()
    base, _, version = name.partition(":")
    if not root.is_dir():
        raise DatasetNotFoundError(
            f"data directory {root} does not exist (searched for dataset {name!r} at {root / base}); "
            f"set data.data_dir to the directory that holds <name>/<version>/ folders"
        )
    dataset_dir = root / base
    if version:
        candidates = [dataset_dir / version]
    else:
        candidates = sorted(
            (p for p in dataset_dir.glob("*") if p.is_dir() and tfds.core.Version.is_valid(p.name)),
            key=lambda p: tfds.core.Version(p.name),
            reverse=True,
        ) if dataset_dir.is_dir() else []
    for candidate in candidates:
        if (candidate / "dataset_info.json").is_file():
            return DatasetLocation(base, candidate.name, candidate)
    searched = [str(c / "dataset_info.json") for c in candidates] or [str(dataset_dir / "<version>" / "dataset_info.json")]
    found = _datasets_in(root)
    raise DatasetNotFoundError(
        f"dataset {name!r} not found. Searched: {', '.join(searched)}. "
        f"Datasets found in {root}: {', '.join(found) if found else 'none'}"
    )


def load_builder(location: DatasetLocation):
    """The tfds builder of a dataset directory, with its features checked against the LIBERO spec."""
    for required in ("dataset_info.json", "features.json"):
        if not (location.path / required).is_file():
            raise FeatureSpecError(
                f"{location.path}: {required} is missing; a TFDS dataset directory needs dataset_info.json "
                f"and features.json (write datasets with svla_jax.data.write)"
            )
    try:
        builder = tfds.builder_from_directory(str(location.path))
        features = builder.info.features
    except Exception as error:  # tfds raises assorted types for malformed metadata
        raise FeatureSpecError(f"{location.path}: could not read dataset_info.json / features.json: {error}") from error
    if features is None:
        raise FeatureSpecError(f"{location.path}: features.json declares no features")
    spec.check_features(features, str(location.path))
    return builder


def _parse_spec(features, paths: list[str]) -> dict:
    """The nested serialized-info dict of `features` restricted to the leaves at `paths`."""
    full = features.get_serialized_info()
    restricted: dict = {}
    for path in paths:
        source, target = full, restricted
        parts = path.split("/")
        for part in parts[:-1]:
            source = source[part]
            target = target.setdefault(part, {})
        target[parts[-1]] = source[parts[-1]]
    return restricted


def _nested_get(tree: dict, path: str):
    for part in path.split("/"):
        tree = tree[part]
    return tree


def read_episodes(
    location: DatasetLocation,
    *,
    split: str = "train",
    process_index: int = 0,
    process_count: int = 1,
    with_images: bool = True,
) -> EpisodeTable:
    """Read process `process_index`'s shard of `split` (all of it when process_count == 1).

    with_images=False skips the image bytes (for statistics: only actions and states are kept).
    """
    builder = load_builder(location)
    features = builder.info.features
    if split not in builder.info.splits:
        raise DatasetNotFoundError(
            f"{location.path}: split {split!r} not found; it has {sorted(builder.info.splits.keys())}"
        )
    split_info = builder.info.splits[split]
    if split_info.num_examples < process_count:
        raise DataError(
            f"{location.path}: {split_info.num_examples} episodes cannot be shared by {process_count} processes; "
            f"each process needs at least one episode"
        )
    # Position of each shard's first episode in the whole split, keyed by file name.
    shard_offsets = dict(zip(
        split_info.filenames, np.concatenate([[0], np.cumsum(split_info.shard_lengths)[:-1]]).astype(int)
    ))
    sub_split = tfds.split_for_jax_process(split, process_index=process_index, process_count=process_count)
    file_instructions = builder.info.splits[sub_split].file_instructions

    paths = [spec.STATE, spec.ACTION, spec.INSTRUCTION]
    if with_images:
        paths += [spec.IMAGE, spec.WRIST_IMAGE]
    has_file_path = spec.lookup_feature(features, spec.FILE_PATH) is not None
    if has_file_path:
        paths.append(spec.FILE_PATH)
    metadata_paths = spec.integer_metadata(features)
    paths += metadata_paths
    parser = example_parser.ExampleParserNp(_parse_spec(features, paths))

    filenames = [str(fi.filename) for fi in file_instructions]
    for filename in filenames:
        if not os.path.isfile(filename):
            raise ShardReadError(f"shard {filename} listed in {location.path}/dataset_info.json does not exist")

    # This process's files in order, records parsed in NumPy (no TensorFlow), with a thread pool: the protobuf
    # parse releases the GIL, so shards are read and parsed side by side, the episodes kept in file order.
    def read_file(file_index: int) -> list[dict]:
        fi = file_instructions[file_index]
        examples = []
        try:
            for record in read_records(filenames[file_index], skip=int(fi.skip), take=int(fi.take)):
                examples.append(parser.parse_example(record))
        except Exception as error:  # a damaged file, or records that do not match features.json
            reason = str(error) if isinstance(error, ShardReadError) else f"{type(error).__name__}: {error}"
            raise ShardReadError(
                f"shard {filenames[file_index]} could not be read after {len(examples)} of its episodes (the file "
                f"is truncated or corrupt, or its records do not match features.json; re-download or re-write "
                f"it): {reason}") from error
        if len(examples) != int(fi.take):
            raise ShardReadError(
                f"shard {filenames[file_index]} holds {int(fi.skip) + len(examples)} episodes; dataset_info.json "
                f"says {fi.examples_in_shard} (the file is truncated or the metadata is stale)")
        return examples

    columns: dict[str, list] = {p: [] for p in paths}
    episode_indices: list[int] = []
    workers = max(1, min(len(filenames), os.cpu_count() or 1, 8))
    with concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="svla-rlds") as pool:
        for file_index, examples in enumerate(pool.map(read_file, range(len(filenames)))):
            first = shard_offsets[os.path.basename(filenames[file_index])] + int(file_instructions[file_index].skip)
            for offset, example in enumerate(examples):
                for p in paths:
                    columns[p].append(_nested_get(example, p))
                episode_indices.append(first + offset)
    table = _to_table(location, builder, columns, episode_indices, with_images, has_file_path)
    return dataclasses.replace(table, episode_metadata={
        path.split("/", 1)[1]: np.asarray(columns[path], np.int64).reshape(-1) for path in metadata_paths})


def _to_table(location, builder, columns, episode_indices, with_images, has_file_path) -> EpisodeTable:
    lengths = np.array([len(a) for a in columns[spec.ACTION]], np.int64)
    episode_paths = tuple(
        p.decode() if isinstance(p, bytes) else str(p) for p in columns[spec.FILE_PATH]
    ) if has_file_path else ("",) * len(lengths)
    for local, length in enumerate(lengths):
        where = f"dataset {location.name} ({location.path}), episode {episode_indices[local]}" + (
            f" ({episode_paths[local]})" if episode_paths[local] else ""
        )
        if length == 0:
            raise EpisodeFormatError(f"{where}: has no steps")
        keys = [spec.STATE, spec.INSTRUCTION] + ([spec.IMAGE, spec.WRIST_IMAGE] if with_images else [])
        for key in keys:
            if len(columns[key][local]) != length:
                raise EpisodeFormatError(
                    f"{where}: '{key}' has {len(columns[key][local])} entries but '{spec.ACTION}' has {length}"
                )
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    actions = np.concatenate(columns[spec.ACTION]).astype(np.float32, copy=False)
    states = np.concatenate(columns[spec.STATE]).astype(np.float32, copy=False)
    raw_instructions = np.concatenate(columns[spec.INSTRUCTION])
    instructions, instruction_ids = np.unique(raw_instructions, return_inverse=True)
    table = EpisodeTable(
        location=location,
        actions=actions,
        states=states,
        images=np.concatenate(columns[spec.IMAGE]) if with_images else None,
        wrist_images=np.concatenate(columns[spec.WRIST_IMAGE]) if with_images else None,
        instruction_ids=instruction_ids.astype(np.int32).reshape(-1),
        instructions=tuple(i.decode() if isinstance(i, bytes) else str(i) for i in instructions),
        episode_starts=starts,
        episode_lengths=lengths,
        episode_indices=np.asarray(episode_indices, np.int64),
        episode_paths=episode_paths,
        image_shape=tuple(spec.lookup_feature(builder.info.features, spec.IMAGE).shape),
    )
    for key, values in (("action", table.actions), ("observation/state", table.states)):
        bad = np.argwhere(~np.isfinite(values))
        if len(bad):
            row, dim = (int(v) for v in bad[0])
            raise NonFiniteValueError(
                f"{table.describe_row(row)}: {key}[{dim}] = {values[row, dim]} is not finite "
                f"({len(np.unique(bad[:, 0]))} step(s) affected); fix or drop the episode and rewrite the dataset"
            )
    return table
