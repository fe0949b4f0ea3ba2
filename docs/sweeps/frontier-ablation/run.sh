# The frontier ablations (docs/results.md): the retrieved chunk replaced by zeros or by a
# scrambled chunk, for the new samplers at 1 and 2 NFE, 50 episodes each from seed 100000.
#   bash docs/sweeps/frontier-ablation/run.sh                      # square_ph and pusht (shipped)
#   bash docs/sweeps/frontier-ablation/run.sh square_mh=runs/square_mh-bundle   # TASK=BUNDLE ...
# (bench.ablate_retrieval resumes: a rerun repeats no finished episode)
cd "$(dirname "$0")/../../.."
export MUJOCO_GL=disable
mkdir -p docs/sweeps/frontier-ablation
pairs=("$@")
[ ${#pairs[@]} -eq 0 ] && pairs=(square_ph=models/square_ph pusht=models/pusht)
for pair in "${pairs[@]}"; do
  task=${pair%%=*}; bundle=${pair#*=}
  for cfg in "sde-1-s0.5 ragdp-sde 1 0.5" "warm-1-s0.5 ragdp-warm 1 0.5" "sde-2-s2 ragdp-sde 2 2.0" "warm-2-s2 ragdp-warm 2 2.0"; do
    set -- $cfg
    for chunk in zeros scrambled; do
      out=docs/sweeps/frontier-ablation/$task-$1-$chunk.json
      .venv/bin/python -m bench.ablate_retrieval --bundle $bundle --task $task --policy edm --sampler $2 --num-steps $3 --start-sigma $4 --chunk $chunk --episodes 50 --workers 2 --out $out 2>&1 | grep "start noise" | sed "s|^|$task $1 $chunk: |"
    done
  done
done
