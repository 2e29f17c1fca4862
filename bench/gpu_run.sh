#!/usr/bin/env bash
# The GPU benchmarks, as one `device` call each (10 minutes at most), results under $OUT.
#
#   bash bench/gpu_run.sh model   # issue 7 latency/throughput (JAX + PyTorch eager), issue 5 train step (JAX + PEFT)
#   bash bench/gpu_run.sh sim     # issue 6 MJX env-steps/s at 64/512/2048 worlds, split vs forward+step substeps
#
# Prepare on the development machine first (all git-ignored; name them in the call's `carry`):
#   mkdir -p .gpu_site && cp -r .venv/lib/python3.11/site-packages/{ml_collections,absl} .gpu_site/
#   for the sim part also: a scene cache entry and the MuJoCo wheels (../shared/gpu/wheels.sh):
#     mkdir -p .gpu_scene && cp -r ~/.cache/svla_jax/sim/spatial/00 .gpu_scene/ && xz .gpu_scene/00/model.mjb
#     ../shared/gpu/wheels.sh mujoco==3.17.0 mujoco-mjx==3.17.0 warp-lang==1.18.0
#   send each .whl/cN in its own call (`mkdir -p /root/whl && cp .whl/cN/* /root/whl/`), then run
#   `bash .whl/install.sh && bash bench/gpu_run.sh sim` with carry [.gpu_site, .gpu_scene, .whl].
# Every benchmark appends JSON lines as it measures, so a part cut off by its timeout keeps what it had.
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
export PYTHONPATH="$PWD:$PWD/.gpu_site:/tmp/site:${PYTHONPATH:-}"
export HF_HUB_OFFLINE=1 TF_CPP_MIN_LOG_LEVEL=2 XLA_PYTHON_CLIENT_MEM_FRACTION=0.9
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.csv" 2>&1
part=${1:-model}
case "$part" in
  model)
    timeout 330 python -m bench.latency --torch --attention-impl cudnn --batches 1,8,64 --runs 50 \
      --out "$OUT/latency.jsonl" > "$OUT/latency.log" 2>&1
    echo "latency exit $?" >> "$OUT/status.txt"
    timeout 230 python -m bench.train_step --which jax,torch --batch 16 --steps 10 --out "$OUT" \
      > "$OUT/train_step.log" 2>&1
    echo "train_step exit $?" >> "$OUT/status.txt"
    ;;
  sim)
    export MUJOCO_GL=egl
    timeout 560 python -m bench.sim_speed --scene-dir .gpu_scene/00 --worlds 64,512,2048 --image-size 128 \
      --steps 10 --substep split,forward_step --solver default,fast --physics-only --out "$OUT/sim_speed.json" > "$OUT/sim_speed.log" 2>&1
    echo "sim_speed exit $?" >> "$OUT/status.txt"
    ;;
  *) echo "usage: bash bench/gpu_run.sh {model|sim}" >&2; exit 2 ;;
esac
tail -n 5 "$OUT"/*.log
cat "$OUT/status.txt"
