#!/usr/bin/env bash
# The GPU benchmarks, as one `device` call each (10 minutes at most), results under $OUT.
#
#   bash bench/gpu_run.sh latency # issue 7 latency/throughput (JAX + PyTorch eager), configs x batch 1/8/64
#                                 # (CONFIGS=semanticvla,semanticvla_lite by default; each JAX (config, batch)
#                                 # compiles in 35-50 s on an H100, so a call holds about two configs; then
#                                 # CONFIGS=openvla_oft in a second call)
#   bash bench/gpu_run.sh latency-probe  # issue 7 batch 1 with CUDA graphs on / off, profiles (about 2 x 60 s),
#                                 # then weight-only int8 at batch 1 and 8
#   bash bench/gpu_run.sh int8-gemm  # issue 7 weight-only int8 GEMMs at the LLM's batch-1 shapes (bench/int8_matmul.py)
#   bash bench/gpu_run.sh train   # issue 5 train step: JAX full pipeline and LLM alone, each with its PEFT reference
#   bash bench/gpu_run.sh sim     # issue 6 MJX env-steps/s at 64/512/2048 worlds, default vs fast solver
#   bash bench/gpu_run.sh render  # issue 6 the two-camera render alone at 2048 worlds: mesh BVH builders x block sizes
#   bash bench/gpu_run.sh learn   # issue 45: expert demonstrations in MJX -> train.main (small config) -> eval.main
#                                 # on the whole suite -> an export of the checkpoint, each stage resumable
#                                 # (LEARN_STAGES="demos train eval export", and "probe": the data pipeline
#                                 # alone; a later call continues where the last stopped while the machine is
#                                 # warm). Measured on an H200 (2026-12-25): DEMO_EPISODES=60 DEMO_WORKERS=10
#                                 # (about 400 s), TRAIN_SECONDS=250 (sizes num_steps from a data probe),
#                                 # EVAL_WORKERS=1 (the suite as one program: 166.5 s); TRAIN_ARGS can add
#                                 # --config.eval.every_steps=N --config.eval.sim_cache=/root/simcache
#   bash bench/gpu_run.sh eval    # closed-loop `python -m eval.main` on the bundle's scene (LIBERO-Spatial task 0),
#                                 # 50 trials at the protocol's 256 px and step limit, per solver preset; the
#                                 # checkpoint travels in carry (EVAL_CHECKPOINT, default runs/demo/run: `make demo`)
#
# Prepare on the development machine first (all git-ignored; name them in the call's `carry`):
#   mkdir -p .gpu_site && cp -r .venv/lib/python3.11/site-packages/{ml_collections,absl} .gpu_site/
#   for the sim part also the MuJoCo wheels and a scene: `bash bench/gpu_bundle.sh` packs both into
#   .whl/b1..bN, one transfer each (carry [".whl/bN"]: `mkdir -p /root/whl && cp .whl/bN/*
#   /root/whl/`; .gpu_site beside the last, then `bash bench/gpu_install.sh && ...` as below; three of
#   up to 50 MB with Warp's kernel cache, SIM_SAVE_WARP_CACHE below (its sleep kernels since 2026-12-23), or built
#   here without a GPU call: `python -m bench.warp_aot -- <this call's sim_speed settings>` (9-15 min on 2 cores);
#   more scenes for `eval`'s EVAL_TASKS:
#   EXTRA_TASKS="1 ..." bash bench/gpu_bundle.sh adds a folder .whl/sN/sceneNN each, 38 MB for task 1, sent
#   with `cp -r .whl/sN/* /root/whl/`, which gpu_install.sh restores as /root/scene/NN). Or, in four
#   transfers, the wheels (../shared/gpu/wheels.sh; mujoco.mjx imports trimesh, which the machine
#   lacks) and a scene cache entry:
#     ../shared/gpu/wheels.sh mujoco==3.17.0 mujoco-mjx==3.17.0 warp-lang==1.18.0 trimesh==5.2.4
#     cp -r ~/.cache/svla_jax/sim/spatial/00 /tmp/scene && xz /tmp/scene/model.mjb   (256 -> 45 MiB)
#   Every call carries at most 64 MiB, so the scene's model.mjb.xz travels in four parts beside the
#   wheel folders (.whl/cN/scene.mjb.xz.part.a[a-d], 10-13 MiB each; meta.json and init_states.npy in
#   .whl/c4/scene/), 46-59 MiB a call. Send .whl/c1..c3 one call each (`mkdir -p /root/whl && cp -r
#   .whl/cN/* /root/whl/`), then with carry [.whl/c4, .gpu_site]:
#   `cp -r .whl/c4/* /root/whl/ && bash bench/gpu_install.sh && bash bench/gpu_run.sh sim-warm && bash bench/gpu_run.sh latency-probe`
#   (gpu_install.sh installs into /tmp/site and rebuilds the scene in /root/scene/00; sim-warm compiles
#   MJX-warp's kernels in the background while the probe measures), then `bash bench/gpu_run.sh sim`
#   (it waits for sim-warm), then `train`, which needs no transfers and so survives a lost machine.
# Every benchmark appends JSON lines as it measures, so a part cut off by its timeout keeps what it had.
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
export PYTHONPATH="$PWD:$PWD/.gpu_site:/tmp/site:${PYTHONPATH:-}"
export HF_HUB_OFFLINE=1 TF_CPP_MIN_LOG_LEVEL=2 XLA_PYTHON_CLIENT_MEM_FRACTION=0.9
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.csv" 2>&1
part=${1:-latency}
# pack_out DEST PRESET < DATA: the data xz-compressed at PRESET (xz -T0: a thread per block of the preset's
# size) into DEST, split into DEST.part.00, .01, ... of 15 MiB each where it comes to more (a file comes back
# from $OUT only under 16 MiB; cat the parts)
pack_out() {
  xz -T0 -"$2" > "$1" || return
  if [ "$(stat -c %s "$1")" -gt $((15 << 20)) ]; then split -b 15M -d "$1" "$1.part." && rm "$1"; fi
}
# a profiler trace's own folders nest too deep to come back from the machine: one flat copy of its XPlane,
# xz-compressed (bench.profile_summary reads .xplane.pb.xz; the 2048-world sim trace, 75 MB, packs to
# 16.8 MB at xz's preset 6, which stayed behind, and to 8.1 MB at 9)
flat_trace() {
  f=$(find "$1" -name '*.xplane.pb' 2>/dev/null | head -n 1)
  [ -n "$f" ] && pack_out "$2.xz" 9 < "$f"
}
# the first of the given --xla_gpu_command_buffer_update_mode values that this jaxlib's flag parser accepts
# (an unknown value aborts XLA at start-up; the parse is the same on the CPU backend, so no GPU is needed)
accepted_update_mode() {
  for value in "$@"; do
    if XLA_FLAGS="--xla_gpu_command_buffer_update_mode=$value" JAX_PLATFORMS=cpu \
        python -c 'import jax; jax.numpy.zeros(1).block_until_ready()' > /dev/null 2>&1; then
      echo "$value"; return
    fi
  done
}
# the scene travels once (its own call) and is kept outside the checkout, which each call replaces
SCENE=${SCENE:-/root/scene/00}
if [ -d .gpu_scene/00 ] && [ ! -d "$SCENE" ]; then mkdir -p "$(dirname "$SCENE")" && cp -r .gpu_scene/00 "$SCENE"; fi
case "$part" in
  latency)  # XLA's attention (as measured 2026-12-15: --attention-impl xla; the configs now default to auto = cuDNN),
    # then semanticvla at batch 1 with cuDNN attention
    timeout 420 python -m bench.latency --torch --configs "${CONFIGS:-semanticvla,semanticvla_lite}" \
      --batches 1,8,64 --runs 50 --attention-impl xla \
      --out "$OUT/latency.jsonl" > "$OUT/latency.log" 2>&1
    echo "latency exit $?" >> "$OUT/status.txt"
    timeout 120 python -m bench.latency --part jax --configs semanticvla --attention-impl cudnn --batches 1 --runs 50 \
      --out "$OUT/latency.jsonl" > "$OUT/latency_cudnn.log" 2>&1
    echo "latency cudnn exit $?" >> "$OUT/status.txt"
    ;;
  latency-probe)  # semanticvla batch 1: XLA's command buffers (CUDA graphs) on vs off, separate vs fused LLM
    # projections, each with a profile
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.8  # room for a sim-warm beside it
    # (docs/BENCHMARKS.md, "Batch 1 on an H200"); summarise here: python -m bench.profile_summary DIR --calls 5
    # PROBE_MODES / PROBE_INT8=0 / PROBE_PROJECTIONS=fused shrink it to what device time is left (each
    # mode: about 60-80 s per layout); PROBE_PACK=both also measures each layout with its vectors packed
    # (deploy.pack_vectors: 540 weight arrays instead of 1,395)
    for mode in ${PROBE_MODES:-default off}; do
      # (mode cublas: command buffers on, XLA's Triton GEMMs off, so every matmul goes to cuBLAS)
      flags=""; [ "$mode" = off ] && flags="--xla_gpu_enable_command_buffer="
      case "$mode" in cublas*) flags="--xla_gpu_enable_triton_gemm=false" ;; esac
      # (mode cublaslt: that, with XLA's GEMMs through cuBLASLt, whose algorithms XLA's autotuner then picks from)
      [ "$mode" = cublaslt ] && flags="--xla_gpu_enable_triton_gemm=false --xla_gpu_enable_cublaslt=true"
      # (mode exhaustive: XLA's Triton GEMMs on, as in default, with the autotuner searching every tiling it
      # knows, split-K ones among them, against cuBLAS for each GEMM shape; the batch-1 LLM GEMMs stream their
      # weights at 33-65% of the card's bandwidth under cuBLAS)
      [ "$mode" = exhaustive ] && flags="--xla_gpu_exhaustive_tiling_search=true"
      # (cublas-never / cublas-skiptemp / cublas-capture: also an XLA command buffer update mode that
      # records the CUDA graph once against stable virtual addresses and remaps the buffers under it,
      # instead of updating its nodes when a buffer moves; the JSON line's fresh_inputs_check shows the
      # actions still follow the inputs. The names differ between XLA versions, so each mode takes the
      # first value this jaxlib accepts (jaxlib 0.10: NEVER_UPDATE / CAPTURE_CMD_NEVER_UPDATE; 0.11:
      # SKIP_PROFILED, parameters, temporaries and outputs remapped after 3 profiled calls / SKIP_TEMP,
      # temporaries only); a mode this jaxlib has no value for is skipped, with a line in status.txt)
      update_mode=""
      case "$mode" in
        cublas-never) update_mode=$(accepted_update_mode SKIP_PROFILED NEVER_UPDATE) ;;
        cublas-skiptemp) update_mode=$(accepted_update_mode SKIP_TEMP) ;;
        cublas-capture) update_mode=$(accepted_update_mode CAPTURE_CMD_NEVER_UPDATE) ;;
      esac
      # (cublas-concurrent: the CUDA graph built as a DAG of the commands' buffer dependencies,
      # --xla_gpu_command_buffer_scheduling_mode=CONCURRENT, instead of XLA's default LHS order, which
      # serialises independent kernels: the DINOv2 and SigLIP towers' blocks between two fusion points
      # could then run side by side)
      # (for the timed forward's compile alone: as a process-wide XLA_FLAGS the encoder's program asked for 39 GiB
      # more and ran out of memory on an 80 GB H100)
      forward_options=""; [ "$mode" = cublas-concurrent ] && forward_options=xla_gpu_command_buffer_scheduling_mode=CONCURRENT
      case "$mode" in cublas-concurrent) ;; cublas-*)
        if [ -z "$update_mode" ]; then echo "latency-probe $mode skipped: this jaxlib has no such update mode" >> "$OUT/status.txt"; continue; fi
        flags="$flags --xla_gpu_command_buffer_update_mode=$update_mode" ;;
      esac
      # each mode: the LLM's separate q/k/v, gate/up weights, then the fused layout (llama.fuse_projections)
      # PROBE_VLOG=1: XLA logs each command buffer update (how many allocations moved, how many commands
      # were re-recorded and how long it took) into the mode's log
      vlog=""; [ -n "${PROBE_VLOG:-}" ] && vlog="TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=command_buffer_thunk=3,command_buffer_cmd=1"
      # first the host cost per jitted argument under the same flags (bench/dispatch_cost.py, ~10 s)
      XLA_FLAGS="$flags" timeout 60 python -m bench.dispatch_cost --out "$OUT/dispatch_cost_$mode.jsonl" \
        > /dev/null 2>&1 || echo "dispatch_cost $mode failed" >> "$OUT/status.txt"
      # (PROBE_TIMEOUT: seconds per mode; in mode exhaustive the forward had not compiled after 220 s, H100 2026-12-25)
      env $vlog XLA_FLAGS="$flags" timeout "${PROBE_TIMEOUT:-200}" python -m bench.latency --part jax --configs semanticvla --attention-impl cudnn \
        --batches 1 --runs 50 --projections "${PROBE_PROJECTIONS:-separate,fused}" --pack-vectors "${PROBE_PACK:-no}" \
        ${PROBE_CACHE:+--cache-instruction} ${forward_options:+--forward-xla-options $forward_options} --profile "/root/prof_$mode" \
        --out "$OUT/latency_probe.jsonl" > "$OUT/latency_$mode.log" 2>&1
      echo "latency-probe $mode exit $?" >> "$OUT/status.txt"
      flat_trace "/root/prof_$mode/semanticvla_b1" "$OUT/semanticvla_b1_cmdbuf_$mode.xplane.pb"
      flat_trace "/root/prof_$mode/semanticvla_b1_fused" "$OUT/semanticvla_b1_fused_cmdbuf_$mode.xplane.pb"
      flat_trace "/root/prof_$mode/semanticvla_b1_fused_packed" "$OUT/semanticvla_b1_fused_packed_cmdbuf_$mode.xplane.pb"
      # (PROBE_CACHE=1: the instruction encoded once, outside the timed call; one more profile per layout)
      flat_trace "/root/prof_$mode/semanticvla_b1_fused_packed_cached" "$OUT/semanticvla_b1_fused_packed_cached_$mode.xplane.pb"
    done
    # weight-only int8 (half the weight bytes; its action error against bf16 is in the JSON line)
    # PROBE_INT8_MODES: default (XLA picks cuBLAS or Triton per GEMM; where it picks cuBLAS the int8 weights
    # are presumably widened to bf16 by a fusion of their own first, the suspected cause of int8's 22.1 ms)
    # and/or tritonany (every GEMM Triton can take goes to a Triton fusion, which can fuse the int8 -> bf16
    # convert into the GEMM's operand load); an XLA that rejects the flag aborts that mode at start-up (its
    # exit status in status.txt) and the next mode runs; pallas: the int8 GEMMs in svla_jax/models/int8_matmul.py's
    # Triton kernel, which reads the int8 bytes (the bf16 GEMMs left, heads and projectors, on cuBLAS)
    if [ "${PROBE_INT8:-1}" = 1 ]; then
      for mode in ${PROBE_INT8_MODES:-pallas default}; do
        flags=""; impl=xla; layers=${PROBE_INT8_LAYERS:-all}
        [ "$mode" = tritonany ] && flags="--xla_gpu_triton_gemm_any=true"
        # (pallas: auto, so only weight-bound products, <= 256 rows, take the kernel; by default the LLM's
        # layers alone are int8, the only weight-bound GEMMs at batch 1)
        [ "$mode" = pallas ] && flags="--xla_gpu_enable_triton_gemm=false" && impl=auto && layers=${PROBE_INT8_LAYERS:-llm}
        # (and, where `bash bench/gpu_run.sh int8-gemm` ran first in this call, its fastest tiling per shape)
        tilings=""; [ "$mode" = pallas ] && grep '"int8 pallas"' "$OUT/int8_matmul.jsonl" 2>/dev/null | grep -q us_per_gemm \
          && tilings="$OUT/int8_matmul.jsonl"
        XLA_FLAGS="$flags" timeout 150 python -m bench.latency --part jax --configs semanticvla --attention-impl cudnn --int8 \
          --int8-matmul $impl --int8-layers $layers ${tilings:+--int8-tilings $tilings} \
          --projections fused --pack-vectors "${PROBE_PACK:-no}" ${PROBE_CACHE:+--cache-instruction} --batches 1,8 --runs 50 \
          --profile "/root/prof_int8_$mode" --out "$OUT/latency_probe.jsonl" > "$OUT/latency_int8_$mode.log" 2>&1
        echo "latency-probe int8 $mode exit $?" >> "$OUT/status.txt"
        # the batch-1 trace's folder (named after the layout: semanticvla_b1_fused[_packed][_cached])
        trace=$(ls -d "/root/prof_int8_$mode"/semanticvla_b1_* 2>/dev/null | head -n 1)
        [ -n "$trace" ] && flat_trace "$trace" "$OUT/semanticvla_b1_int8_$mode.xplane.pb"
      done
    fi
    ;;
  int8-gemm)  # the LLM's four batch-1 GEMMs: bf16, int8 widened by XLA, int8 in the Pallas kernel over tilings
    # (INT8_GEMM_ARGS: e.g. "--tilings auto,128x128x64x8x3x2 --runs 20" for a shorter sweep)
    # GEMM_FLAGS: XLA_FLAGS sets separated by ';', one run each, their lines side by side in int8_matmul.jsonl
    # (each line names its flags); default: one run under the caller's XLA_FLAGS. E.g. cuBLAS against XLA's
    # Triton GEMMs with the autotuner's exhaustive tiling search (split-K tilings among them), bf16 only:
    #   GEMM_FLAGS="--xla_gpu_enable_triton_gemm=false;--xla_gpu_exhaustive_tiling_search=true" \
    #   INT8_GEMM_ARGS="--runs 20 --no-pallas" bash bench/gpu_run.sh int8-gemm
    IFS=';' read -ra flag_sets <<< "${GEMM_FLAGS:-${XLA_FLAGS:-}}"
    [ "${#flag_sets[@]}" = 0 ] && flag_sets=("")
    for n in "${!flag_sets[@]}"; do
      # (INT8_GEMM_TIMEOUT: seconds per pass; under --xla_gpu_exhaustive_tiling_search=true 240 s covered the
      # autotuning of qkv_proj alone on an H100, 2026-12-25)
      XLA_FLAGS="${flag_sets[$n]}" timeout "${INT8_GEMM_TIMEOUT:-240}" python -m bench.int8_matmul --rows 128 ${INT8_GEMM_ARGS:-} \
        --out "$OUT/int8_matmul.jsonl" >> "$OUT/int8_matmul.log" 2>&1
      echo "int8-gemm [${flag_sets[$n]}] exit $?" >> "$OUT/status.txt"
    done
    ;;
  train)  # 0.8: leaves room for a sim-warm process started beside it (on an 80 GB H100 alone: TRAIN_MEM_FRACTION=0.95)
    export XLA_PYTHON_CLIENT_MEM_FRACTION=${TRAIN_MEM_FRACTION:-0.8}
    # measured on an H200: jax 206-253 s (compile 164-190 s), torch_full 37 s, jax_llm + torch 63 s.
    # WHICH=jax,torch_full,jax_llm,torch gives the LLM-alone pair too; the default compares cuDNN flash
    # attention with XLA's on the full pipeline against its PyTorch reference (cuDNN first: XLA's was
    # measured on 2026-12-15 and 2026-12-16; cuDNN on an H100 on 2026-12-16, after the odd-length fix)
    # TRAIN_TIMEOUT / WHICH shrink the part to what device time is left (about 200 s per JAX measurement)
    # first, cuDNN attention against XLA's at the step's shapes (values, gradients, time; ~30 s)
    # (ATTENTION_CHECK=0 skips it)
    if [ "${ATTENTION_CHECK:-1}" = 1 ]; then
      timeout 90 python -m bench.attention_check --out "$OUT/attention_check.jsonl" > "$OUT/attention_check.log" 2>&1
      echo "attention_check exit $?" >> "$OUT/status.txt"
    fi
    # (TRAIN_PROFILE=0: no profile of the first run's steps, so no trace to pack into $OUT)
    profile_arg=""; [ "${TRAIN_PROFILE:-1}" = 1 ] && profile_arg="--profile /root/prof_train"
    timeout "${TRAIN_TIMEOUT:-500}" python -m bench.train_step --which "${WHICH:-torch_full,jax_cudnn,jax}" --batch 16 --steps 10 \
      --timeout 300 $profile_arg --out /root/train_out > "$OUT/train_step.log" 2>&1
    echo "train_step exit $?" >> "$OUT/status.txt"
    cp /root/train_out/summary.json "$OUT/train_summary.json"  # (at most 8 files come back: not each <which>.json)
    # a same-machine baseline: the cuDNN step once more with other bench.train_step flags (~230 s each)
    train_baseline() {  # NAME FLAGS...: train_step_NAME.log, train_summary_NAME.json
      name=$1; shift
      timeout 280 python -m bench.train_step --which jax_cudnn "$@" --batch 16 --steps 10 --timeout 270 \
        --out "/root/train_out_$name" > "$OUT/train_step_$name.log" 2>&1
      echo "train_step baseline $name exit $?" >> "$OUT/status.txt"
      cp "/root/train_out_$name/summary.json" "$OUT/train_summary_$name.json"
    }
    # BASELINE_MULTIPLE=1: model.sequence_multiple=1 (no token padding), for the aligned token counts
    [ -n "${BASELINE_MULTIPLE:-}" ] && train_baseline base --sequence-multiple "$BASELINE_MULTIPLE"
    # LORA_BASELINE=1: LoRA's backward left to autodiff (model.lora.backward=autodiff: the transpose + convert
    # per adapter gradient that lora.low_rank_update removes)
    [ -n "${LORA_BASELINE:-}" ] && train_baseline lora_autodiff --lora-backward autodiff
    # LORA_SEPARATE=1: the adapter's GEMMs kept apart from the base layer's (model.lora.separate_gemms=True, the
    # byte count's steps 2 and 4; the default until 2026-12-22's H100 run timed it 1.9% slower)
    [ -n "${LORA_SEPARATE:-}" ] && train_baseline lora_separate --lora-separate-gemms on
    # TRAIN_XLA_VARIANT="FLAGS[;FLAGS...]": the cuDNN step once more under each XLA_FLAGS set, in order
    # (e.g. "--xla_gpu_enable_triton_gemm=false;--xla_gpu_enable_cublaslt=true"): train_summary_xla_variant_N.json,
    # each result's xla_flags naming its set; each set adds a log and a summary, and at most 8 files come back
    # from $OUT (with gpu.csv, status.txt and the first run's two: 2 sets, TRAIN_PROFILE=0)
    if [ -n "${TRAIN_XLA_VARIANT:-}" ]; then
      IFS=';' read -ra train_flag_sets <<< "$TRAIN_XLA_VARIANT"
      for n in "${!train_flag_sets[@]}"; do
        (export XLA_FLAGS="${train_flag_sets[$n]}"; train_baseline "xla_variant_$((n + 1))")
      done
    fi
    # BASELINE_TREE=DIR: the same step from an earlier commit's code, on the same machine: DIR is a git worktree
    # of it, carried with the call (git worktree add .baseline_tree REV; echo .baseline_tree >> .git/info/exclude;
    # git -C .baseline_tree rev-parse --short HEAD > .baseline_tree/REV; carry [".baseline_tree", ".gpu_site"]);
    # `python -m` puts DIR first on the path, before this checkout
    [ -n "${BASELINE_TREE:-}" ] && (cd "$BASELINE_TREE" && train_baseline "tree_$(cat REV 2>/dev/null || git rev-parse --short HEAD 2>/dev/null || echo unknown)")
    for which in jax_cudnn jax jax_llm; do flat_trace "/root/prof_train/$which" "$OUT/train_$which.xplane.pb"; done
    ;;
  sim-warm)  # compile MJX-warp's kernels (~250 s on a fresh machine, CPU-bound) into ~/.cache/warp in the
    # background (a new process session outlives the call), while another part measures; no GPU preallocation
    export MUJOCO_GL=egl XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=0.1
    setsid nohup python -m bench.sim_speed --scene-dir "$SCENE" --worlds 64 --image-size 128 --steps 2 \
      --solver default,fast --physics-only --out /root/sim_warm.json > /root/sim_warm.log 2>&1 < /dev/null &
    echo "sim-warm started" >> "$OUT/status.txt"
    ;;
  sim)
    # a sim-warm still compiling: wait for it (at most 5 minutes) rather than compile the same kernels twice
    for _ in $(seq 60); do pgrep -f "out /root/sim_warm.json" > /dev/null || break; sleep 5; done
    [ -e /root/sim_warm.log ] && cp /root/sim_warm.log /root/sim_warm.json "$OUT/" 2>/dev/null
    # no preallocation: Warp allocates its buffers and CUDA graphs outside XLA's pool, and the 10% that
    # this script's 90% pool (XLA_PYTHON_CLIENT_MEM_FRACTION, set at the top) leaves on an 80 GB H100 is
    # too little at 2048 worlds (2026-12-22: "Warp CUDA error 2: out of memory" in
    # wp_cuda_graph_create_exec; the H200's 14 GB sufficed)
    export MUJOCO_GL=egl XLA_PYTHON_CLIENT_PREALLOCATE=false
    # SIM_RENDER_CACHE: on,off (default) times the static background cache against full traces
    # SIM_NJMAX: constraint rows per world, comma list (default 1024), e.g. 1024,512
    # SIM_LS_ITERATIONS: line-search iteration caps, comma list (default: the scene's, 50), e.g. 50,10
    # SIM_JACOBIAN: constraint Jacobian layouts, comma list (default: the scene's, auto = sparse), e.g. dense,auto
    # SIM_SLEEP: MuJoCo island sleeping, comma list of on/off (default: the scene's, off), e.g. on,off: bodies at
    # rest drop out of the solve (CPU, 8 worlds, settled objects: 270 -> 48 constraint rows, 625 -> 13 contacts)
    # SIM_CCD_ITERATIONS: GJK/EPA's iteration cap in convex collision, comma list (default: the scene's, 35), e.g.
    # 35,12 (MJX-warp compiles it into its narrowphase kernels: a new value compiles them on the machine)
    # SIM_MESH_BVH: the renderer's mesh BVH builders, comma list (default: mujoco_warp's cuBQL), e.g. default,sah;
    # SIM_RENDER_BLOCK_DIM: the render megakernel's threads per block, comma list (default: render.RENDER_BLOCK_DIM,
    # 32; 0: mujoco_warp's 64), e.g. 32,64;
    # SIM_LEAF_SIZE: triangles per mesh BVH leaf, comma list (default: render.RENDER_MESH_BVH_LEAF_SIZE, 1;
    # 0: mujoco_warp's 2), e.g. 1,0
    # SIM_PHYSICS=off: no physics-only rollouts after the rendered ones (on by default)
    # SIM_STEPS: control steps per timed rollout (default 10); SIM_SETTLE: untimed no-op steps before it
    # (eval.main's wait steps are 10: the objects at rest, asleep with SIM_SLEEP=on, as when a policy acts)
    # SIM_WORLDS / SIM_SOLVERS / SIM_TIMEOUT fit it to the device time left (the first pairs measure first)
    timeout "${SIM_TIMEOUT:-560}" python -m bench.sim_speed --scene-dir "$SCENE" --worlds "${SIM_WORLDS:-2048,512,64}" \
      --image-size 128 --steps "${SIM_STEPS:-10}" --settle-steps "${SIM_SETTLE:-0}" --substep split \
      --solver "${SIM_SOLVERS:-default,fast}" $([ "${SIM_PHYSICS:-on}" = on ] && echo --physics-only) \
      --render-cache "${SIM_RENDER_CACHE:-on,off}" --constraints-per-world "${SIM_NJMAX:-1024}" \
      --mesh-bvh "${SIM_MESH_BVH:-default}" ${SIM_RENDER_BLOCK_DIM:+--render-block-dim "$SIM_RENDER_BLOCK_DIM"} \
      ${SIM_LEAF_SIZE:+--mesh-bvh-leaf-size "$SIM_LEAF_SIZE"} \
      ${SIM_LS_ITERATIONS:+--ls-iterations "$SIM_LS_ITERATIONS"} \
      ${SIM_JACOBIAN:+--jacobian "$SIM_JACOBIAN"} ${SIM_SLEEP:+--sleep "$SIM_SLEEP"} \
      ${SIM_CCD_ITERATIONS:+--ccd-iterations "$SIM_CCD_ITERATIONS"} \
      --groups "${SIM_GROUPS:-1}" --streams "${SIM_STREAMS:-off}" ${SIM_HLO:+--hlo-dir /root/hlo} \
      ${SIM_PROFILE:+--profile /root/prof_sim} ${SIM_PROFILE_ALL:+--profile-all} --out "$OUT/sim_speed.json" > "$OUT/sim_speed.log" 2>&1
    echo "sim_speed exit $?" >> "$OUT/status.txt"
    # SIM_GROUPS=1,2 SIM_STREAMS=on,off: the worlds also split into envs stepped in turn, or each on a GPU
    # stream of its own (bench/gpu_streams.py); SIM_HLO=1 brings back each rendered rollout's optimised HLO
    # (where XLA placed the streams' async starts and dones), xz-compressed
    if [ -n "${SIM_HLO:-}" ]; then for f in /root/hlo/*.hlo; do [ -f "$f" ] && pack_out "$OUT/$(basename "$f").xz" 6 < "$f"; done; fi
    # SIM_PROFILE=1: a trace of the first measurement's rollout (python -m bench.profile_summary DIR --calls 1)
    # (SIM_PROFILE_ALL=1 as well: one trace per measurement, each as sim_<label>.xplane.pb.xz; e.g. the streams
    # question, whether two groups' kernels overlap in time: SIM_GROUPS=2 SIM_STREAMS=off,on SIM_PROFILE=1
    # SIM_PROFILE_ALL=1, about 8 MB each at 2048 worlds)
    if [ -n "${SIM_PROFILE_ALL:-}" ]; then
      for d in /root/prof_sim/*/; do [ -d "$d" ] && flat_trace "$d" "$OUT/sim_$(basename "$d").xplane.pb"; done
    elif [ -n "${SIM_PROFILE:-}" ]; then flat_trace /root/prof_sim "$OUT/sim.xplane.pb"; fi
    # SIM_SAVE_WARP_CACHE=1: Warp's compiled kernels (~280-380 s of compiling on a fresh machine) come back as
    # warp_cache.tar.xz (or its .part.NN); `cat` them into .warp_cache/warp_cache.tar.xz here and
    # bench/gpu_bundle.sh sends them along, so gpu_install.sh restores them and the next machine skips it
    if [ -n "${SIM_SAVE_WARP_CACHE:-}" ]; then
      cache=${WARP_CACHE_PATH:-$HOME/.cache/warp}
      # preset 6, not the traces' 9: its smaller blocks keep all cores busy on ~40 MB (preset 9's 192 MiB
      # blocks run on one)
      tar cf - -C "$cache" . | pack_out "$OUT/warp_cache.tar.xz" 6
      echo "warp cache: $(du -sh "$cache" | cut -f1) as $(du -ch "$OUT"/warp_cache.tar.xz* | tail -1 | cut -f1) packed" >> "$OUT/status.txt"
    fi
    ;;
  render)  # the render alone at 2048 worlds (bench/render_speed.py): the default cached renderer, the full trace,
    # and cached ones with RENDER_MESH_BVH x RENDER_BLOCK_DIM x RENDER_LEAF_SIZE (default default x 32,64 x
    # render.RENDER_MESH_BVH_LEAF_SIZE, 1: the renderer's 32 threads per block against mujoco_warp's 64, 1 triangle
    # per BVH leaf; e.g. default,sah x 32,128 x 0,4: Warp's SAH mesh BVHs, 128 threads, 4 per leaf; 0 is
    # mujoco_warp's), timed in alternation, with their pixel diffs
    export MUJOCO_GL=egl XLA_PYTHON_CLIENT_PREALLOCATE=false
    timeout "${RENDER_TIMEOUT:-420}" python -m bench.render_speed --scene-dir "$SCENE" \
      --worlds "${RENDER_WORLDS:-2048}" --image-size 128 --rounds "${RENDER_ROUNDS:-5}" --repeats 3 \
      --mesh-bvh "${RENDER_MESH_BVH:-default}" --render-block-dim "${RENDER_BLOCK_DIM:-32,64}" \
      ${RENDER_LEAF_SIZE:+--mesh-bvh-leaf-size "$RENDER_LEAF_SIZE"} --out "$OUT/render_speed.json" > "$OUT/render_speed.log" 2>&1
    echo "render_speed exit $?" >> "$OUT/status.txt"
    ;;
  eval)
    export MUJOCO_GL=egl
    # eval.main reads <sim-cache>/<suite>/<task>/: the bundle's one entry (gpu_install.sh) under that layout
    # (and any further entry gpu_install.sh restored: /root/scene/NN is LIBERO-Spatial task NN)
    mkdir -p /root/simcache/spatial
    for scene in /root/scene/[0-9][0-9]; do ln -sfn "$scene" "/root/simcache/spatial/${scene##*/}"; done
    # EVAL_SOLVERS: eval.main --solver presets, space list, run in order (a preset named twice runs twice, the
    # second time from JAX's persistent compilation cache; SVLA_COMPILE_CACHE=off runs every one cold);
    # EVAL_TASKS: LIBERO-Spatial task ids (default 0; each needs its scene entry); EVAL_TRIALS (<= 50 packaged
    # initial states); EVAL_ARGS: more eval.main flags (e.g. --workers-per-device 2); EVAL_TAG: a prefix of
    # the runs' names, for a second `eval` in one call. status.txt has each run's wall time, set-up included
    run=0
    for solver in ${EVAL_SOLVERS:-default fast}; do
      run=$((run + 1)); name="${EVAL_TAG:-}${run}_$solver"; start=$SECONDS
      timeout "${EVAL_TIMEOUT:-240}" python -m eval.main --checkpoint "${EVAL_CHECKPOINT:-runs/demo/run}" \
        --suite spatial --tasks "${EVAL_TASKS:-0}" --trials "${EVAL_TRIALS:-50}" --sim-cache /root/simcache \
        --solver "$solver" --no-progress --out "/root/eval/$name" ${EVAL_ARGS:-} > "$OUT/eval_$name.log" 2>&1
      echo "eval $name exit $? wall $((SECONDS - start)) s (tasks ${EVAL_TASKS:-0}; ${EVAL_ARGS:-})" >> "$OUT/status.txt"
      cat "/root/eval/$name/results.jsonl" >> "$OUT/eval_results.jsonl" 2>/dev/null
    done
    # the pictures and summaries of every run as one file (the call returns at most 8)
    tar cf "$OUT/eval.tar" -C /root/eval . 2>/dev/null
    ;;
  learn)
    export MUJOCO_GL=egl XLA_PYTHON_CLIENT_PREALLOCATE=false
    unset XLA_PYTHON_CLIENT_MEM_FRACTION  # the demo and eval workers share the GPU with Warp's own buffers
    suite=${LEARN_SUITE:-spatial}
    config=${LEARN_CONFIG:-configs/semanticvla.py:small}
    tag=${LEARN_TAG:-$(basename "${config%%:*}" .py)_${config##*:}}
    data=/root/learn/data; run=/root/learn/$tag
    for stage in ${LEARN_STAGES:-demos train eval export}; do
      start=$SECONDS
      case "$stage" in
        probe)  # the data pipeline alone at the small config's shapes (256 px JPEGs to 128 px, batch 128), augmenting
          # in the host's threads (OpenCV) and on the GPU (svla_jax.data.device_augment): does it keep the step fed?
          for where in host device; do
            timeout 300 python -m bench.data --stored-size 256 --image-size 128 --batch-size 128 --batches 40 \
              --episodes 32 --augment-on "$where" >> "$OUT/data_probe.jsonl" 2> "$OUT/data_probe.log"
          done
          code=$?; cat "$OUT/data_probe.jsonl" ;;
        demos)  # DEMO_EPISODES per task (50), DEMO_IMAGE_SIZE (256, the protocol's), DEMO_WORKERS processes (5)
          timeout "${DEMO_TIMEOUT:-420}" python -m svla_jax.sim.demos --suite "$suite" --sim-cache /root/simcache \
            --episodes-per-task "${DEMO_EPISODES:-50}" --image-size "${DEMO_IMAGE_SIZE:-256}" \
            --workers "${DEMO_WORKERS:-5}" --out "$data" --no-progress > "$OUT/demos_$suite.log" 2>&1
          code=$?; cp "$data/demos_$suite.json" "$OUT/" 2>/dev/null ;;
        train)  # TRAIN_TIMEOUT seconds at most; SIGTERM saves the step in flight, and the next call resumes it.
          # TRAIN_SECONDS: size the run (num_steps = decay_steps) to what fits that long: the data pipeline's
          # pace measured first (30 batches at the small config's shapes, augmented where train.main will: on
          # the GPU), capped at TRAIN_MAX_STEPS_PER_S
          sized=""
          if [ -n "${TRAIN_SECONDS:-}" ] && [ ! -d "$run/checkpoints" ]; then
            rate=$(timeout 120 python -m bench.data --stored-size 256 --image-size 128 --batch-size 128 --batches 30 \
              --episodes 32 2>> "$OUT/data_probe.log" | tee -a "$OUT/data_probe.jsonl" \
              | python3 -c "import json,sys; print(json.loads(sys.stdin.read().splitlines()[-1])['samples_per_s'])")
            steps=$(python3 -c "print(int(min(${rate:-600} / 128, ${TRAIN_MAX_STEPS_PER_S:-30}) * $TRAIN_SECONDS * 0.85) // 50 * 50)")
            sized="--config.train.num_steps=$steps --config.train.decay_steps=$steps"
            echo "train: data pipeline $rate samples/s -> $steps steps in $TRAIN_SECONDS s" >> "$OUT/status.txt"
          fi
          timeout "${TRAIN_TIMEOUT:-480}" python -m train.main --config "$config" --workdir "$run" --no_progress \
            --config.data.data_dir="$data" --config.data.datasets="libero_${suite}_no_noops" \
            $sized ${TRAIN_ARGS:-} > "$OUT/train_$tag.log" 2>&1
          code=$?; cp "$run/metrics.jsonl" "$run/training_curve.png" "$OUT/" 2>/dev/null ;;
        eval)  # the protocol (SPEC section 4) on every task of the suite, EVAL_WORKERS processes sharing the GPU
          timeout "${EVAL_TIMEOUT:-480}" python -m eval.main --checkpoint "$run" --suite "$suite" \
            --sim-cache /root/simcache --workers-per-device "${EVAL_WORKERS:-5}" --no-progress \
            --out "$run/eval_$suite" ${EVAL_ARGS:-} > "$OUT/eval_$tag.log" 2>&1
          code=$?
          cp "$run/eval_$suite/summary.json" "$run/eval_$suite/success_rates.png" "$OUT/" 2>/dev/null
          tar cf - -C "$run" "eval_$suite" | xz -T0 > "$OUT/eval_$tag.tar.xz" ;;
        export)  # the latest checkpoint without its optimizer state, in bfloat16, in parts that come back
          rm -rf /root/learn/export && python -m eval.export --checkpoint "$run" --out /root/learn/export \
            --dtype bfloat16 --command "train.main --config $config (bench/gpu_run.sh learn)" > "$OUT/export.log" 2>&1
          code=$?; tar cf - -C /root/learn export | pack_out "$OUT/export_$tag.tar.xz" 0 ;;
        *) echo "unknown LEARN_STAGES entry $stage" >> "$OUT/status.txt"; continue ;;
      esac
      echo "learn $stage exit $code wall $((SECONDS - start)) s" >> "$OUT/status.txt"
    done
    ;;
  *) echo "usage: bash bench/gpu_run.sh {latency|latency-probe|int8-gemm|train|sim-warm|sim|render|eval|learn}" >&2; exit 2 ;;
esac
tail -n 5 "$OUT"/*.log
cat "$OUT/status.txt"
# A device call brings back at most 8 files of at most 16 MiB each. The probe writes 11, and on
# 2026-12-22 the cuBLAS mode's profile was among those left behind. Past 8, the logs, gpu.csv and
# status.txt travel as one xz archive (already printed above), so the results and traces come back.
# A file over 16 MiB stays behind too (sim_speed.log, with Warp's per-step solver warnings, on 2026-12-22)
find "$OUT" -type f -size +15M ! -name '*.xz' -exec xz -T0 {} \;
files=$(find "$OUT" -type f | wc -l)
if [ "$files" -gt 8 ]; then
  (cd "$OUT" && tar -cJf logs.tar.xz -- *.log gpu.csv status.txt 2>/dev/null && rm -f -- *.log gpu.csv status.txt)
  echo "$files files under \$OUT: logs, gpu.csv and status.txt packed into logs.tar.xz"
fi
