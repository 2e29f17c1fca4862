"""Host cost of one jitted call as a function of how many arrays it takes.

    python -m bench.dispatch_cost --counts 10,100,540,1395 --out dispatch.jsonl

Packing the policy's 856 vector weights into a few arrays (1,395 -> 540 arguments) took 2.5 ms off the
batch-1 call on an H200 (docs/BENCHMARKS.md): about 2.9 us per argument. This separates what of that is
JAX's own dispatch (flattening, checking and handing over the argument buffers) from what the GPU's
command buffer does with them. Per count: a jitted function that reads one element of each of `n`
small arrays (one fused kernel), timed as the host's return from the asynchronous call (`dispatch_us`)
and as the synchronised call (`call_us`), medians of `--runs` calls after a warm-up. Run it under the
same XLA_FLAGS as the latency probe to compare command-buffer modes.
"""
from __future__ import annotations

import argparse
import time

from bench.json_lines import emit


def measure(count: int, runs: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    weights = [jnp.full((64,), float(i), jnp.float32) for i in range(count)]
    x = jnp.ones((), jnp.float32)
    fn = jax.jit(lambda weights, x: x + sum(w[0] for w in weights))
    fn(weights, x).block_until_ready()
    dispatch, call = [], []
    for _ in range(runs):
        start = time.perf_counter()
        out = fn(weights, x)
        dispatch.append(time.perf_counter() - start)
        out.block_until_ready()
        call.append(time.perf_counter() - start)
    expected = 1.0 + sum(range(count))
    if abs(float(out) - expected) > 1e-3 * max(1.0, expected):
        raise SystemExit(f"dispatch_cost: wrong result {float(out)} for {count} arrays (expected {expected})")
    return {
        "bench": "dispatch_cost", "arrays": count, "runs": runs, "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
        "dispatch_us": round(float(np.median(dispatch)) * 1e6, 2), "call_us": round(float(np.median(call)) * 1e6, 2),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", default="10,100,540,1395", help="comma list of argument counts")
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--out", default=None, help="append one JSON line per count")
    args = parser.parse_args(argv)
    try:
        counts = [int(c) for c in args.counts.split(",")]
    except ValueError:
        raise SystemExit(f"--counts must be a comma list of integers, got {args.counts!r}")
    if any(c < 1 for c in counts) or args.runs < 1:
        raise SystemExit(f"--counts and --runs must be positive, got {args.counts!r} and {args.runs}")
    for count in counts:
        emit(measure(count, args.runs), args.out)


if __name__ == "__main__":
    main()
