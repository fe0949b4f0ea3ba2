#!/bin/bash
# Issue 25's DDPM frontier (docs/results.md): bench/grids/frontier-ddpm.yaml over HTTP, 50
# episodes each from seed 100000, then the retrieval ablations at 1 NFE (the retrieved chunk
# replaced by zeros or a scrambled chunk, in process, same seeds) and the table.
#   bash docs/sweeps/frontier-ddpm/run.sh                      # square_ph and pusht (shipped)
#   bash docs/sweeps/frontier-ddpm/run.sh square_mh=runs/square_mh-ddpm-bundle   # TASK=BUNDLE
# Raw per-episode records go to runs/frontier-ddpm/ (not in git; a rerun resumes and repeats
# no finished episode); the summaries, tables and plots are copied here.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export MUJOCO_GL=disable
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/frontier-ddpm}
PORT=${PORT:-18600}
pairs=("$@")
[ ${#pairs[@]} -eq 0 ] && pairs=(square_ph=models/square_ph pusht=models/pusht)
for pair in "${pairs[@]}"; do
  task=${pair%%=*}; bundle=${pair#*=}
  mkdir -p "$OUT/$task" "$OUT/ablation" "docs/sweeps/frontier-ddpm/$task"
  $PY -m service --bundle "$bundle" --http-port $PORT --grpc-port $((PORT + 51)) \
      > "$OUT/$task/server.log" 2>&1 &
  spid=$!
  trap 'kill $spid 2>/dev/null || true' EXIT
  for i in $(seq 300); do curl -sf http://127.0.0.1:$PORT/readyz >/dev/null && break; sleep 2; done
  $PY -m client.sweep --task "$task" --grid bench/grids/frontier-ddpm.yaml --episodes 50 \
      --num-envs 2 --server http://127.0.0.1:$PORT --out "$OUT/$task" --no-progress
  kill $spid; wait $spid 2>/dev/null || true
  for cfg in "sde-1-s0.5 ragdp-sde 1 --start-sigma 0.5" "warm-1-s0.5 ragdp-warm 1 --start-sigma 0.5" \
             "vp-1 ragdp-vp 10 --leap-ratio 0.9 --base ddim"; do
    set -- $cfg
    name=$1 sampler=$2 steps=$3; shift 3
    for chunk in zeros scrambled; do
      $PY -m bench.ablate_retrieval --bundle "$bundle" --task "$task" --policy ddpm \
          --sampler $sampler --num-steps $steps "$@" --chunk $chunk --episodes 50 --workers 2 \
          --out "$OUT/ablation/$task-$name-$chunk.json" 2>&1 | grep "start noise" | sed "s|^|$task $name $chunk: |"
    done
  done
  cp "$OUT/$task"/*.json "$OUT/$task"/table.md "$OUT/$task"/*.png "docs/sweeps/frontier-ddpm/$task/"
  mkdir -p docs/sweeps/frontier-ddpm/ablation
  cp "$OUT/ablation/$task"-*.json docs/sweeps/frontier-ddpm/ablation/
done
