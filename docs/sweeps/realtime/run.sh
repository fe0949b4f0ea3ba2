#!/usr/bin/env bash
# Real-time results (issue 32): the shipped EDM and DDPM policies of square_ph and pusht, 50
# episodes from seed 100000 per configuration, 2 environments, over HTTP, on the simulated clock.
#   bash docs/sweeps/realtime/run.sh [OUT_DIR [GRID ...]]   (default: runs/realtime, the delay grids)
# Grids (docs/sweeps/realtime/<task>-<name>.json, each written to OUT_DIR/<task>-<name>):
# - pusht-delay: a fixed delay (--delay-steps: per-seed outcomes that do not depend on this
#   machine's speed), every mode at d = 0, 1, 2, 4, 8 with the default request, DDIM/Euler-10
#   and DPM++-2 at d = 4; 62 configurations, ~1.3 min each here;
# - square_ph-delay: the default request, sync at d = 0 and prefix / async / sync at d = 1, 2,
#   4 and 8, every aggregate, DPM++-2 and DDPM's DDIM-10 at d = 4; 38 configurations, ~2-4 min
#   each;
# - pusht-latency: real time on this CPU, prefix mode with each call's own measured time
#   (+ --delay-ms one way, added twice): the DDPM policy's default, DDIM-10, DDPM-100, DPM++-2
#   and RAGDP-VE 5, the EDM policy's default, the DDPM default and DDIM-10 again at +50 / +100
#   ms; run it on an otherwise idle machine, its outcomes depend on the machine's speed;
# - square_ph-latency: the same on Square (20 Hz) for the EDM and DDPM policies' default, DDIM-10
#   of the DDPM policy, and the EDM default at +50 ms; an idle machine too.
# Resumable: rerun the same command.
set -euo pipefail
cd "$(dirname "$0")/../../.."
out="${1:-runs/realtime}"
shift || true
if [ $# -gt 0 ]; then grids=("$@"); else grids=(pusht-delay square_ph-delay); fi
export MUJOCO_GL=disable
py=.venv/bin/python
port=8310
RAGDP_HTTP_PORT=$port RAGDP_GRPC_PORT=$((port + 1)) RAGDP_LOG_LEVEL=warning $py -m service &
server=$!
trap 'kill $server 2>/dev/null; wait $server 2>/dev/null' EXIT
until curl -sf "localhost:$port/readyz" >/dev/null; do sleep 1; done
for grid in "${grids[@]}"; do
  $py -m client.sweep --task "${grid%%-*}" --grid "docs/sweeps/realtime/$grid.json" \
    --server "http://127.0.0.1:$port" --episodes 50 --num-envs 2 --no-progress \
    --out "$out/$grid"
done
