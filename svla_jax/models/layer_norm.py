"""LayerNorm of the vision towers, the text tower and the action heads: flax's, with the variance
taken around the mean (two passes over the row, as torch.nn.LayerNorm computes it).

flax's default (`use_fast_variance=True`) takes it as E[x^2] - E[x]^2, which XLA's GPU compiler lowers
as two kernels per norm (a reduction, then the normalisation). The centred form is one Triton kernel
there, as the LLM's RMSNorm is: 95 launches fewer in the full-size batch-1 forward, 1,309 -> 1,214
(`python -m bench.gpu_kernels`, docs/BENCHMARKS.md). It is also free of E[x^2] - E[x]^2's
cancellation on rows with a large mean. Parameters (`scale`, `bias`) and their paths are flax's.
"""
from __future__ import annotations

import flax.linen as nn


class LayerNorm(nn.LayerNorm):
    use_fast_variance: bool = False
