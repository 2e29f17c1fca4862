#!/usr/bin/env bash
# On the GPU machine (bench/gpu_run.sh header): reassemble the split wheels copied into /root/whl,
# install them into /tmp/site (no registry there), and rebuild the scene cache entry sent in parts.
set -e
repo=$(cd "$(dirname "$0")/.." && pwd)
cd /root/whl
# or one bundle in parts (.whl/b1..bN, <= 50 MB each, bench/gpu_bundle.sh): an xz tar of the
# wheels already unpacked (warp-lang without its CPU compiler and examples, which a GPU run never loads) and
# the pure-Python packages, beside scene packs and Warp's kernel cache
# more scene cache entries, one transfer each (a folder sceneNN/ with meta.json, init_states.npy and
# model.mjb.xz, which load_scene reads as it is): /root/scene/NN
for extra in /root/whl/scene[0-9][0-9]; do
  [ -d "$extra" ] || continue
  mkdir -p "/root/scene/${extra#/root/whl/scene}" && cp "$extra"/* "/root/scene/${extra#/root/whl/scene}/"
done
if ls /root/whl/bundle.part.* >/dev/null 2>&1; then
  mkdir -p /root/bundle /tmp/site /root/simcache
  cat /root/whl/bundle.part.* | tar x -C /root/bundle && rm /root/whl/bundle.part.*
  tar xJf /root/bundle/site.tar.xz -C /tmp/site
  # scene packs (svla_jax/sim/scene_pack.py) into the scene cache that eval.main / demos read (--sim-cache)
  for pack in /root/bundle/pack_*; do
    [ -d "$pack" ] && PYTHONPATH="$repo:/tmp/site:${PYTHONPATH:-}" python3 -m svla_jax.sim.scene_pack unpack "$pack" \
      --cache-dir /root/simcache
  done
  # the sim benchmarks read one entry at /root/scene/00: LIBERO-Spatial task 0, where the packs have it
  if [ -d /root/simcache/spatial/00 ] && [ ! -e /root/scene/00 ]; then
    mkdir -p /root/scene && ln -s /root/simcache/spatial/00 /root/scene/00
  fi
  # Warp's compiled kernels from an earlier machine or bench.warp_aot (bench/gpu_bundle.sh), where the bundle has them
  if [ -f /root/bundle/warp_cache.tar.xz ]; then
    cache=${WARP_CACHE_PATH:-$HOME/.cache/warp}
    mkdir -p "$cache" && tar xJf /root/bundle/warp_cache.tar.xz -C "$cache"
  fi
  exit 0
fi
# the scene cache entry, sent in parts beside the wheels (bench/gpu_run.sh reads /root/scene/00)
if ls /root/whl/scene.mjb.xz.part.* >/dev/null 2>&1; then
  mkdir -p /root/scene/00 && cat /root/whl/scene.mjb.xz.part.* > /root/scene/00/model.mjb.xz && rm /root/whl/scene.mjb.xz.part.*
  cp /root/whl/scene/* /root/scene/00/
fi
for first in *.whl.part.aa; do
  [ -e "$first" ] || continue
  base=${first%.part.aa}
  cat "$base".part.* > "$base" && rm "$base".part.*
done
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site /root/whl/*.whl
