"""TensorFlow, imported so that it never takes an accelerator.

The pipeline uses TensorFlow only to read and write TFRecord / TFDS files on the host CPU. JAX owns
the accelerators, so every module of this package imports TensorFlow through here:

    from svla_jax.data.tensorflow_cpu import tf

which hides all GPUs from TensorFlow before it can initialise them (tensorflow-cpu has none, but a
CUDA build of TensorFlow in the same environment would otherwise reserve GPU memory).
"""
import os
import warnings

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import tensorflow as tf  # noqa: E402

try:
    tf.config.set_visible_devices([], "GPU")
except RuntimeError:
    # TensorFlow was initialised before this module was imported; its device list is now fixed.
    if tf.config.get_visible_devices("GPU"):
        warnings.warn(
            "TensorFlow was initialised with GPUs visible before svla_jax.data imported it; it may hold "
            "accelerator memory. Import svla_jax.data (or call tf.config.set_visible_devices([], 'GPU')) "
            "before any other TensorFlow use.",
            RuntimeWarning,
            stacklevel=2,
        )

__all__ = ["tf"]
