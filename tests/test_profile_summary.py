"""bench.profile_summary on a hand-built XPlane: counts, kernel time and busy time (interval union)."""
import lzma

import numpy as np
import pytest

xplane_pb2 = pytest.importorskip("tensorflow.tsl.profiler.protobuf.xplane_pb2")

from bench.profile_summary import kind_of, summarise


def _line(plane, name, events, metadata):
    line = plane.lines.add(name=name, timestamp_ns=1000)
    for kernel, start_us, length_us in events:
        if kernel not in metadata:
            metadata[kernel] = len(metadata) + 1
            plane.event_metadata[metadata[kernel]].id = metadata[kernel]
            plane.event_metadata[metadata[kernel]].name = kernel
        line.events.add(metadata_id=metadata[kernel], offset_ps=int(start_us * 1e6), duration_ps=int(length_us * 1e6))


def test_summary_of_two_executions(tmp_path):
    rng = np.random.default_rng(0)
    space = xplane_pb2.XSpace()
    plane = space.planes.add(name="/device:GPU:0")
    metadata = {}
    _line(plane, "XLA Modules", [("jit_forward", 0, 100), ("jit_forward", 200, 100)], metadata)
    names = ["sm90_xmma_gemm_bf16", "loop_add_fusion", "cudnn_fmha_fwd"]
    kernels = [(names[i % 3], float(t), float(d)) for i, (t, d) in
               enumerate(zip(np.sort(rng.uniform(0, 290, 40)), rng.uniform(0.5, 9, 40)))]
    half = len(kernels) // 2  # two streams, overlapping in time
    _line(plane, "Stream #1(compute)", kernels[:half], metadata)
    _line(plane, "Stream #2(compute)", kernels[half:], metadata)
    space.planes.add(name="/host:CPU")
    (tmp_path / "t" / "host.xplane.pb").parent.mkdir()
    (tmp_path / "t" / "host.xplane.pb").write_bytes(space.SerializeToString())

    [s] = summarise(str(tmp_path))
    covered = np.zeros(300_000, bool)  # 1 ns grid
    for _, start, length in kernels:
        covered[int(round(start * 1e3)):int(round((start + length) * 1e3))] = True
    assert s["calls"] == 2 and s["kernels_per_call"] == 20  # calls from the 'XLA Modules' line
    assert s["kernel_ms_per_call"] == pytest.approx(sum(k[2] for k in kernels) / 2e3, abs=1e-3)
    assert s["busy_ms_per_call"] == pytest.approx(covered.sum() / 2e6, abs=2e-3)
    assert s["busy_ms_per_call"] < s["kernel_ms_per_call"]  # the streams overlap
    assert set(s["by_kind"]) == {"gemm", "fusion/other", "attention"}
    assert sum(k["calls_per_call"] for k in s["top_kernels"]) == 20
    assert s["kernels_outside_cuda_graphs_per_call"] == 20  # no cuda_graph_id stats in this trace
    # segments: idle gaps over gap_us split the stream; their kernels add up to all kernels
    starts = np.array(sorted(k[1] for k in kernels))
    ends = np.array([k[1] + k[2] for k in sorted(kernels, key=lambda k: k[1])])
    expected = 1 + int(np.sum(starts[1:] - np.maximum.accumulate(ends)[:-1] > 5.0))
    [t] = summarise(str(tmp_path), gap_us=5.0)
    assert len(t["segments"]) == expected and sum(seg["kernels"] for seg in t["segments"]) == 40
    assert summarise(str(tmp_path), calls=4)[0]["kernels_per_call"] == 10
    # the xz copy bench/gpu_run.sh sends back reads the same
    packed = tmp_path / "packed"
    packed.mkdir()
    (packed / "host.xplane.pb.xz").write_bytes(lzma.compress(space.SerializeToString()))
    [u] = summarise(str(packed))
    assert {k: v for k, v in u.items() if k != "file"} == {k: v for k, v in s.items() if k != "file"}


def test_kinds():
    assert kind_of("sm90_xmma_gemm_bf16bf16_bf16f32") == "gemm"
    assert kind_of("cutlass_80_tensorop_s16816gemm") == "gemm"
    assert kind_of("nvjet_sm90_tss_256x64_64x5_1x2_h_bz_NNT") == "gemm"  # cuBLASLt on Hopper
    assert kind_of("loop_multiply_fusion_3") == "fusion/other"
    assert kind_of("cudnn_generated_fort_native_sdpa") == "attention"


def test_no_trace_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no \\*.xplane.pb"):
        summarise(str(tmp_path))


def test_host_spans_count_outermost_events_once(tmp_path):
    space = xplane_pb2.XSpace()
    gpu = space.planes.add(name="/device:GPU:0")
    _line(gpu, "Stream #1", [("loop_add_fusion", 0, 10), ("loop_add_fusion", 500, 10)], {})
    host = space.planes.add(name="/host:CPU")
    metadata = {}
    # two calls; in each, the C-API Execute wraps the inner executable's Execute (nested, counted once)
    _line(host, "python", [("PjitFunction(jit(f))", 0, 300), ("PjRtCApiLoadedExecutable::Execute", 50, 200),
                           ("CommonPjRtLoadedExecutable::Execute (jit_f)", 60, 180),
                           ("[0] GpuExecutable::ExecuteThunks", 70, 100),
                           ("PjitFunction(jit(f))", 400, 100), ("PjRtCApiLoadedExecutable::Execute", 420, 60),
                           ("[0] GpuExecutable::ExecuteThunks", 430, 20)], metadata)
    (tmp_path / "h.xplane.pb").write_bytes(space.SerializeToString())
    [s] = summarise(str(tmp_path), calls=2)
    assert s["host_jit_call_ms_per_call"] == pytest.approx(0.2)
    assert s["host_execute_ms_per_call"] == pytest.approx(0.13)
    assert s["host_launch_thunks_ms_per_call"] == pytest.approx(0.06)


def test_by_source_attributes_fusion_kernels_to_model_code(tmp_path):
    # the trace's metadata plane carries the program's HLO; a fusion kernel is named after its instruction
    hlo_pb2 = pytest.importorskip("tensorflow.compiler.xla.service.hlo_pb2")
    proto = hlo_pb2.HloProto()
    computation = proto.hlo_module.computations.add(name="main")
    for name, op_path in (("loop_add_fusion.3", "jit(step)/transpose(jvp(M))/llm/layers_3/mlp/add_any"),
                          ("loop_add_fusion.4", "jit(step)/transpose(jvp(M))/llm/layers_17/mlp/add_any"),
                          ("input_reduce_fusion-1", "jit(step)/jvp(M)/dino/blocks_0/norm1/reduce_sum")):
        computation.instructions.add(name=name, opcode="fusion").metadata.op_name = op_path
    space = xplane_pb2.XSpace()
    meta = space.planes.add(name="/host:metadata")
    meta.stat_metadata[1].id, meta.stat_metadata[1].name = 1, "Hlo Proto"
    meta.event_metadata[1].id, meta.event_metadata[1].name = 1, "jit_step(7)"
    meta.event_metadata[1].stats.add(metadata_id=1, bytes_value=proto.SerializeToString())
    gpu = space.planes.add(name="/device:GPU:0")
    _line(gpu, "Stream #1", [("loop_add_fusion_3", 0, 10), ("loop_add_fusion_4", 20, 30),
                             ("input_reduce_fusion_1", 60, 5), ("nvjet_sm90_tst_128x304", 70, 40)], {})
    (tmp_path / "s.xplane.pb").write_bytes(space.SerializeToString())
    [s] = summarise(str(tmp_path), calls=1, by_source=True)
    groups = {g["source"]: (g["calls_per_call"], g["ms_per_call"]) for g in s["by_source"]}
    assert groups == {"bwd llm/layers_N/mlp/add_any": (2, 0.04),  # both layers in one group
                      "dino/blocks_N/norm1/reduce_sum": (1, 0.005),
                      "[gemm] nvjet_sm90_tst_128x304": (1, 0.04)}
    assert "by_source" not in summarise(str(tmp_path), calls=1)[0]


def test_by_source_prefers_the_program_that_ran(tmp_path):
    # bench.latency compiles encode_instruction beside the profiled forward; both programs name a fusion
    # 'loop_convert_fusion.1'. The forward's kernels are the ones on the stream, so its op path wins.
    hlo_pb2 = pytest.importorskip("tensorflow.compiler.xla.service.hlo_pb2")
    space = xplane_pb2.XSpace()
    meta = space.planes.add(name="/host:metadata")
    meta.stat_metadata[1].id, meta.stat_metadata[1].name = 1, "Hlo Proto"
    programs = (("jit_encode(1)", (("loop_convert_fusion.1", "jit(f)/encode_instruction/siglip_text/layers_0/norm1/convert"),)),
                ("jit_forward(2)", (("loop_convert_fusion.1", "jit(f)/encode_images/blocks_0/norm1/convert"),
                                    ("loop_add_fusion.2", "jit(f)/llm/layers_0/add"))))
    for index, (module, instructions) in enumerate(programs, start=1):
        proto = hlo_pb2.HloProto()
        computation = proto.hlo_module.computations.add(name="main")
        for name, op_path in instructions:
            computation.instructions.add(name=name, opcode="fusion").metadata.op_name = op_path
        meta.event_metadata[index].id, meta.event_metadata[index].name = index, module
        meta.event_metadata[index].stats.add(metadata_id=1, bytes_value=proto.SerializeToString())
    gpu = space.planes.add(name="/device:GPU:0")
    _line(gpu, "Stream #1", [("loop_convert_fusion_1", 0, 10), ("loop_add_fusion_2", 20, 5)], {})
    (tmp_path / "s.xplane.pb").write_bytes(space.SerializeToString())
    [s] = summarise(str(tmp_path), calls=1, by_source=True)
    assert {g["source"] for g in s["by_source"]} == {"encode_images/blocks_N/norm1/convert", "llm/layers_N/add"}
