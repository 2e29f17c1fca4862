"""Where a jitted program's GPU time goes: a summary of a `jax.profiler` trace.

    python -m bench.profile_summary TRACE_DIR [--top 25] [--json out.json]

Reads every `*.xplane.pb` under TRACE_DIR (bench.latency `--profile DIR` writes one) and, for each
GPU plane, reports over its kernel streams: how many program executions the trace holds (the
"XLA Modules" line), kernels per execution, the summed kernel time and the busy time (union of
kernel intervals) per execution against the wall span of an execution, so that idle gaps (launch
overhead, host syncs) show as span - busy. Kernels are grouped by kind (GEMM, attention, other
fusions, copies) and the top ones by total time are listed.

The XPlane protobuf comes from tensorflow (`tensorflow.tsl.profiler.protobuf.xplane_pb2`), which the
development install has and the GPU machine lacks: fetch the trace and summarise it here.
"""
from __future__ import annotations

import argparse
import collections
import json
import pathlib
import re
import sys

KINDS = (  # first match wins; names as cuBLAS / CUTLASS / cuDNN / XLA emit them
    ("gemm", re.compile(r"gemm|cutlass|xmma|sm\d+_.*(?:tensorop|_s\d+)|cublas|triton_gemm|__triton_gemm", re.I)),
    ("attention", re.compile(r"fmha|flash|cudnn|attention|softmax", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy", re.I)),
)


def kind_of(kernel_name: str) -> str:
    return next((kind for kind, pattern in KINDS if pattern.search(kernel_name)), "fusion/other")


def _busy_ps(intervals: list[tuple[int, int]]) -> int:
    busy, end = 0, None
    for start, stop in sorted(intervals):
        if end is None or start > end:
            busy += stop - start
            end = stop
        elif stop > end:
            busy += stop - end
            end = stop
    return busy


def summarise_plane(plane) -> dict | None:
    names = {key: meta.name for key, meta in plane.event_metadata.items()}
    kernels, modules = [], []
    for line in plane.lines:
        base = line.timestamp_ns * 1000
        events = [(base + e.offset_ps, base + e.offset_ps + e.duration_ps, names.get(e.metadata_id, "?"))
                  for e in line.events]
        if line.name == "XLA Modules":
            modules += events
        elif line.name.startswith("Stream"):
            kernels += events
    if not kernels:
        return None
    executions = max(len(modules), 1)
    by_name = collections.defaultdict(lambda: [0, 0])
    by_kind = collections.defaultdict(lambda: [0, 0])
    for start, stop, name in kernels:
        for table, key in ((by_name, name), (by_kind, kind_of(name))):
            table[key][0] += 1
            table[key][1] += stop - start
    span_ps = sum(stop - start for start, stop, _ in modules) if modules else \
        max(s for _, s, _ in kernels) - min(s for s, _, _ in kernels)
    per_exec_ms = lambda ps: round(ps / executions / 1e9, 3)
    return dict(
        plane=plane.name, executions=len(modules), module_names=sorted({n for _, _, n in modules})[:5],
        kernels_per_execution=round(len(kernels) / executions, 1),
        span_ms_per_execution=per_exec_ms(span_ps),
        kernel_ms_per_execution=per_exec_ms(sum(stop - start for start, stop, _ in kernels)),
        busy_ms_per_execution=per_exec_ms(_busy_ps([(s, e) for s, e, _ in kernels])),
        by_kind={kind: dict(kernels_per_execution=round(count / executions, 1), ms_per_execution=per_exec_ms(ps))
                 for kind, (count, ps) in sorted(by_kind.items(), key=lambda kv: -kv[1][1])},
        top_kernels=[dict(name=name[:120], kind=kind_of(name), calls_per_execution=round(count / executions, 1),
                          ms_per_execution=per_exec_ms(ps), mean_us=round(ps / count / 1e6, 2))
                     for name, (count, ps) in sorted(by_name.items(), key=lambda kv: -kv[1][1])],
    )


def summarise(trace_dir: str, plane_prefix: str = "/device:GPU") -> list[dict]:
    from tensorflow.tsl.profiler.protobuf import xplane_pb2

    files = sorted(pathlib.Path(trace_dir).rglob("*.xplane.pb"))
    if not files:
        raise FileNotFoundError(f"no *.xplane.pb under {trace_dir}: pass the directory given to jax.profiler.trace")
    summaries = []
    for file in files:
        space = xplane_pb2.XSpace.FromString(file.read_bytes())
        for plane in space.planes:
            if plane.name.startswith(plane_prefix):
                summary = summarise_plane(plane)
                if summary:
                    summaries.append(dict(file=str(file), **summary))
    return summaries


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("trace_dir")
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--plane-prefix", default="/device:GPU")
    parser.add_argument("--json", help="also write the full summary here")
    args = parser.parse_args(argv)
    summaries = summarise(args.trace_dir, args.plane_prefix)
    if not summaries:
        print(f"no kernel streams in planes starting with {args.plane_prefix!r}", file=sys.stderr)
        return 1
    for s in summaries:
        print(f"{s['plane']}: {s['executions']} executions of {s['module_names']}")
        print(f"  per execution: span {s['span_ms_per_execution']} ms, GPU busy {s['busy_ms_per_execution']} ms, "
              f"kernel time {s['kernel_ms_per_execution']} ms, {s['kernels_per_execution']} kernels")
        for kind, k in s["by_kind"].items():
            print(f"  {kind:13s} {k['ms_per_execution']:8.3f} ms  {k['kernels_per_execution']:7.1f} kernels")
        for k in s["top_kernels"][:args.top]:
            print(f"  {k['ms_per_execution']:8.3f} ms {k['calls_per_execution']:6.1f}x {k['mean_us']:8.2f} us  "
                  f"[{k['kind']}] {k['name']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(summaries, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
