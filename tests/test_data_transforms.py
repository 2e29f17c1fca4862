"""Normalisation, gripper transform, chunking and image transforms (pure functions)."""
import numpy as np
import pytest

from svla_jax.data import image_transforms as it
from svla_jax.data.chunking import chunk_rows
from svla_jax.data.errors import ImageDecodeError
from svla_jax.data.gripper import gripper_to_open_fraction, open_fraction_to_gripper_command
from svla_jax.data.normalization import Bounds, normalize, unnormalize
from svla_jax.data.statistics import summarize
from svla_jax.data.synthetic import synthetic_episode
from svla_jax.data.write import encode_image


def _bounds(x, mask=None):
    summary = summarize(x)
    if mask is not None:
        summary["mask"] = mask
    return Bounds.from_statistics(summary)


def test_normalize_unnormalize_are_inverse_inside_the_bounds():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 7)).astype(np.float32) * [1, 2, 3, 0.1, 0.2, 5, 1]
    bounds = _bounds(x, mask=[True] * 6 + [False])
    y = normalize(x, bounds)
    assert y.dtype == np.float32 and np.all(np.abs(y[:, :6]) <= 1.0)
    inside = np.all((x >= bounds.q01) & (x <= bounds.q99), axis=1)
    assert inside.sum() > 400
    np.testing.assert_allclose(unnormalize(y, bounds)[inside], x[inside], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(y[:, 6], x[:, 6])  # masked dim passes through
    np.testing.assert_allclose(normalize(bounds.q01, bounds)[:6], -1.0, atol=1e-6)
    np.testing.assert_allclose(normalize(bounds.q99, bounds)[:6], 1.0, atol=1e-6)
    outside = bounds.q99 + 10.0
    np.testing.assert_array_equal(normalize(outside, bounds)[:6], 1.0)  # clipped


def test_constant_dims_become_zero():
    x = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    x[:, 1] = 4.0
    y = normalize(x, _bounds(x))
    np.testing.assert_array_equal(y[:, 1], 0.0)
    assert np.abs(y[:, 0]).max() > 0.5


def test_gripper_transform_and_command():
    stored = np.array([[0, 0, 0, 0, 0, 0, -1.0], [0, 0, 0, 0, 0, 0, 1.0], [0, 0, 0, 0, 0, 0, 0.3]], np.float32)
    fraction = gripper_to_open_fraction(stored)
    np.testing.assert_allclose(fraction[:, -1], [1.0, 0.0, 0.7], atol=1e-6)  # 1 = open
    assert stored[0, -1] == -1.0  # the input is not modified
    np.testing.assert_array_equal(open_fraction_to_gripper_command(fraction[:2, -1]), [-1.0, 1.0])  # LIBERO again
    np.testing.assert_array_equal(open_fraction_to_gripper_command(np.array([0.9, 0.1])), [-1.0, 1.0])


def test_chunks_are_padded_with_the_last_action_of_the_episode():
    # Two episodes: rows 0..4 and 5..7.
    last = np.array([4, 4, 7, 7])
    rows = np.array([0, 3, 5, 7])
    chunks = chunk_rows(rows, last, chunk_size=4)
    np.testing.assert_array_equal(chunks, [[0, 1, 2, 3], [3, 4, 4, 4], [5, 6, 7, 7], [7, 7, 7, 7]])


def test_color_jitter_matches_tensorflow_ops():
    from svla_jax.data.tensorflow_cpu import tf

    image = synthetic_episode(np.random.default_rng(2), 1, 40).image[0]
    for brightness, contrast, saturation, hue in [(0.1, 1.1, 1.15, 0.03), (-0.2, 0.8, 0.8, -0.05), (0.17, 1.2, 0.9, -0.01)]:
        x = tf.image.convert_image_dtype(image, tf.float32)
        # dlimp's augment_image: each op, then a clip to [0, 1].
        x = tf.clip_by_value(tf.image.adjust_brightness(x, brightness), 0, 1)
        x = tf.clip_by_value(tf.image.adjust_contrast(x, contrast), 0, 1)
        x = tf.clip_by_value(tf.image.adjust_saturation(x, saturation), 0, 1)
        x = tf.clip_by_value(tf.image.adjust_hue(x, hue), 0, 1)
        reference = np.round(x.numpy() * 255).astype(int)
        ours = it.color_jitter(image, brightness, contrast, saturation, hue).astype(int)
        assert np.abs(ours - reference).max() <= 1
        assert np.abs(ours - image.astype(int)).mean() > 3  # the jitter did something


def test_augmentation_draws_follow_the_spec():
    params = it.sample_augmentation(np.random.default_rng(3), 2000)
    top, left, height, width = params.crop.T
    np.testing.assert_allclose(height * width, 0.9, rtol=1e-5)  # area 0.9
    np.testing.assert_allclose(height, width, rtol=1e-5)  # ratio 1
    assert top.min() >= 0 and (top + height).max() <= 1 + 1e-6 and (left + width).max() <= 1 + 1e-6
    assert top.max() > 0.04 and left.min() < 0.005  # positions cover the free margin of 1 - sqrt(0.9)
    assert np.abs(params.brightness).max() <= 0.2 and params.brightness.min() < -0.19
    assert params.contrast.min() >= 0.8 and params.contrast.max() <= 1.2
    assert params.saturation.min() >= 0.8 and params.saturation.max() <= 1.2
    assert np.abs(params.hue).max() <= 0.05


def test_crop_resize_geometry():
    image = np.zeros((256, 256, 3), np.uint8)
    image[:, 128:] = 200  # right half bright
    assert it.resize_image(image, 224).shape == (224, 224, 3)
    assert it.resize_image(image, 56).shape == (56, 56, 3)
    np.testing.assert_array_equal(it.resize_image(image, 256), image)
    assert it.crop_box_pixels(np.array([0.0, 0.0, 1.0, 1.0]), 256, 256) == (0, 0, 256, 256)
    side = np.sqrt(0.9)
    assert it.crop_box_pixels(np.array([1 - side, 1 - side, side, side]), 256, 256) == (13, 13, 243, 243)
    right = it.crop_and_resize(image, np.array([0.0, 0.5, 1.0, 0.5]), 64)
    assert right.min() == 200  # the crop took the right half only
    centre = it.center_crop_and_resize(image, 224)
    assert centre.shape == (224, 224, 3) and centre[:, :100].max() == 0 and centre[:, 124:].min() == 200


def test_augment_image_is_deterministic_given_its_draws():
    image = synthetic_episode(np.random.default_rng(4), 1, 64).image[0]
    params = it.sample_augmentation(np.random.default_rng(5), 4)
    first = [it.augment_image(image, params, i, 56) for i in range(4)]
    again = [it.augment_image(image, params, i, 56) for i in range(4)]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], first[1])


def test_decode_image():
    image = synthetic_episode(np.random.default_rng(6), 1, 32).image[0]
    np.testing.assert_array_equal(it.decode_image(encode_image(image, "png")), image)
    with pytest.raises(ImageDecodeError, match="not a decodable"):
        it.decode_image(b"\x00garbage bytes")
    with pytest.raises(ImageDecodeError, match="length 0"):
        it.decode_image(b"")
