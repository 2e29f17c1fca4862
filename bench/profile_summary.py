"""Where a jitted program's GPU time goes: a summary of a `jax.profiler` trace.

    python -m bench.profile_summary TRACE_DIR [--top 25] [--json out.json]

Reads every `*.xplane.pb` (or `.xplane.pb.xz`, as bench/gpu_run.sh sends them back) under TRACE_DIR
(bench.latency `--profile DIR` writes one) and, for each
GPU plane, reports per call (program execution; `--calls`, as the trace may not say): kernels, the
summed kernel time, the busy time (union of kernel intervals), how many CUDA graphs (XLA command
buffers) ran and how many kernels ran outside them, and the host time inside PjRt's Execute. The
kernel stream is cut into segments wherever the GPU sat idle for over --gap-us, so an idle gap inside
a call (a CUDA-graph update on the host, a host sync) shows as a segment boundary. Kernels are
grouped by kind (GEMM, attention, other fusions, copies) and the top ones by total time are listed.

`--by-source` attributes kernels to model code: the trace carries each program's optimised HLO, and an
XLA kernel is named after its HLO instruction, whose metadata holds the JAX op path
("jit(train_step)/transpose(jvp(SemanticVLA))/llm/layers_3/mlp/mul"). Layer indices are folded
("layers_N") so a group sums over layers. Library kernels (cuBLAS, cuDNN) carry no HLO name and are
grouped by kernel name.

The XPlane protobuf comes from tensorflow (`tensorflow.tsl.profiler.protobuf.xplane_pb2`), which the
development install has and the GPU machine lacks: fetch the trace and summarise it here.
"""
from __future__ import annotations

import argparse
import collections
import json
import lzma
import pathlib
import re
import sys

KINDS = (  # first match wins; names as cuBLAS / CUTLASS / cuDNN / XLA emit them
    ("gemm", re.compile(r"gemm|cutlass|xmma|nvjet|sm\d+_.*(?:tensorop|_s\d+)|cublas|triton_gemm", re.I)),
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


def _graph_id_reader(plane):
    """event -> its 'cuda_graph_id' stat (None outside CUDA graphs); the stat's id is looked up once."""
    ids = [key for key, meta in plane.stat_metadata.items() if meta.name == "cuda_graph_id"]
    if not ids:
        return lambda event: None
    graph_stat = ids[0]
    return lambda event: next((st.int64_value or st.uint64_value for st in event.stats
                               if st.metadata_id == graph_stat), None)


def kernel_sources(space) -> list[dict[str, str]]:
    """One {kernel name: JAX op path} per program in the trace's metadata plane, for every HLO instruction
    with an op path (XLA names a fusion's kernel after the instruction, '.' and '-' as '_'). Programs
    compiled in the same process reuse names ('loop_convert_fusion_12'), so resolve_sources picks, per
    plane, the programs whose kernels actually ran."""
    from tensorflow.compiler.xla.service import hlo_pb2

    programs = []
    for plane in space.planes:
        if plane.name != "/host:metadata":
            continue
        stat_names = {key: meta.name for key, meta in plane.stat_metadata.items()}
        for meta in plane.event_metadata.values():
            for stat in meta.stats:
                if stat_names.get(stat.metadata_id) != "Hlo Proto" or not stat.bytes_value:
                    continue
                module = hlo_pb2.HloProto.FromString(stat.bytes_value).hlo_module
                sources = {}
                for computation in module.computations:
                    for instruction in computation.instructions:
                        if instruction.metadata.op_name:
                            key = re.sub(r"[.\-]", "_", instruction.name)
                            sources.setdefault(key, instruction.metadata.op_name)
                programs.append(sources)
    return programs


def resolve_sources(programs: list[dict[str, str]], kernel_names) -> dict[str, str]:
    """One {kernel name: op path} for a plane's kernels: where several programs define a name, the one
    that accounts for more of the plane's distinct kernel names wins (the program that was profiled,
    not a helper compiled beside it, e.g. bench.latency's encode_instruction)."""
    names = set(kernel_names)
    ranked = sorted(programs, key=lambda sources: -len(names.intersection(sources)))
    resolved = {}
    for sources in ranked:
        for name, op_path in sources.items():
            resolved.setdefault(name, op_path)
    return resolved


def source_group(op_path: str) -> str:
    """'jit(step)/transpose(jvp(M))/llm/layers_3/mlp/mul' -> 'bwd llm/layers_N/mlp/mul' (the jit and
    autodiff wrappers dropped, layer indices folded; 'bwd' where the op belongs to the backward pass)."""
    backward = "transpose(" in op_path
    parts = [p for p in op_path.split("/") if not re.match(r"^(jit\(|jvp\(|transpose\()", p)]
    path = re.sub(r"_\d+(?=/|$)", "_N", "/".join(parts))
    return ("bwd " if backward else "") + path


def summarise_plane(plane, calls: int | None = None, gap_us: float = 200.0,
                    sources: list[dict[str, str]] | None = None) -> dict | None:
    """calls: how many program executions the trace holds (default: the 'XLA Modules' line's count,
    else the number of idle-separated segments). Segments: runs of kernels with no idle gap over gap_us.
    sources (kernel_sources): also group the kernel time by model code ('by_source')."""
    names = {key: meta.name for key, meta in plane.event_metadata.items()}
    graph_id = _graph_id_reader(plane)
    kernels, modules = [], []
    for line in plane.lines:
        base = line.timestamp_ns * 1000
        events = [(base + e.offset_ps, base + e.offset_ps + e.duration_ps, names.get(e.metadata_id, "?"),
                   graph_id(e)) for e in line.events]
        if line.name == "XLA Modules":
            modules += events
        elif line.name.startswith("Stream"):
            kernels += events
    if not kernels:
        return None
    kernels.sort()
    segments, current, current_end = [], [kernels[0]], kernels[0][1]
    for kernel in kernels[1:]:
        if kernel[0] - current_end > gap_us * 1e6:  # idle since every kernel so far ended
            segments.append(current)
            current, current_end = [], kernel[1]
        current.append(kernel)
        current_end = max(current_end, kernel[1])
    segments.append(current)
    seg_end = lambda seg: max(k[1] for k in seg)
    calls = calls or len(modules) or len(segments)
    by_name = collections.defaultdict(lambda: [0, 0])
    by_kind = collections.defaultdict(lambda: [0, 0])
    for start, stop, name, _ in kernels:
        for table, key in ((by_name, name), (by_kind, kind_of(name))):
            table[key][0] += 1
            table[key][1] += stop - start
    per_call_ms = lambda ps: round(ps / calls / 1e9, 3)
    span_ps = sum(seg_end(seg) - seg[0][0] for seg in segments)
    by_source = collections.defaultdict(lambda: [0, 0])
    if sources is not None:
        sources = resolve_sources(sources, {name for _, _, name, _ in kernels})
        for start, stop, name, _ in kernels:
            group = source_group(sources[name]) if name in sources else f"[{kind_of(name)}] {name[:60]}"
            by_source[group][0] += 1
            by_source[group][1] += stop - start
    summary = dict(
        plane=plane.name, calls=calls, module_names=sorted({n for _, _, n, _ in modules})[:5],
        kernels_per_call=round(len(kernels) / calls, 1),
        kernel_ms_per_call=per_call_ms(sum(stop - start for start, stop, _, _ in kernels)),
        busy_ms_per_call=per_call_ms(_busy_ps([(s, e) for s, e, _, _ in kernels])),
        segment_span_ms_per_call=per_call_ms(span_ps),
        cuda_graphs_per_call=round(len({(i, k[3]) for i, seg in enumerate(segments) for k in seg
                                         if k[3] is not None}) / calls, 1),
        kernels_outside_cuda_graphs_per_call=round(sum(k[3] is None for k in kernels) / calls, 1),
        segments=[dict(kernels=len(seg), span_ms=round((seg_end(seg) - seg[0][0]) / 1e9, 3),
                       idle_before_ms=round((seg[0][0] - seg_end(segments[i - 1])) / 1e9, 3) if i else None,
                       first_kernel=seg[0][2][:60])
                  for i, seg in enumerate(segments)],
        by_kind={kind: dict(kernels_per_call=round(count / calls, 1), ms_per_call=per_call_ms(ps))
                 for kind, (count, ps) in sorted(by_kind.items(), key=lambda kv: -kv[1][1])},
        top_kernels=[dict(name=name[:120], kind=kind_of(name), calls_per_call=round(count / calls, 1),
                          ms_per_call=per_call_ms(ps), mean_us=round(ps / count / 1e6, 2))
                     for name, (count, ps) in sorted(by_name.items(), key=lambda kv: -kv[1][1])],
    )
    if sources is not None:
        summary["by_source"] = [dict(source=group, calls_per_call=round(count / calls, 1), ms_per_call=per_call_ms(ps))
                                for group, (count, ps) in sorted(by_source.items(), key=lambda kv: -kv[1][1])]
    return summary


HOST_SPANS = (  # host spans per call, each the outermost event of its kind (names as jax 0.10/0.11 emit them)
    ("host_jit_call_ms_per_call", re.compile(r"^PjitFunction\(")),
    ("host_execute_ms_per_call", re.compile(r"^(PjRtCApiLoadedExecutable::Execute|CommonPjRtLoadedExecutable::Execute)")),
    ("host_launch_thunks_ms_per_call", re.compile(r"GpuExecutable::ExecuteThunks$")),
)


def host_span_totals_ps(space) -> dict:
    """Host time, summed over the trace, in the jitted function's call (argument flattening and checks,
    then Execute), in PjRt's Execute (launching kernels and CUDA graphs, updating graphs whose buffers
    moved) and in the thunk launches alone. A thread's events nest (the C-API wrapper's Execute holds
    the inner executable's), so the union of a kind's intervals counts each span once."""
    totals = dict.fromkeys((key for key, _ in HOST_SPANS), 0)
    for plane in space.planes:
        if not plane.name.startswith("/host:"):
            continue
        names = {key: meta.name for key, meta in plane.event_metadata.items()}
        for line in plane.lines:
            for key, pattern in HOST_SPANS:
                totals[key] += _busy_ps([(e.offset_ps, e.offset_ps + e.duration_ps) for e in line.events
                                         if pattern.search(names.get(e.metadata_id, ""))])
    return totals


def summarise(trace_dir: str, plane_prefix: str = "/device:GPU", calls: int | None = None,
              gap_us: float = 200.0, by_source: bool = False) -> list[dict]:
    from tensorflow.tsl.profiler.protobuf import xplane_pb2

    root = pathlib.Path(trace_dir)
    files = sorted(list(root.rglob("*.xplane.pb")) + list(root.rglob("*.xplane.pb.xz")))
    if not files:
        raise FileNotFoundError(f"no *.xplane.pb under {trace_dir}: pass the directory given to jax.profiler.trace")
    summaries = []
    for file in files:
        raw = file.read_bytes()
        space = xplane_pb2.XSpace.FromString(lzma.decompress(raw) if file.suffix == ".xz" else raw)
        host_ps = host_span_totals_ps(space)
        sources = kernel_sources(space) if by_source else None
        for plane in space.planes:
            if plane.name.startswith(plane_prefix):
                summary = summarise_plane(plane, calls, gap_us, sources)
                if summary:
                    summary.update({key: round(ps / summary["calls"] / 1e9, 3) if ps else None
                                    for key, ps in host_ps.items()})
                    summaries.append(dict(file=str(file), **summary))
    return summaries


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("trace_dir")
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--plane-prefix", default="/device:GPU")
    parser.add_argument("--calls", type=int, help="program executions in the trace (bench.latency traces 5); "
                        "default: the trace's 'XLA Modules' count, else its idle-separated segments")
    parser.add_argument("--gap-us", type=float, default=200.0, help="idle time that separates segments")
    parser.add_argument("--json", help="also write the full summary here")
    parser.add_argument("--by-source", action="store_true", help="also group kernel time by the JAX op path "
                        "of each kernel's HLO instruction (model code), layer indices folded")
    args = parser.parse_args(argv)
    summaries = summarise(args.trace_dir, args.plane_prefix, args.calls, args.gap_us, args.by_source)
    if not summaries:
        print(f"no kernel streams in planes starting with {args.plane_prefix!r}", file=sys.stderr)
        return 1
    for s in summaries:
        print(f"{s['plane']} ({s['file']}): {s['calls']} calls {s['module_names']}")
        print(f"  per call: {s['kernels_per_call']} kernels, kernel time {s['kernel_ms_per_call']} ms, GPU busy "
              f"{s['busy_ms_per_call']} ms, {s['cuda_graphs_per_call']} CUDA graphs, "
              f"{s['kernels_outside_cuda_graphs_per_call']} kernels outside them; host: jit call "
              f"{s['host_jit_call_ms_per_call']} ms, Execute "
              f"{s['host_execute_ms_per_call']} ms, of which launching thunks {s['host_launch_thunks_ms_per_call']} ms")
        print("  segments (kernels / span ms / idle before ms / first kernel):")
        for seg in s["segments"][:12]:
            print(f"    {seg['kernels']:6d} {seg['span_ms']:8.3f} {seg['idle_before_ms']}  {seg['first_kernel']}")
        for kind, k in s["by_kind"].items():
            print(f"  {kind:13s} {k['ms_per_call']:8.3f} ms  {k['kernels_per_call']:7.1f} kernels")
        for k in s["top_kernels"][:args.top]:
            print(f"  {k['ms_per_call']:8.3f} ms {k['calls_per_call']:6.1f}x {k['mean_us']:8.2f} us  "
                  f"[{k['kind']}] {k['name']}")
        if "by_source" in s:
            print("  by source (model code):")
            for k in s["by_source"][:args.top]:
                print(f"  {k['ms_per_call']:8.3f} ms {k['calls_per_call']:6.1f}x  {k['source']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(summaries, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
