"""SPEC's augmentation on the accelerator (svla_jax.data.device_augment) against the OpenCV path it replaces
(image_transforms.augment_image), image by image and through the pipeline and the train loop."""
import dataclasses
import pathlib
import shutil

import jax
import numpy as np
import pytest

from svla_jax.data import image_transforms as it
from svla_jax.data.config import DataConfig
from svla_jax.data.device_augment import augment_batch, augment_images
from svla_jax.data.errors import DataConfigError
from svla_jax.data.pipeline import DataPipeline
from svla_jax.data.synthetic import synthetic_episodes
from svla_jax.data.write import write_dataset


def _scenes(n, side, seed):
    """Images with edges, gradients and noise, as renders have (pure noise would hide resize errors)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:side, :side] / side
    images = []
    for _ in range(n):
        base = np.stack([np.sin(x * rng.uniform(2, 9) + rng.uniform(0, 6)), y * rng.uniform(0.3, 1), x * y], -1)
        image = (base * 0.5 + 0.5) * 255 + rng.normal(0, 12, (side, side, 3))
        top, left = rng.integers(0, side // 2, 2)
        image[top:top + side // 4, left:left + side // 3] = rng.uniform(0, 255, 3)  # a box with hard edges
        images.append(np.clip(image, 0, 255).astype(np.uint8))
    return np.stack(images)


def _opencv(images, params, size):
    return np.stack([it.augment_image(image, params, i, size) for i, image in enumerate(images)])


def _color(params):
    return np.stack([params.brightness, params.contrast, params.saturation, params.hue], -1)


@pytest.mark.parametrize("side,size,spec", [
    (256, 128, it.AugmentationSpec()),  # the small config's: crops of 243 px to 128, bilinear
    (256, 224, it.AugmentationSpec()),  # the full-size config's
    (64, 24, it.AugmentationSpec(crop_scale=(0.3, 1.0), crop_ratio=(0.75, 1.33), hue=0.5)),  # area, wrapping hues
])
def test_device_augmentation_is_the_opencv_one(side, size, spec):
    images = _scenes(24, side, seed=side + size)
    params = it.sample_augmentation(np.random.default_rng(size), len(images), spec)
    expected = _opencv(images, params, size).astype(np.int32)
    got = np.asarray(jax.jit(augment_images, static_argnums=3)(images, params.crop, _color(params), size))
    assert got.shape == expected.shape and got.dtype == np.uint8
    difference = np.abs(got.astype(np.int32) - expected)
    # OpenCV's bilinear weights are fixed point (a level here and there), which contrast can stretch to 2
    assert difference.max() <= 3 and difference.mean() < 0.3, (difference.max(), difference.mean())
    # and no whole-image offset: brightness, contrast, saturation and hue are applied as OpenCV does
    assert np.abs(got.astype(np.float64).mean((1, 2)) - expected.mean((1, 2))).max() < 0.3


def test_uncropped_draws_are_exact_resizes_and_jitter():
    # a crop of the whole image at the output size: no interpolation at all, only the colour steps
    images = _scenes(8, 32, seed=1)
    params = it.sample_augmentation(np.random.default_rng(0), len(images), it.AugmentationSpec(crop_scale=(1.0, 1.0)))
    expected = _opencv(images, params, 32).astype(np.int32)
    got = np.asarray(augment_images(images, params.crop, _color(params), 32)).astype(np.int32)
    assert np.abs(got - expected).max() <= 1 and (got != expected).mean() < 0.01


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    root = tmp_path_factory.mktemp("device_augment")
    write_dataset(synthetic_episodes(seed=5, num_episodes=3, steps=(6, 9), image_size=48), root, "suite_a",
                  episodes_per_shard=2)
    return DataConfig(data_dir=str(root), datasets=("suite_a",), image_size=32, chunk_size=4, prompt_len=40,
                      text_len=24, batch_size=8, augment=True, seed=3, num_workers=2,
                      stats_cache_dir=str(root / "stats"))


def test_pipeline_batches_augmented_on_the_device_are_the_host_batches(config):
    with DataPipeline(config, process_index=0, process_count=1) as host, \
            DataPipeline(dataclasses.replace(config, augment_on="device"), process_index=0, process_count=1) as dev:
        for step in (0, 5):
            expected, raw = host.batch(step), dev.batch(step)
            assert raw["images"].shape == (8, 2, 48, 48, 3) and raw["augment_crop"].shape == (8, 2, 4)
            got = jax.device_get(augment_batch(raw, 32))
            assert sorted(got) == sorted(expected)
            for key in expected:
                if key != "images":
                    np.testing.assert_array_equal(got[key], expected[key], err_msg=key)
            difference = np.abs(got["images"].astype(np.int32) - expected["images"])
            assert difference.max() <= 3 and difference.mean() < 0.3, (step, difference.max(), difference.mean())


def test_device_mode_resizes_odd_sized_images_to_the_first_ones(config, tmp_path):
    # a mixture whose datasets store other sizes: decoded at the first image's size, then augmented as usual
    write_dataset(synthetic_episodes(seed=6, num_episodes=2, steps=(5, 6), image_size=40), tmp_path, "suite_b",
                  episodes_per_shard=2)
    shutil.copytree(pathlib.Path(config.data_dir) / "suite_a", tmp_path / "suite_a")
    mixed = dataclasses.replace(config, data_dir=str(tmp_path), datasets=("suite_a", "suite_b"), augment_on="device")
    with DataPipeline(mixed, process_index=0, process_count=1) as pipeline:
        plan = pipeline.sample_plan(0)
        batch = pipeline.batch(0)
    assert pipeline.stored_size == 48 and batch["images"].shape == (8, 2, 48, 48, 3) and set(plan.dataset) == {0, 1}
    assert jax.device_get(augment_batch(batch, 32))["images"].shape == (8, 2, 32, 32, 3)


def test_auto_augments_on_the_host_of_a_cpu_backend(config):
    assert jax.default_backend() == "cpu"
    with DataPipeline(config, process_index=0, process_count=1) as pipeline:  # augment_on = "auto"
        assert not pipeline.on_device and "augment_crop" not in pipeline.batch(0)


def test_bad_augment_on_is_named(config):
    with pytest.raises(DataConfigError, match="data.augment_on must be 'auto', 'host' or 'device', got 'gpu'"):
        dataclasses.replace(config, augment_on="gpu")
