#!/usr/bin/env bash
# The LeRobot user's path on Push-T, end to end (docs/byo-policy.md, "Walk-through"):
#
#   bash scripts/lerobot_pusht.sh            # every stage below, in order (each resumes)
#   bash scripts/lerobot_pusht.sh STAGE      # one of: venv data train dev convert compare
#
#   venv     .venv-lerobot: LeRobot 0.4.4, its torch, gym-pusht (scripts/lerobot_venv.sh)
#   data     the scripted expert's 200 Push-T demonstrations (robomimic HDF5), then the same as
#            a LeRobotDataset v3 (python -m envs.to_lerobot)
#   train    a LeRobot DiffusionPolicy, LeRobot's own class and loss, in LeRobot's venv, in the
#            background-friendly way: progress lines, checkpoints written by save_pretrained
#            with the processors, rerun to resume (scripts/lerobot_pusht.py train)
#   dev      the checkpoint under LeRobot's own DDPM-100 select_action loop on development
#            seeds (300000..), never the evaluation seeds: is it good enough (>= 80 %)?
#   convert  python -m ragdp.convert lerobot --data (the knowledge base; default request
#            ragdp-warm)
#   compare  the server on the bundle and `python -m client.rollout --task pusht` against it,
#            beside the same checkpoint in LeRobot's select_action loop at DDPM-100 and DDIM-10,
#            50 episodes each from seed 100000, interleaved in blocks of 25 on this machine;
#            one table (bench/results/lerobot-pusht.json; the runs' summaries beside it in
#            bench/results/lerobot-pusht/)
#   timing   the same three, 4 episodes each in blocks of 2 (TIMING_EPISODES, TIMING_BLOCK), for
#            the time per chunk on a machine with nothing else running: a loaded machine
#            (other jobs, tests) slows a server and its client more than one process
#            (bench/results/lerobot-pusht-timing.json)
#
# Settings: RUN (runs/lerobot-pusht), DATA (data), STEPS (12000), DEV_EPISODES (20), EPISODES (50),
# HTTP_PORT / GRPC_PORT (19600 / 19651). One torch thread everywhere.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=disable PYTHONPATH=.${PYTHONPATH:+:$PYTHONPATH}
PY=.venv/bin/python
LR=.venv-lerobot/bin/python
RUN=${RUN:-runs/lerobot-pusht}
DATA=${DATA:-data}
STEPS=${STEPS:-12000}
DEV_EPISODES=${DEV_EPISODES:-20}
EPISODES=${EPISODES:-50}
HTTP_PORT=${HTTP_PORT:-19600}
GRPC_PORT=${GRPC_PORT:-19651}
CKPT=$RUN/pretrained_model
BUNDLE=$RUN/bundle
RESULTS=$RUN/compare

# Each stage checks the project's .venv for the extras it needs before it starts work, and
# stops at once (exit 2) with the install command when one is missing (the demo's .venv lacks
# `lerobot`: bash scripts/setup.sh lerobot).
needs() {
    [ -x "$PY" ] || { echo "no $PY: run bash scripts/setup.sh serve,client,lerobot first" >&2
                      exit 2; }
    $PY -m ragdp.extras "$@" || exit 2
}

venv() { [ -x "$LR" ] || bash scripts/lerobot_venv.sh; }

data() {   # ~11 min for the 200 demonstrations on 2 cores (docs/byo-policy.md)
    needs sim lerobot
    [ -f "$DATA/pusht.hdf5" ] || $PY -m envs.generate --task pusht --out "$DATA/pusht.hdf5" \
        --workers 2 --seed 0
    [ -d "$DATA/pusht-lerobot" ] || $PY -m envs.to_lerobot --task pusht --data "$DATA/pusht.hdf5" \
        --out "$DATA/pusht-lerobot"
}

train() {   # ~100 min for 12 000 steps on 2 cores (0.5 s/step; docs/byo-policy.md)
    $LR scripts/lerobot_pusht.py train --data "$DATA/pusht-lerobot" --out "$RUN" --steps "$STEPS"
}

dev() {
    $LR scripts/lerobot_pusht.py rollout --checkpoint "$CKPT" --seed 300000 \
        --episodes "$DEV_EPISODES" --out "$RUN/dev-ddpm100.json"
    mkdir -p bench/results/lerobot-pusht
    cp "$RUN/dev-ddpm100.json" bench/results/lerobot-pusht/dev-lerobot-ddpm100.json
}

convert() {
    needs lerobot
    rm -rf "$BUNDLE"
    $PY -m ragdp.convert lerobot --checkpoint "$CKPT" --out "$BUNDLE" --data "$DATA/pusht-lerobot" \
        --filter train
}

compare() {   # [RESULTS_DIR EPISODES BLOCK TABLE SUMMARIES]
    local results=${1:-$RESULTS} episodes=${2:-$EPISODES} block=${3:-25}
    local table=${4:-bench/results/lerobot-pusht.json} summaries=${5:-bench/results/lerobot-pusht}
    needs serve sim robot
    mkdir -p "$results" logs
    $PY -m service --bundle "$BUNDLE" --http-port "$HTTP_PORT" --grpc-port "$GRPC_PORT" \
        > logs/lerobot-pusht-server.log 2>&1 &
    SERVER_PID=$!
    trap 'kill "$SERVER_PID" 2>/dev/null || true' EXIT
    $PY - "$HTTP_PORT" <<'EOF'
import sys, time, httpx
for _ in range(240):
    try:
        if httpx.get(f"http://127.0.0.1:{sys.argv[1]}/readyz", timeout=1).status_code == 200:
            sys.exit(0)
    except httpx.TransportError:
        pass
    time.sleep(0.5)
sys.exit("the server did not become ready (logs/lerobot-pusht-server.log)")
EOF
    local n
    for n in $(seq "$block" "$block" "$episodes"); do   # interleaved: each runs seeds 100000..+n
        $PY -m client.rollout --task pusht --server "http://127.0.0.1:$HTTP_PORT" \
            --episodes "$n" --seed 100000 --num-envs 1 --no-progress --resume \
            --out "$results/ragdp.json"
        $LR scripts/lerobot_pusht.py rollout --checkpoint "$CKPT" --seed 100000 \
            --episodes "$n" --resume --out "$results/lerobot-ddpm100.json"
        $LR scripts/lerobot_pusht.py rollout --checkpoint "$CKPT" --seed 100000 \
            --episodes "$n" --scheduler DDIM --num-inference-steps 10 --resume \
            --out "$results/lerobot-ddim10.json"
    done
    $LR scripts/lerobot_pusht.py table --results "$results" --out "$table" \
        --note "load average $(cut -d' ' -f1-3 /proc/loadavg) at the end"
    mkdir -p "$summaries"                      # the runs' summaries (no per-episode records)
    cp "$results"/ragdp.json "$results"/lerobot-ddpm100.json "$results"/lerobot-ddim10.json \
        "$summaries/"
    kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true
}

timing() {
    rm -rf "$RUN/timing"
    compare "$RUN/timing" "${TIMING_EPISODES:-4}" "${TIMING_BLOCK:-2}" \
        bench/results/lerobot-pusht-timing.json bench/results/lerobot-pusht/timing
}

if [ $# -eq 0 ]; then
    venv; data; train; dev; convert; compare
else
    for stage in "$@"; do
        case $stage in
            venv|data|train|dev|convert|compare|timing) "$stage" ;;
            *) echo "unknown stage $stage (venv data train dev convert compare timing)" >&2
               exit 2 ;;
        esac
    done
fi
