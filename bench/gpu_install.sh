#!/usr/bin/env bash
# On the GPU machine (bench/gpu_run.sh header): reassemble the split wheels copied into /root/whl,
# install them into /tmp/site (no registry there), and rebuild the scene cache entry sent in parts.
set -e
cd /root/whl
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
