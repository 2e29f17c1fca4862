"""Image decode, resize to the model's size, and SPEC's training augmentation, on uint8 RGB with OpenCV.

The augmentation is OpenVLA's (dlimp `augment_image` with OpenVLA's kwargs), in its order, each step
clipped to [0, 1] as dlimp does:

    random_resized_crop  scale 0.9, ratio 1.0 (area fraction; a square of side sqrt(0.9) of the image at a
                         uniformly random position), resized back to the output size (bilinear)
    random_brightness    x + U(-0.2, 0.2)
    random_contrast      (x - mean_c) * U(0.8, 1.2) + mean_c     (mean per channel over the image)
    random_saturation    HSV: s * U(0.8, 1.2), clipped to [0, 1]
    random_hue           HSV: h + U(-0.05, 0.05) turns, wrapped

OpenVLA resizes 256 -> 224 first and then crops and resizes 224 -> 224; here the crop box is taken on the
stored image and resized once to the output size (the same geometry, one interpolation instead of two).
Brightness and contrast act on a uint8 input pointwise per channel once the channel mean is known, so
they run as one exact 256-entry lookup table per channel; saturation and hue share one HSV round trip.

Decoding (OpenCV, libjpeg-turbo) is bit-identical to tf.io.decode_jpeg(dct_method='INTEGER_ACCURATE');
TensorFlow's default (INTEGER_FAST, what OpenVLA's pipeline uses) differs by about one level on average.

Randomness is drawn outside (`sample_augmentation`, vectorised from a numpy Generator), so that the
result of `augment_image` depends only on its arguments: any thread may run it, in any order.
Evaluation must preprocess like training without augmentation: `resize_image`, or, for a policy trained
with random crops, `center_crop_and_resize` (OpenVLA's eval-time center crop).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from svla_jax.data.errors import ImageDecodeError


@dataclasses.dataclass(frozen=True)
class AugmentationSpec:
    """Ranges of the training augmentation (defaults: SPEC section 3 / OpenVLA)."""

    crop_scale: tuple[float, float] = (0.9, 0.9)  # area fraction of the crop
    crop_ratio: tuple[float, float] = (1.0, 1.0)  # width / height of the crop
    brightness: float = 0.2  # max |delta|
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05  # max |delta| in turns (1 = 360 degrees)


@dataclasses.dataclass(frozen=True)
class AugmentationParams:
    """Random draws for n images.

    crop: float32 [n, 4] (top, left, height, width) as fractions of the image's height / width.
    brightness, contrast, saturation, hue: float32 [n].
    """

    crop: np.ndarray
    brightness: np.ndarray
    contrast: np.ndarray
    saturation: np.ndarray
    hue: np.ndarray


def sample_augmentation(rng: np.random.Generator, n: int, spec: AugmentationSpec = AugmentationSpec()) -> AugmentationParams:
    """Draw the augmentation of n images (dlimp's random_resized_crop box, then the colour factors)."""
    scale = rng.uniform(spec.crop_scale[0], spec.crop_scale[1], n)
    log_ratio = rng.uniform(np.log(spec.crop_ratio[0]), np.log(spec.crop_ratio[1]), n)
    ratio = np.exp(log_ratio)
    height = np.clip(np.sqrt(scale / ratio), 0.0, 1.0)
    width = np.clip(np.sqrt(scale * ratio), 0.0, 1.0)
    top = rng.uniform(0.0, 1.0, n) * (1.0 - height)
    left = rng.uniform(0.0, 1.0, n) * (1.0 - width)
    return AugmentationParams(
        crop=np.stack([top, left, height, width], axis=1).astype(np.float32),
        brightness=rng.uniform(-spec.brightness, spec.brightness, n).astype(np.float32),
        contrast=rng.uniform(spec.contrast[0], spec.contrast[1], n).astype(np.float32),
        saturation=rng.uniform(spec.saturation[0], spec.saturation[1], n).astype(np.float32),
        hue=rng.uniform(-spec.hue, spec.hue, n).astype(np.float32),
    )


def decode_image(data: bytes) -> np.ndarray:
    """JPEG / PNG bytes -> uint8 [H, W, 3] RGB. Raises ImageDecodeError (the caller adds which sample)."""
    if not isinstance(data, (bytes, bytearray)) or len(data) == 0:
        raise ImageDecodeError(f"expected encoded image bytes, got {type(data).__name__} of length {len(data) if data is not None else 0}")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
    if image is None:
        raise ImageDecodeError(f"{len(data)} bytes starting {bytes(data[:8])!r} are not a decodable JPEG / PNG image")
    return image


def _interpolation(source_hw: tuple[int, int], size: int) -> int:
    # Area averaging for strong downscaling (no aliasing), bilinear otherwise (dlimp's crop_and_resize).
    return cv2.INTER_AREA if size * 2 <= min(source_hw) else cv2.INTER_LINEAR


def crop_box_pixels(box: np.ndarray, height: int, width: int) -> tuple[int, int, int, int]:
    """(top, left, height, width) fractions -> integer pixel box inside an image of height x width."""
    crop_h = int(min(height, max(1, round(float(box[2]) * height))))
    crop_w = int(min(width, max(1, round(float(box[3]) * width))))
    top = int(min(height - crop_h, max(0, round(float(box[0]) * height))))
    left = int(min(width - crop_w, max(0, round(float(box[1]) * width))))
    return top, left, crop_h, crop_w


def crop_and_resize(image: np.ndarray, box: np.ndarray, size: int) -> np.ndarray:
    """uint8 [H, W, 3], box (top, left, height, width) fractions -> uint8 [size, size, 3]."""
    top, left, crop_h, crop_w = crop_box_pixels(box, image.shape[0], image.shape[1])
    crop = image[top:top + crop_h, left:left + crop_w]
    if crop.shape[0] == size and crop.shape[1] == size:
        return np.ascontiguousarray(crop)
    return cv2.resize(crop, (size, size), interpolation=_interpolation(crop.shape[:2], size))


def resize_image(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [size, size, 3] (the non-augmented path; use the same at evaluation)."""
    return crop_and_resize(image, np.array([0.0, 0.0, 1.0, 1.0]), size)


def center_crop_and_resize(image: np.ndarray, size: int, crop_scale: float = 0.9) -> np.ndarray:
    """Centred square crop of area fraction `crop_scale`, resized: eval preprocessing for crop-trained policies."""
    side = float(np.sqrt(crop_scale))
    offset = (1.0 - side) / 2.0
    return crop_and_resize(image, np.array([offset, offset, side, side]), size)


_LEVELS = np.arange(256, dtype=np.float32) / 255.0


def color_jitter(image: np.ndarray, brightness: float, contrast: float, saturation: float, hue: float) -> np.ndarray:
    """uint8 [H, W, 3] RGB -> uint8 [H, W, 3]: brightness delta, contrast factor, saturation factor, hue delta (turns)."""
    pixels = image.shape[0] * image.shape[1]
    # [256, 3] counts (reshaped: OpenCV 4 returns [256, 1] per channel, OpenCV 5 [256]).
    histogram = np.stack([cv2.calcHist([image], [c], None, [256], [0, 256]).reshape(256) for c in range(3)], axis=1)
    bright = np.clip(_LEVELS + np.float32(brightness), 0.0, 1.0)  # [256]
    mean = (histogram * bright[:, None]).sum(axis=0) / pixels  # [3] per-channel mean after brightness
    table = np.clip((bright[:, None] - mean) * np.float32(contrast) + mean, 0.0, 1.0).astype(np.float32)
    rgb = cv2.LUT(image, table.reshape(1, 256, 3))  # float32 [H, W, 3] in [0, 1]
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)  # H in degrees [0, 360), S and V in [0, 1]
    hue_degrees = float(hue) * 360.0 % 360.0  # in [0, 360): OpenCV wraps hues up to 720 but not negatives
    # One pass: h + hue, s * saturation, v as is; then s clipped to 1 (only needed when it grew).
    hsv = cv2.transform(hsv, np.array([[1, 0, 0, hue_degrees], [0, saturation, 0, 0], [0, 0, 1, 0]], np.float32))
    if saturation > 1.0:
        cv2.min(hsv, (720.0, 1.0, 1.0, 1.0), dst=hsv)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return cv2.convertScaleAbs(rgb, alpha=255.0)  # x 255, rounded, saturated to uint8


def augment_image(image: np.ndarray, params: AugmentationParams, index: int, size: int) -> np.ndarray:
    """Apply draw `index` of `params` to uint8 [H, W, 3]: crop + resize to size, then colour jitter."""
    cropped = crop_and_resize(image, params.crop[index], size)
    return color_jitter(
        cropped, params.brightness[index], params.contrast[index], params.saturation[index], params.hue[index]
    )
