#!/bin/bash
# docs/farm.md: the figures of "Dask"; OUT=folder for the outputs (default /tmp/sssr-farm-bench)
# 12 frames of demo.blend at 128x72, 16 spp: one batch; Dask with 1 and 2 workers, chunks of 3
set -e
cd "$(dirname "$0")/../.."
PY=.venv/bin/python; DASK=.venv/bin/dask
A="--frames 1-12 --resolution 128x72 --samples 16"
rm -rf ${OUT:-/tmp/sssr-farm-bench}; mkdir -p ${OUT:-/tmp/sssr-farm-bench}
/usr/bin/time -f "single batch: %e s" $PY -m sssr_addon.batch demo.blend --out ${OUT:-/tmp/sssr-farm-bench}/single $A --quiet
for n in 1 2; do
  $DASK scheduler --host 127.0.0.1 --port 0 --no-dashboard --scheduler-file ${OUT:-/tmp/sssr-farm-bench}/s$n.json >/dev/null 2>&1 &
  S=$!
  while [ ! -f ${OUT:-/tmp/sssr-farm-bench}/s$n.json ]; do sleep 0.1; done
  ADDR=$($PY -c "import json;print(json.load(open('${OUT:-/tmp/sssr-farm-bench}/s$n.json'))['address'])")
  W=()
  for i in $(seq 1 $n); do $DASK worker $ADDR --nthreads 1 --no-nanny --no-dashboard --host 127.0.0.1 >/dev/null 2>&1 & W+=($!); done
  $PY -c "from distributed import Client; c=Client('$ADDR'); c.wait_for_workers($n, timeout=60); c.close()"
  /usr/bin/time -f "dask $n worker(s), chunks of 3: %e s" $PY -m sssr_addon.batch demo.blend --out ${OUT:-/tmp/sssr-farm-bench}/d$n $A --scheduler $ADDR --chunk 3 --quiet
  kill -9 ${W[@]} $S 2>/dev/null || true
done
