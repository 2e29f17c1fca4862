"""The bf16 compute path runs and stays close to fp32 (same fp32 parameters)."""
import jax
import numpy as np

from svla_jax.models import SemanticVLA
import dataclasses

from model_helpers import tiny_eager

# Stated tolerance on normalised actions (range about [-1, 1]): bf16 has an 8-bit mantissa (~4e-3
# relative), accumulated over two ViT towers and the decoder.
BF16_MEAN_ABS_TOL = 2e-2
BF16_MAX_ABS_TOL = 1e-1


def test_bf16_close_to_fp32():
    for name in ("semanticvla", "openvla_oft"):
        _, model_config, model, params, batch = tiny_eager(name)  # as tests/test_gradients.py has them
        bf16_model = SemanticVLA(dataclasses.replace(model_config, dtype="bfloat16"))
        # no selection noise at eval; top-k choices could still flip on near-ties, so compare on a
        # config-sized batch and bound both the mean and the worst case
        fp32 = np.asarray(jax.jit(lambda p, b: model.apply({"params": p}, b))(params, batch))
        bf16_out = jax.jit(lambda p, b: bf16_model.apply({"params": p}, b))(params, batch)
        assert bf16_out.dtype == np.float32  # heads return fp32
        diff = np.abs(np.asarray(bf16_out) - fp32)
        assert diff.mean() < BF16_MEAN_ABS_TOL, (name, diff.mean())
        assert diff.max() < BF16_MAX_ABS_TOL, (name, diff.max())
        assert diff.max() > 0  # the bf16 path really computed in bf16
