#!/usr/bin/env bash
# The main job on the shipped default bundle: install, start the policy server on
# models/square_ph, and roll the EDM policy out in robosuite over HTTP under the 40-step base
# sampler, the shipped default (ragdp-warm, 2 network evaluations), DPM-Solver++ at 2 and the
# paper's RAGDP-VE at 5, on the same seeds; prints one table (success with its 95 % interval,
# NFE, p50 latency). 10.5 min from a fresh clone on this project's 2-core VM, the install
# included (issue 31's run); 5.4 min once installed (2026-12-23, nice 10, load 0.6 -> 4.9: the
# server ready in 32 s, the table 4.9 min later). pip's output goes to .venv/setup.log.
#
#   bash scripts/demo.sh [client.demo flags]   e.g. --episodes 4, or --sampler ragdp-ve --leap-ratio 0.75
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh "serve,client"     # serve includes the fast runtime (OpenVINO, ONNX Runtime)
export MUJOCO_GL=disable
port_http="${RAGDP_HTTP_PORT:-8000}"
port_grpc="${RAGDP_GRPC_PORT:-50051}"
# RAGDP_FAST_START=0: ready once the fast engines are built (a few seconds), so the demo's
# latency column is the fast backend's, not the eager network's it serves on meanwhile
RAGDP_FAST_START=0 .venv/bin/python -m service --bundle models/square_ph \
  --http-port "$port_http" --grpc-port "$port_grpc" &
server=$!
trap 'kill $server 2>/dev/null; wait $server 2>/dev/null || true' EXIT
for _ in $(seq 1 120); do
  curl -fsS "http://127.0.0.1:$port_http/readyz" >/dev/null 2>&1 && break
  kill -0 $server 2>/dev/null || { echo "server failed to start" >&2; exit 1; }
  sleep 1
done
.venv/bin/python -m client.demo --task square_ph --server "http://127.0.0.1:$port_http" "$@"
