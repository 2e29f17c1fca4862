"""Writer of LIBERO-format RLDS datasets (library and CLI).

Turns episodes (numpy arrays plus an instruction) into `<data_dir>/<name>/<version>/` holding
dataset_info.json, features.json and TFRecord shards `<name>-<split>.tfrecord-NNNNN-of-MMMMM`: the
layout and feature spec OpenVLA publishes LIBERO in (see `features.libero_features`), readable by
`tfds.builder_from_directory` and by `svla_jax.data.rlds`; no TensorFlow is needed (TFRecord framing:
svla_jax.data.tfrecord; serialization: tfds' NumPy serializer). Episodes keep the order they were given in
(shard i holds episodes [i * episodes_per_shard, (i + 1) * episodes_per_shard)).

Library:

    from svla_jax.data.write import Episode, write_dataset
    write_dataset(episodes, data_dir, "libero_spatial_no_noops")   # episodes: any iterable of Episode

Per-step conventions of LIBERO's RLDS conversion: reward 1 on the last step and 0 before (unless given),
discount 1, is_first on step 0, is_last and is_terminal on the last step.

CLI (one .npz per episode, taken in file-name order, with arrays image, wrist_image, state,
joint_state, action and a string `instruction`, optionally `file_path` and `reward`):

    python -m svla_jax.data.write --episodes DIR --data-dir D --name N [--version 1.0.0]
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import pathlib
import shutil
import sys
import uuid
from typing import Iterable

import cv2
import numpy as np

from svla_jax.data.errors import DataError, EpisodeFormatError, NonFiniteValueError
from svla_jax.data.features import ACTION_DIM, JOINT_STATE_DIM, STATE_DIM, libero_features
from svla_jax.data.tfrecord import TFRecordWriter

import tensorflow_datasets as tfds  # noqa: E402  (metadata and serialization in NumPy; no TensorFlow needed)
from tensorflow_datasets.core import example_serializer  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Episode:
    """One demonstration of T steps.

    image, wrist_image: uint8 [T, H, W, 3] RGB (third-person and wrist camera; same H, W in a dataset).
    state: float32 [T, 8] (eef position 3, axis-angle 3, gripper qpos 2).
    joint_state: float32 [T, 7].
    action: float32 [T, 7] as LIBERO stores it (gripper -1 open, +1 close).
    instruction: the language instruction (the same for every step).
    file_path: episode_metadata/file_path (e.g. the source HDF5 demo); free text.
    reward: float32 [T] or None for LIBERO's convention (1 on the last step, else 0).
    metadata: further int32 episode_metadata fields, e.g. {"task_index": 3, "init_state_index": 17}
      (svla_jax.sim.demos); every episode of a dataset must have the same keys.
    """

    image: np.ndarray
    wrist_image: np.ndarray
    state: np.ndarray
    joint_state: np.ndarray
    action: np.ndarray
    instruction: str
    file_path: str = ""
    reward: np.ndarray | None = None
    metadata: dict[str, int] | None = None

    def check(self, index: int, check_finite: bool = True) -> None:
        """Raise EpisodeFormatError / NonFiniteValueError naming episode `index` if anything is off."""
        where = f"episode {index}" + (f" ({self.file_path})" if self.file_path else "")
        steps = len(self.action)
        if steps == 0:
            raise EpisodeFormatError(f"{where}: has no steps; an RLDS episode needs at least one")
        arrays = {
            "image": (self.image, np.uint8, (None, None, 3)),
            "wrist_image": (self.wrist_image, np.uint8, (None, None, 3)),
            "state": (self.state, np.float32, (STATE_DIM,)),
            "joint_state": (self.joint_state, np.float32, (JOINT_STATE_DIM,)),
            "action": (self.action, np.float32, (ACTION_DIM,)),
        }
        if self.reward is not None:
            arrays["reward"] = (self.reward, np.float32, ())
        for key, (value, dtype, step_shape) in arrays.items():
            value = np.asarray(value)
            shape_ok = value.ndim == 1 + len(step_shape) and all(
                want is None or want == got for want, got in zip(step_shape, value.shape[1:])
            )
            if not shape_ok or len(value) != steps:
                expected = ", ".join([str(steps)] + ["any" if s is None else str(s) for s in step_shape])
                raise EpisodeFormatError(
                    f"{where}: {key} has shape {value.shape}; expected [{expected}] "
                    f"({steps} steps, from the action array)"
                )
            if value.dtype != dtype:
                raise EpisodeFormatError(f"{where}: {key} has dtype {value.dtype}; expected {np.dtype(dtype).name}")
        if self.image.shape[1:] != self.wrist_image.shape[1:]:
            raise EpisodeFormatError(
                f"{where}: image {self.image.shape[1:]} and wrist_image {self.wrist_image.shape[1:]} differ in size"
            )
        if not isinstance(self.instruction, str) or not self.instruction.strip():
            raise EpisodeFormatError(f"{where}: instruction must be a non-empty string, got {self.instruction!r}")
        if check_finite:
            for key in ("action", "state", "joint_state"):
                bad = np.argwhere(~np.isfinite(getattr(self, key)))
                if len(bad):
                    step, dim = bad[0]
                    raise NonFiniteValueError(
                        f"{where}: {key}[{step}, {dim}] = {getattr(self, key)[step, dim]} at step {step} is not finite"
                    )


def encode_image(image: np.ndarray, encoding_format: str = "jpeg", jpeg_quality: int = 95) -> bytes:
    """RGB uint8 [H, W, 3] -> JPEG or PNG bytes (JPEG quality 95 is tf.image.encode_jpeg's default)."""
    bgr = np.ascontiguousarray(image[..., ::-1])
    if encoding_format == "jpeg":
        ok, buffer = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif encoding_format == "png":
        ok, buffer = cv2.imencode(".png", bgr)
    else:
        raise ValueError(f"encoding_format must be 'jpeg' or 'png', got {encoding_format!r}")
    if not ok:
        raise EpisodeFormatError(f"could not encode an image of shape {image.shape} as {encoding_format}")
    return buffer.tobytes()


def _episode_example(episode: Episode, encoding_format: str, jpeg_quality: int) -> dict:
    steps = len(episode.action)
    last = np.arange(steps) == steps - 1
    reward = last.astype(np.float32) if episode.reward is None else np.asarray(episode.reward, np.float32)
    return {
        "steps": {
            "observation": {
                "image": [encode_image(x, encoding_format, jpeg_quality) for x in episode.image],
                "wrist_image": [encode_image(x, encoding_format, jpeg_quality) for x in episode.wrist_image],
                "state": episode.state,
                "joint_state": episode.joint_state,
            },
            "action": episode.action,
            "reward": reward,
            "discount": np.ones(steps, np.float32),
            "is_first": np.arange(steps) == 0,
            "is_last": last,
            "is_terminal": last,
            "language_instruction": [episode.instruction] * steps,
        },
        "episode_metadata": {"file_path": episode.file_path,
                             **{key: np.int32(value) for key, value in (episode.metadata or {}).items()}},
    }


@contextlib.contextmanager
def _staged(final_dir: pathlib.Path, overwrite: bool):
    """A hidden sibling of `final_dir` to write into; removed if the block fails. The block's caller puts it in
    place with `_publish`."""
    if final_dir.exists() and not overwrite:
        raise FileExistsError(f"{final_dir} exists; pass overwrite=True (CLI: --overwrite) to replace it")
    temp_dir = final_dir.parent / f".{final_dir.name}.incomplete-{uuid.uuid4().hex[:8]}"
    temp_dir.mkdir(parents=True)
    try:
        yield temp_dir
    except BaseException:
        shutil.rmtree(temp_dir, ignore_errors=True)
        raise


def _publish(temp_dir: pathlib.Path, final_dir: pathlib.Path, name: str, split: str, shard_lengths, features,
             description: str | None) -> None:
    """dataset_info.json and features.json for the shards in `temp_dir`, then `temp_dir` renamed to `final_dir`."""
    num_bytes = sum(p.stat().st_size for p in temp_dir.glob(f"{name}-{split}.tfrecord-*"))
    split_info = tfds.core.SplitInfo(name=split, shard_lengths=list(shard_lengths), num_bytes=num_bytes)
    tfds.folder_dataset.write_metadata(
        data_dir=temp_dir, features=features, split_infos=[split_info], version=final_dir.name, check_data=False,
        description=description or f"LIBERO-format RLDS dataset {name} written by svla_jax.data.write")
    if final_dir.exists():
        shutil.rmtree(final_dir)
    temp_dir.rename(final_dir)


def write_dataset(
    episodes: Iterable[Episode],
    data_dir: str | os.PathLike,
    name: str,
    *,
    version: str = "1.0.0",
    split: str = "train",
    episodes_per_shard: int = 64,
    encoding_format: str = "jpeg",
    jpeg_quality: int = 95,
    check_finite: bool = True,
    overwrite: bool = False,
    description: str | None = None,
) -> pathlib.Path:
    """Write `episodes` as the TFDS RLDS dataset `<data_dir>/<name>/<version>/`; returns that directory.

    Episodes are streamed (an iterator from a simulator is fine) into shards of `episodes_per_shard`.
    The dataset appears atomically: it is written to a hidden sibling directory and renamed at the end.
    Raises EpisodeFormatError / NonFiniteValueError naming the episode (check_finite=False writes
    non-finite values as given), FileExistsError if the version directory exists and not overwrite.
    """
    if not tfds.core.Version.is_valid(version):
        raise ValueError(f"version must look like '1.0.0', got {version!r}")
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    final_dir = pathlib.Path(data_dir) / name / version
    with _staged(final_dir, overwrite) as temp_dir:
        features = None
        image_shape = None
        serializer = None
        shard_lengths: list[int] = []
        shard_paths: list[pathlib.Path] = []
        writer = None
        for index, episode in enumerate(episodes):
            episode.check(index, check_finite=check_finite)
            metadata_keys = tuple(sorted(episode.metadata or {}))
            if image_shape is None:
                image_shape, first_keys = tuple(episode.image.shape[1:]), metadata_keys
                features = libero_features(image_shape, encoding_format, metadata_keys)
                serializer = example_serializer.ExampleSerializer(features.get_serialized_info())
            elif tuple(episode.image.shape[1:]) != image_shape:
                raise EpisodeFormatError(
                    f"episode {index}: images are {tuple(episode.image.shape[1:])}, but episode 0's are "
                    f"{image_shape}; all episodes of a dataset must share one image size"
                )
            elif metadata_keys != first_keys:
                raise EpisodeFormatError(f"episode {index}: metadata keys {list(metadata_keys)}, but episode 0's are "
                                         f"{list(first_keys)}; all episodes of a dataset must have the same")
            if writer is None or shard_lengths[-1] == episodes_per_shard:
                if writer is not None:
                    writer.close()
                shard_paths.append(temp_dir / f"{name}-{split}.tfrecord-{len(shard_paths):05d}")
                shard_lengths.append(0)
                writer = TFRecordWriter(shard_paths[-1])
            example = features.encode_example(_episode_example(episode, encoding_format, jpeg_quality))
            writer.write(serializer.serialize_example(example))
            shard_lengths[-1] += 1
        if writer is None:
            raise EpisodeFormatError(f"no episodes were given for dataset {name!r}; nothing to write")
        writer.close()
        for path in shard_paths:
            path.rename(f"{path}-of-{len(shard_paths):05d}")
        _publish(temp_dir, final_dir, name, split, shard_lengths, features, description)
    return final_dir


def merge_datasets(parts: list[str | os.PathLike], data_dir: str | os.PathLike, name: str, *,
                   version: str = "1.0.0", split: str = "train", overwrite: bool = False,
                   description: str | None = None) -> pathlib.Path:
    """Join datasets written by write_dataset (same features) into `<data_dir>/<name>/<version>/`, in order.

    The parts' shards are moved, not rewritten, and renumbered; the parts' directories are removed once
    the merged dataset is in place (it appears atomically, as in write_dataset). Used to build a dataset
    piece by piece, resumably (svla_jax.sim.demos writes one part per task).
    """
    parts = [pathlib.Path(p) for p in parts]
    if not parts:
        raise EpisodeFormatError(f"no parts were given for dataset {name!r}; nothing to write")
    final_dir = pathlib.Path(data_dir) / name / version
    builders = [tfds.builder_from_directory(str(p)) for p in parts]
    features = builders[0].info.features
    for part, builder in zip(parts[1:], builders[1:]):
        if builder.info.features.get_serialized_info() != features.get_serialized_info():
            raise EpisodeFormatError(f"{part} declares other features than {parts[0]}; parts must share them")
    shards = [(p / f, n) for p, b in zip(parts, builders)
              for f, n in zip(b.info.splits[split].filenames, b.info.splits[split].shard_lengths)]
    with _staged(final_dir, overwrite) as temp_dir:
        for index, (path, _) in enumerate(shards):
            # hard links: the parts stay whole until the merged dataset is in place
            os.link(path, temp_dir / f"{name}-{split}.tfrecord-{index:05d}-of-{len(shards):05d}")
        _publish(temp_dir, final_dir, name, split, [n for _, n in shards], features, description)
    for part in parts:
        shutil.rmtree(part, ignore_errors=True)
    return final_dir


def load_npz_episode(path: str | os.PathLike) -> Episode:
    """An Episode from an .npz with image, wrist_image, state, joint_state, action, instruction[, file_path, reward]."""
    with np.load(path, allow_pickle=False) as data:
        missing = {"image", "wrist_image", "state", "joint_state", "action", "instruction"} - set(data.files)
        if missing:
            raise EpisodeFormatError(f"{path}: missing arrays {sorted(missing)}; it has {sorted(data.files)}")
        return Episode(
            image=data["image"],
            wrist_image=data["wrist_image"],
            state=data["state"],
            joint_state=data["joint_state"],
            action=data["action"],
            instruction=str(data["instruction"]),
            file_path=str(data["file_path"]) if "file_path" in data.files else str(path),
            reward=data["reward"] if "reward" in data.files else None,
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m svla_jax.data.write", description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", required=True, help="directory of .npz episodes (file-name order)")
    parser.add_argument("--data-dir", required=True, help="TFDS data directory to write <name>/<version>/ into")
    parser.add_argument("--name", required=True, help="dataset name, e.g. libero_spatial_no_noops")
    parser.add_argument("--version", default="1.0.0")
    parser.add_argument("--episodes-per-shard", type=int, default=64)
    parser.add_argument("--encoding", choices=("jpeg", "png"), default="jpeg")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    paths = sorted(pathlib.Path(args.episodes).glob("*.npz"))
    if not paths:
        print(f"error: no .npz files in {args.episodes}", file=sys.stderr)
        return 2
    try:
        out = write_dataset(
            (load_npz_episode(p) for p in paths),
            args.data_dir,
            args.name,
            version=args.version,
            episodes_per_shard=args.episodes_per_shard,
            encoding_format=args.encoding,
            overwrite=args.overwrite,
        )
    except (DataError, FileExistsError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {len(paths)} episodes to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
