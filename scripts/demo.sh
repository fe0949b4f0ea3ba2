#!/usr/bin/env bash
# The main job on the shipped default bundle: install, start the policy server on
# models/square_ph, roll the policy out in the simulator over the network, print the result.
#
#   bash scripts/demo.sh [rollout args...]      e.g. --sampler ragdp-ve --leap-ratio 0.75 --episodes 20
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh "serve,client"
export MUJOCO_GL=disable
port_http="${RAGDP_HTTP_PORT:-8000}"
port_grpc="${RAGDP_GRPC_PORT:-50051}"
.venv/bin/python -m service --bundle models/square_ph --http-port "$port_http" \
  --grpc-port "$port_grpc" &
server=$!
trap 'kill $server 2>/dev/null; wait $server 2>/dev/null || true' EXIT
for _ in $(seq 1 120); do
  curl -fsS "http://127.0.0.1:$port_http/readyz" >/dev/null 2>&1 && break
  kill -0 $server 2>/dev/null || { echo "server failed to start" >&2; exit 1; }
  sleep 1
done
args=("$@")
[ ${#args[@]} -gt 0 ] || args=(--policy square_ph-edm --episodes 10 --num-envs 2)
.venv/bin/python -m client.rollout --task square_ph --server "http://127.0.0.1:$port_http" \
  --out results/demo.json "${args[@]}"
