"""The LIBERO RLDS feature spec (SPEC section 3) and the check of a dataset's features against it.

An OpenVLA LIBERO dataset stores one episode per TFRecord example. Its features.json declares:

    steps: Dataset({
        observation: {image: Image(256, 256, 3) uint8 jpeg, wrist_image: Image(256, 256, 3) uint8 jpeg,
                      state: Tensor(8,) float32, joint_state: Tensor(7,) float32},
        action: Tensor(7,) float32, language_instruction: Text,
        reward, discount: Scalar float32, is_first, is_last, is_terminal: Scalar bool})
    episode_metadata: {file_path: Text}

`libero_features` builds that FeaturesDict (the writer uses it); `check_features` verifies that a
dataset declares, with the right spec, every feature the pipeline reads (`READ_FEATURES`). The others
(joint_state, reward, ...) are written by the writer but not required by the reader.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import tensorflow_datasets as tfds

from svla_jax.data.errors import FeatureSpecError
from svla_jax.data.step_dims import ACTION_DIM, JOINT_STATE_DIM, STATE_DIM  # noqa: F401 (re-exported)

IMAGE = "steps/observation/image"
WRIST_IMAGE = "steps/observation/wrist_image"
STATE = "steps/observation/state"
ACTION = "steps/action"
INSTRUCTION = "steps/language_instruction"
FILE_PATH = "episode_metadata/file_path"  # optional: used in error messages when present


@dataclasses.dataclass(frozen=True)
class ExpectedFeature:
    """What a feature must be: its tfds connector kind, and for tensors the per-step shape and dtype."""

    kind: type
    shape: tuple | None = None  # None: any; for images (None, None, 3) means any height / width
    dtype: type | None = None

    def describe(self) -> str:
        if self.kind is tfds.features.Text:
            return "Text()"
        return f"{self.kind.__name__}(shape={self.shape}, dtype={np.dtype(self.dtype).name})"


READ_FEATURES: dict[str, ExpectedFeature] = {
    IMAGE: ExpectedFeature(tfds.features.Image, (None, None, 3), np.uint8),
    WRIST_IMAGE: ExpectedFeature(tfds.features.Image, (None, None, 3), np.uint8),
    STATE: ExpectedFeature(tfds.features.Tensor, (STATE_DIM,), np.float32),
    ACTION: ExpectedFeature(tfds.features.Tensor, (ACTION_DIM,), np.float32),
    INSTRUCTION: ExpectedFeature(tfds.features.Text),
}


def libero_features(image_shape: tuple[int, int, int] = (256, 256, 3), encoding_format: str = "jpeg",
                    metadata_keys: tuple[str, ...] = ()):
    """The full LIBERO RLDS FeaturesDict, as OpenVLA publishes it, for images of `image_shape`; `metadata_keys`
    adds int32 scalars to episode_metadata (e.g. task_index, init_state_index of generated demonstrations)."""
    image = lambda: tfds.features.Image(shape=image_shape, dtype=np.uint8, encoding_format=encoding_format)  # noqa: E731
    scalar = lambda dtype: tfds.features.Scalar(dtype=dtype)  # noqa: E731
    return tfds.features.FeaturesDict({
        "steps": tfds.features.Dataset({
            "observation": tfds.features.FeaturesDict({
                "image": image(),
                "wrist_image": image(),
                "state": tfds.features.Tensor(shape=(STATE_DIM,), dtype=np.float32),
                "joint_state": tfds.features.Tensor(shape=(JOINT_STATE_DIM,), dtype=np.float32),
            }),
            "action": tfds.features.Tensor(shape=(ACTION_DIM,), dtype=np.float32),
            "reward": scalar(np.float32),
            "discount": scalar(np.float32),
            "is_first": scalar(np.bool_),
            "is_last": scalar(np.bool_),
            "is_terminal": scalar(np.bool_),
            "language_instruction": tfds.features.Text(),
        }),
        "episode_metadata": tfds.features.FeaturesDict({
            "file_path": tfds.features.Text(), **{key: scalar(np.int32) for key in metadata_keys}}),
    })


def lookup_feature(features, path: str):
    """The feature connector at 'a/b/c' inside a FeaturesDict (descending through Dataset features), or None."""
    node = features
    for part in path.split("/"):
        if isinstance(node, tfds.features.Dataset):
            node = node.feature
        if not isinstance(node, tfds.features.FeaturesDict) or part not in node.keys():
            return None
        node = node[part]
    return node


def integer_metadata(features) -> list[str]:
    """Paths 'episode_metadata/<key>' of the integer scalar episode metadata a dataset declares."""
    metadata = lookup_feature(features, "episode_metadata")
    if not isinstance(metadata, tfds.features.FeaturesDict):
        return []
    return [f"episode_metadata/{key}" for key in sorted(metadata.keys())
            if isinstance(metadata[key], tfds.features.Tensor) and tuple(metadata[key].shape) == ()
            and np.issubdtype(np.dtype(metadata[key].np_dtype), np.integer)]


def _describe_found(feature) -> str:
    if isinstance(feature, tfds.features.Text):
        return "Text()"
    return f"{type(feature).__name__}(shape={tuple(feature.shape)}, dtype={np.dtype(feature.np_dtype).name})"


def check_features(features, where: str) -> tuple[int, int, int]:
    """Raise FeatureSpecError unless `features` declares every READ_FEATURES entry as expected.

    Args:
      features: the dataset's tfds FeaturesDict (from features.json).
      where: the dataset directory, for the message.
    Returns:
      the declared (H, W, 3) of observation/image.
    """
    steps = lookup_feature(features, "steps")
    if not isinstance(steps, tfds.features.Dataset):
        found = "nothing" if steps is None else type(steps).__name__
        raise FeatureSpecError(
            f"{where}: feature 'steps' must be an RLDS step sequence (tfds.features.Dataset), found {found}"
        )
    for path, expected in READ_FEATURES.items():
        found = lookup_feature(features, path)
        if found is None:
            raise FeatureSpecError(f"{where}: feature '{path}' is missing; expected {expected.describe()}")
        ok = isinstance(found, expected.kind)
        if ok and expected.shape is not None:
            shape = tuple(found.shape)
            ok = len(shape) == len(expected.shape) and all(
                want is None or want == got for want, got in zip(expected.shape, shape)
            )
        if ok and expected.dtype is not None:
            ok = np.dtype(found.np_dtype) == np.dtype(expected.dtype)
        if not ok:
            raise FeatureSpecError(
                f"{where}: feature '{path}' is {_describe_found(found)}; expected {expected.describe()}"
                + (" (any height and width)" if expected.kind is tfds.features.Image else "")
            )
    return tuple(lookup_feature(features, IMAGE).shape)
