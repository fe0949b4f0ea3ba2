#!/usr/bin/env bash
# Success against delay (issue 32): the shipped EDM and DDPM policies of square_ph and pusht,
# 50 episodes from seed 100000 per configuration, over HTTP, on the simulated clock with a
# fixed delay (--delay-steps: per-seed outcomes that do not depend on this machine's speed).
# Grids: pusht-delay.json (every mode at d = 0, 1, 2, 4, 8 with the default
# request; DDIM/Euler-10 and DPM++-2 at d = 4; 62 configurations, ~1.3 min each here) and
# square_ph-delay.json (the default request: sync at d = 0, every mode at d = 4, prefix and
# async at d = 8; 12 configurations, ~3.6 min each). Resumable: rerun the same command.
#   bash docs/sweeps/realtime/run.sh [OUT_DIR]      (default runs/realtime)
set -euo pipefail
cd "$(dirname "$0")/../../.."
out="${1:-runs/realtime}"
export MUJOCO_GL=disable
py=.venv/bin/python
port=8310
RAGDP_HTTP_PORT=$port RAGDP_GRPC_PORT=$((port + 1)) RAGDP_LOG_LEVEL=warning $py -m service &
server=$!
trap 'kill $server 2>/dev/null; wait $server 2>/dev/null' EXIT
until curl -sf "localhost:$port/readyz" >/dev/null; do sleep 1; done
for task in pusht square_ph; do
  $py -m client.sweep --task "$task" --grid "docs/sweeps/realtime/$task-delay.json" \
    --server "http://127.0.0.1:$port" --episodes 50 --num-envs 2 --no-progress \
    --out "$out/$task-delay"
done
