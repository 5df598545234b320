#!/usr/bin/env bash
# One device call: what to run is named by the arguments, results go to $OUT.
#   bash experiments/gpu_session.sh bench            # throughput: humanoid, ours vs Brax SAC
#   bash experiments/gpu_session.sh table ant,humanoid  # Table 1 cells: SWIL, 1 demo, 5 seeds,
#        one process per env; ALGOS, DEMOS, PRESET (fast), STEPS, CELL_S override
# The caller prepends the wheel install line of ../shared/gpu/README.md.
set -u
: "${OUT:?}"
export PYTHONUNBUFFERED=1
nvidia-smi -L > "$OUT/nvidia-smi.txt" 2>&1 || true
what=$1; shift
case "$what" in
  bench)
    timeout "${BENCH_S:-330}" python3 experiments/bench_throughput.py --env humanoid \
      --chunk 12800 --repeats 2 --seeds "${SEEDS:-1,5,10}" --steps 60000 --out "$OUT" \
      2>&1 | tee "$OUT/bench.log"
    timeout "${REWARD_S:-60}" python3 experiments/bench_reward.py --out "$OUT" \
      --budget "${REWARD_BUDGET:-0.3}" > "$OUT/bench_reward.log" 2>&1; tail -3 "$OUT/bench_reward.log" ;;
  table)  # table ENV[,ENV...]: one process per env, all in parallel on the one GPU
    export XLA_PYTHON_CLIENT_PREALLOCATE=false
    mkdir -p /tmp/res/table1/logs
    for env in ${1//,/ }; do
      timeout -k 10 "${CELL_S:-570}" python3 experiments/table1.py --envs "$env" \
        --demos "${DEMOS:-1}" --seeds "${SEEDS:-5}" --algos "${ALGOS:-swil}" \
        --preset "${PRESET:-fast}" --steps "${STEPS:-1000000}" --results /tmp/res/table1 \
        --work /tmp/runs > "/tmp/res/table1/logs/$env.log" 2>&1 &
    done
    wait
    tail -n 3 /tmp/res/table1/logs/*.log
    tar czf "$OUT/table1.tgz" -C /tmp/res table1 ;;
esac
