#!/bin/bash
set -euo pipefail
# client.rollout --grow-kb: 50 episodes from seed 700000 add their successes to a copy of the
# shipped square_ph bundle while it serves, then set B (600000-600049) runs on the grown base.
#   rm -rf runs/grow-own && mkdir -p runs/grow-own && cp -r models/square_ph runs/grow-own/bundle
#   bash docs/sweeps/kb-growth-own/run.sh     # outputs in runs/grow-own/, copied here
cd "$(dirname "$0")/../../.."
source .venv/bin/activate
export MUJOCO_GL=disable RAGDP_ADMIN_KEY=grow-own-key
python -m service --bundle runs/grow-own/bundle --http-port 18500 --grpc-port 18501 > runs/grow-own/server.log 2>&1 &
spid=$!
trap 'kill $spid 2>/dev/null || true' EXIT
for i in $(seq 180); do curl -sf http://127.0.0.1:18500/readyz >/dev/null && break; sleep 2; done
S="--task square_ph --server http://127.0.0.1:18500 --sampler ragdp-sde --num-steps 1 --start-sigma 0.5 --episodes 50 --num-envs 2 --no-progress"
python -m client.rollout $S --seed 700000 --grow-kb --out runs/grow-own/grow_C.json
python -m client.rollout $S --seed 600000 --out runs/grow-own/after_B.json
echo done
