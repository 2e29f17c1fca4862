#!/usr/bin/env bash
# Pack what the GPU machine's sim benchmark needs into few transfers (.whl/b1..bN, <= 50 MB each: 3 with Warp's cache),
# instead of the four that ../shared/gpu/wheels.sh's folders and the scene's parts take:
#   bash bench/gpu_bundle.sh [SCENE_DIR]   (default ~/.cache/svla_jax/sim/spatial/00; ~6 min on 2 cores)
# The wheels are unpacked here and re-compressed as one xz tar (zip's deflate leaves warp.so at 115 MB;
# warp-lang's CPU compiler warp-clang.so and its examples are dropped: a CUDA run never loads them, and
# warp only loads warp-clang.so when present). Send each folder with one call, back to back:
#   carry [".whl/bN"]: mkdir -p /root/whl && cp .whl/bN/* /root/whl/
# then bash bench/gpu_install.sh (it unpacks into /tmp/site and /root/scene/00).
# With .warp_cache/warp_cache.tar.xz present (Warp's compiled CUDA kernels, brought back by
# `SIM_SAVE_WARP_CACHE=1 bash bench/gpu_run.sh sim`: cat its warp_cache.tar.xz* there; or compiled for sm_90
# on this machine by `python -m bench.warp_aot -- <the GPU call's sim_speed settings>`), it travels too,
# in the same folders (3 of 48.5 MB on 2026-12-24), and gpu_install.sh restores it to ~/.cache/warp: the first
# call then loads the kernels instead of compiling them for ~280-380 s (warp-lang's version must be the same;
# from bench.warp_aot, 55 of 60 modules loaded and 5 compiled in 6.5 s on an H100).
set -euo pipefail
scene=${1:-$HOME/.cache/svla_jax/sim/spatial/00}
[ -f "$scene/model.mjb" ] || { echo "no $scene/model.mjb: build the scene cache first (python -m svla_jax.sim.build_cache)" >&2; exit 2; }
../shared/gpu/wheels.sh mujoco==3.17.0 mujoco-mjx==3.17.0 warp-lang==1.18.0 trimesh==5.2.4 > /dev/null
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/site" "$work/bundle/scene"
cat .whl/c*/warp_lang-*.whl.part.* > "$work/warp_lang.whl"
(cd "$work/site" && unzip -q ../warp_lang.whl && for w in "$OLDPWD"/.whl/c*/*.whl; do unzip -q -o "$w"; done)
rm -rf "$work/site/warp/bin/warp-clang.so" "$work/site/warp/examples"
tar cf - -C "$work/site" . | xz -9 -T0 > "$work/bundle/site.tar.xz"
cp "$scene/meta.json" "$scene/init_states.npy" "$work/bundle/scene/"
xz -T0 -c "$scene/model.mjb" > "$work/bundle/scene/model.mjb.xz"
[ -f .warp_cache/warp_cache.tar.xz ] && cp .warp_cache/warp_cache.tar.xz "$work/bundle/"
tar cf "$work/bundle.tar" -C "$work/bundle" .
# parts of <= 50 MB (a call carries 64 MiB = 67.1 MB, beside the checkout's ~4 MB and .gpu_site's 2 MB), as few
# as that allows (2026-12-24: 145 MB in 3)
parts=$(( ($(stat -c %s "$work/bundle.tar") + 49999999) / 50000000 ))
rm -rf .whl
split -n "$parts" -a 2 "$work/bundle.tar" "$work/bundle.part."
n=0
for part in "$work"/bundle.part.*; do n=$((n + 1)); mkdir -p ".whl/b$n" && mv "$part" ".whl/b$n/"; done
# EXTRA_TASKS="1 2": more LIBERO-Spatial scene entries for `gpu_run.sh eval`'s EVAL_TASKS, one folder each
# (.whl/sN/sceneNN: ~38 MB; send with `cp -r .whl/sN/* /root/whl/`; gpu_install.sh restores /root/scene/NN)
n=0
for task in ${EXTRA_TASKS:-}; do
  entry=$(dirname "$scene")/$(printf %02d "$task")
  [ -f "$entry/model.mjb" ] || { echo "no $entry/model.mjb: python -m svla_jax.sim.build_cache --suite spatial --tasks $task" >&2; exit 2; }
  n=$((n + 1)); dest=".whl/s$n/scene$(printf %02d "$task")"; mkdir -p "$dest"
  cp "$entry/meta.json" "$entry/init_states.npy" "$dest/" && xz -9 -T0 -c "$entry/model.mjb" > "$dest/model.mjb.xz"
done
du -sh .whl/*
