#!/usr/bin/env bash
# Pack what the GPU machine needs beyond its image into few transfers (.whl/b1..bN, <= 50 MB each):
#   PACK_SUITES="spatial object" bash bench/gpu_bundle.sh      (~8 min on 2 cores; default: spatial)
# - MuJoCo, MJX, Warp and trimesh wheels, unpacked here and re-compressed as one xz tar (zip's deflate leaves
#   warp.so at 115 MB; warp-lang's CPU compiler warp-clang.so and its examples are dropped: a CUDA run never
#   loads them, and warp only loads warp-clang.so when present), with the compiled pieces the TensorFlow-free
#   data pipeline needs there (dm-tree for tensorflow_datasets, google-crc32c for TFRecord CRCs) and the
#   pure-Python packages copied from .venv (tensorflow_datasets without its tests and builders, promise,
#   tensorflow_metadata, toml, immutabledict, ml_collections, absl, tensorboardX);
# - one scene pack per suite of PACK_SUITES (svla_jax/sim/scene_pack.py: a suite's ten scenes in ~45 MB),
#   PACK_TASKS (comma list, default all) of each;
# - Warp's compiled CUDA kernels, where .warp_cache/warp_cache.tar.xz exists (`python -m bench.warp_aot`, or
#   `SIM_SAVE_WARP_CACHE=1 bash bench/gpu_run.sh sim`), so the first simulation there loads them instead of
#   compiling them for 5-6 minutes (warp-lang's version must be the same).
# Send each folder with one call, back to back (carry [".whl/bN"]: mkdir -p /root/whl && cp .whl/bN/* /root/whl/),
# then bash bench/gpu_install.sh: it unpacks the site into /tmp/site, the scene packs into /root/simcache
# (and links /root/scene/00 to LIBERO-Spatial task 0 for the sim benchmarks) and Warp's cache into ~/.cache/warp.
set -euo pipefail
suites=${PACK_SUITES:-spatial}
../shared/gpu/wheels.sh mujoco==3.17.0 mujoco-mjx==3.17.0 warp-lang==1.18.0 trimesh==5.2.4 dm-tree==0.1.10 \
  google-crc32c==1.9.1 > /dev/null
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/site" "$work/bundle"
cat .whl/c*/warp_lang-*.whl.part.* > "$work/warp_lang.whl"
(cd "$work/site" && unzip -q ../warp_lang.whl && for w in "$OLDPWD"/.whl/c*/*.whl; do unzip -q -o "$w"; done)
rm -rf "$work/site/warp/bin/warp-clang.so" "$work/site/warp/examples"
venv_site=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
for package in tensorflow_datasets promise tensorflow_metadata toml immutabledict ml_collections absl tensorboardX; do
  cp -r "$venv_site/$package" "$work/site/"
done
# tfds' dataset builders and tests are most of its 36 MB; the pipeline uses its core, features and protos
(cd "$work/site/tensorflow_datasets" && rm -rf audio graphs image image_classification object_detection \
  question_answering rl_unplugged robotics structured summarization text translate video vision_language \
  testing datasets && find . -name '*_test.py' -delete && find . -name __pycache__ -prune -exec rm -rf {} +)
tar cf - -C "$work/site" . | xz -9 -T0 > "$work/bundle/site.tar.xz"
for suite in $suites; do
  .venv/bin/python -m svla_jax.sim.scene_pack pack --suite "$suite" --tasks "${PACK_TASKS:-all}" \
    --out "$work/bundle/pack_$suite"
done
[ -f .warp_cache/warp_cache.tar.xz ] && cp .warp_cache/warp_cache.tar.xz "$work/bundle/"
tar cf "$work/bundle.tar" -C "$work/bundle" .
# parts of <= 50 MB (a call carries 64 MiB = 67.1 MB, beside the checkout's few MB), as few as that allows
parts=$(( ($(stat -c %s "$work/bundle.tar") + 49999999) / 50000000 ))
rm -rf .whl
split -n "$parts" -a 2 "$work/bundle.tar" "$work/bundle.part."
n=0
for part in "$work"/bundle.part.*; do n=$((n + 1)); mkdir -p ".whl/b$n" && mv "$part" ".whl/b$n/"; done
du -sh .whl/*
