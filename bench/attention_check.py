"""cuDNN flash attention against XLA's kernel on the GPU, at the shapes the train step uses.

    python -m bench.attention_check --out attention_check.json

For each case (the towers' unmasked blocks, DINOv2's odd 293 tokens among them, and the LLM's causal
mask with padding at an odd 149 tokens): the output and the gradients of q, k, v through
`svla_jax.models.attention.dot_product_attention` with implementation 'cudnn' against implementation
None (XLA), in bf16, as the largest absolute error relative to the reference's largest magnitude; and
the forward + backward time of each (median of 20 after warm-up). Prints one JSON line per case.
Needs a GPU (cuDNN); on a CPU it says so and exits with status 2.
"""
from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from bench.json_lines import emit
from bench.latency import _median_seconds
from svla_jax.models.attention import dot_product_attention

# (name, batch, query length, heads, KV heads, head dim, mask kind): the full-size train step at batch 16
CASES = [
    ("siglip_block", 32, 288, 16, 16, 72, None),  # 256 patches + 32 SA-Pruner tokens, head dim 1152/16
    ("dinov2_block", 32, 293, 16, 16, 64, None),  # 256 + cls + 4 registers + 32 SA-Pruner tokens
    ("llama_layer", 16, 149, 32, 32, 128, "causal_padding"),
]


def _mask(kind: str | None, batch: int, length: int, rng: np.random.Generator):
    if kind is None:
        return None
    causal = np.tril(np.ones((length, length), bool))
    valid = np.arange(length)[None, :] < rng.integers(length // 2, length + 1, size=(batch, 1))
    return jnp.asarray(causal[None, None] & valid[:, None, None, :])


def check(name, batch, length, heads, kv_heads, head_dim, mask_kind, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    q, k, v = (jnp.asarray(rng.normal(size=(batch, length, n, head_dim)), jnp.bfloat16)
               for n in (heads, kv_heads, kv_heads))
    mask = _mask(mask_kind, batch, length, rng)
    cotangent = jnp.asarray(rng.normal(size=q.shape), jnp.bfloat16)
    result = dict(case=name, shape=[batch, length, heads, kv_heads, head_dim], mask=mask_kind)
    outputs = {}
    for impl in (None, "cudnn"):
        def loss(q, k, v, impl=impl):
            out = dot_product_attention(q, k, v, mask, impl)
            return jnp.sum(out.astype(jnp.float32) * cotangent.astype(jnp.float32)), out

        step = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))
        (_, out), grads = step(q, k, v)
        outputs[impl] = [np.asarray(x, np.float32) for x in (out, *grads)]
        seconds = _median_seconds(lambda: jax.block_until_ready(step(q, k, v)), runs=20, warmup=1)
        result[f"fwd_bwd_ms_{impl or 'xla'}"] = round(seconds * 1e3, 3)
    for label, ours, ref in zip(("out", "dq", "dk", "dv"), outputs["cudnn"], outputs[None]):
        valid = np.isfinite(ref).all() and np.isfinite(ours).all()
        result[f"rel_err_{label}"] = (round(float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-6)), 5)
                                      if valid else "non-finite")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=None, help="append the JSON lines here as well")
    args = parser.parse_args(argv)
    if jax.default_backend() != "gpu":
        print(f"cuDNN attention needs a GPU; this backend is {jax.default_backend()!r}", file=sys.stderr)
        return 2
    failed = False
    for case in CASES:
        try:
            line = dict(check(*case), device=jax.devices()[0].device_kind, jax=jax.__version__)
        except Exception as error:  # a case cuDNN rejects is the finding; the others still run
            line = dict(case=case[0], error=f"{type(error).__name__}: {str(error)[-400:]}")
            failed = True
        emit(line, args.out)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
