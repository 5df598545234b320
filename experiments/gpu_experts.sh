#!/usr/bin/env bash
# Trains the five locomotion experts at once on one GPU, makes their demos and
# packs everything for the trip back, in ONE device call (10 min hard limit).
#
#   bash experiments/gpu_experts.sh          # from the repo root, OUT set
#
# Installs nothing: on a GPU machine without network the caller first runs the wheel
# install line of experiments/gpu_session.sh's header (which also sets
# PYTHONPATH=/tmp/site:$PWD). Timeline, from this script's
# start: all training jobs run in parallel, each stops itself at an eval
# boundary before TRAIN_BUDGET_S (360 s) and is killed at TRAIN_TIMEOUT_S
# (420 s; the best policy so far is already on disk). As soon as an env's jobs
# are done its demos are made (~40-80 s each; killed at DEADLINE_S = 545 s).
# Then everything is packed: ~450-555 s in all, plus the wheel install.
#
# Jobs (env:algo): PPO for ant, halfcheetah, humanoid (brax's notebook); SAC for
# hopper and walker2d (brax's notebook) plus a PPO hedge for each: their demos
# come from whichever of the two has the better best deterministic eval (the
# other one if that gives no full 1000-step episodes).
# Override with JOBS="hopper:sac ant:ppo". One job failing loses nothing else.
# A second demo set from other experts (another training seed of the same trainer), so a
# configuration is checked on demos it was not tuned on:
#   SEED=1 JOBS="humanoid:ppo ant:ppo" DATA_AS=data/second bash experiments/gpu_experts.sh
# SEED goes to every training job (train_expert.py --seed); DATA_AS is where the demos
# unpack (data/second/<env>/, passed to the check as --demos data/second/<env>).
#
# Results in $OUT (at most 8 files of <= 16 MB come back):
#   summary.json          per job: status, steps, best/final eval, timings, sps,
#                         curve; per env: chosen expert, demo return/size, rc.
#   experts.tar.gz        $DATA_AS/<env>/ (default data/<env>/: demos.npz, metadata.json, expert_policy/),
#                         runs/experts/<env>_<algo>/, runs/gpu_logs/; split
#                         into experts.tar.gz.part00, part01, ... if > 15 MB
#                         (cat experts.tar.gz.part* > experts.tar.gz). Expect
#                         two parts: humanoid's demos.npz alone is ~17 MB.
#   driver.log            this script's own timeline.
# Unpack into the repo root: tar xzf experts.tar.gz -C /work/main
set -u

START=$(date +%s)
: "${OUT:?OUT must be set to the output folder}"
JOBS=${JOBS:-"humanoid:ppo ant:ppo halfcheetah:ppo hopper:sac walker2d:sac hopper:ppo walker2d:ppo"}
TRAIN_BUDGET_S=${TRAIN_BUDGET_S:-360}
TRAIN_TIMEOUT_S=${TRAIN_TIMEOUT_S:-420}
DEADLINE_S=${DEADLINE_S:-545}
DEMO_EPISODES=${DEMO_EPISODES:-10}
DEMO_ENVS=${DEMO_ENVS:-64}
PY=${PY:-python3}
SEED=${SEED:-0}
DATA_AS=${DATA_AS:-data}
# For a CPU dry run of this script: PRESET=cpu BACKEND=positional DEMO_LEN=100.
PRESET=${PRESET:-gpu}
BACKEND=${BACKEND:-mjx}
DEMO_LEN=${DEMO_LEN:-1000}
LOGS=runs/gpu_logs
# A warm machine keeps ignored paths between calls: move an earlier run aside
# so it is neither a candidate expert nor packed.
for d in runs/experts runs/data "$LOGS"; do
  if [ -e "$d" ]; then
    mkdir -p "runs/previous/$START"
    mv "$d" "runs/previous/$START/"
  fi
done
mkdir -p "$OUT" runs/experts runs/data "$LOGS"

# Seven processes share the GPU: let each allocate what it needs instead of
# preallocating 75% of the memory.
export XLA_PYTHON_CLIENT_PREALLOCATE=false
export PYTHONUNBUFFERED=1

elapsed() { echo $(( $(date +%s) - START )); }
log() { echo "[gpu_experts $(elapsed)s] $*" | tee -a "$LOGS/driver.log"; }

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv \
  > "$LOGS/nvidia-smi.csv" 2>&1 || true
log "jobs: $JOBS; seed $SEED; demos unpack as $DATA_AS/<env>; budget ${TRAIN_BUDGET_S}s, timeout ${TRAIN_TIMEOUT_S}s, deadline ${DEADLINE_S}s"

ENVS=$(for j in $JOBS; do echo "${j%%:*}"; done | awk '!seen[$0]++' | tr '\n' ' ')

run_env() {  # trains every job of one env in parallel, then makes its demos
  local env=$1 job algo pids=()
  for job in $JOBS; do
    [ "${job%%:*}" = "$env" ] || continue
    algo=${job##*:}
    (
      timeout -k 10 "$TRAIN_TIMEOUT_S" "$PY" experiments/train_expert.py \
        --env "$env" --algo "$algo" --preset "$PRESET" --backend "$BACKEND" \
        --budget-s "$TRAIN_BUDGET_S" --seed "$SEED" \
        --out "runs/experts/${env}_${algo}" \
        > "$LOGS/train_${env}_${algo}.log" 2>&1
      echo $? > "$LOGS/train_${env}_${algo}.rc"
    ) &
    pids+=($!)
  done
  wait "${pids[@]}"
  # This env's experts, best deterministic eval first; the next one is tried
  # if the best yields no full-length episodes.
  "$PY" - "$env" > "$LOGS/candidates_${env}.txt" 2>> "$LOGS/driver.log" <<'EOF'
import json, pathlib, sys
env = sys.argv[1]
cands = []
for d in sorted(pathlib.Path("runs/experts").glob(f"{env}_*")):
  p = d / "policy.json"
  if p.is_file():
    cands.append((json.loads(p.read_text())["eval_return"], str(d)))
for _, d in sorted(cands, reverse=True):
  print(d)
EOF
  echo "no-policy" > "$LOGS/demos_${env}.rc"
  local expert left
  for expert in $(cat "$LOGS/candidates_${env}.txt"); do
    left=$(( DEADLINE_S - $(elapsed) ))
    if [ "$left" -lt 30 ]; then
      log "$env: only ${left}s left; no demos from $expert"
      echo "no-time" > "$LOGS/demos_${env}.rc"
      break
    fi
    log "$env: demos from $expert (${left}s left)"
    timeout -k 5 "$left" "$PY" experiments/make_demos.py --env "$env" \
      --expert "$expert" --episodes "$DEMO_EPISODES" --num-envs "$DEMO_ENVS" \
      --max-batches 4 --allow-fewer --overwrite --out "runs/data/$env" \
      --backend "$BACKEND" --episode-length "$DEMO_LEN" \
      >> "$LOGS/demos_${env}.log" 2>&1
    echo $? > "$LOGS/demos_${env}.rc"
    log "$env: demos from $expert rc $(cat "$LOGS/demos_${env}.rc")"
    [ "$(cat "$LOGS/demos_${env}.rc")" = "0" ] && break
  done
}

env_pids=()
for env in $ENVS; do
  run_env "$env" &
  env_pids+=($!)
done
wait "${env_pids[@]}"
log "all envs done"

"$PY" - "$OUT/summary.json" "$START" "$ENVS" <<'EOF' 2>> "$LOGS/driver.log"
import json, pathlib, sys, time
out, start, envs = sys.argv[1], float(sys.argv[2]), sys.argv[3].split()
logs = pathlib.Path("runs/gpu_logs")

def read(p):
  try:
    return json.loads(pathlib.Path(p).read_text())
  except Exception as e:  # missing, partial, or not JSON
    return None

def rc(p):
  try:
    return pathlib.Path(p).read_text().strip()
  except OSError:
    return None

summary = {"wall_s": round(time.time() - start, 1),
           "nvidia_smi": rc(logs / "nvidia-smi.csv"), "jobs": {}, "envs": {}}
for d in sorted(pathlib.Path("runs/experts").iterdir()):
  e = read(d / "expert.json") or {}
  c = read(d / "curve.json") or []
  summary["jobs"][d.name] = {
      "rc": rc(logs / f"train_{d.name}.rc"),
      **{k: e.get(k) for k in ("status", "env_steps", "best", "final",
                               "timings", "sps_median", "steps_per_epoch",
                               "device")},
      "curve": [[p["env_steps"], p["eval_return"], p["wall_s"]] for p in c],
      "log_tail": (logs / f"train_{d.name}.log").read_text()[-1500:]
                  if (logs / f"train_{d.name}.log").is_file() else None,
  }
for env in envs:
  m = read(f"runs/data/{env}/metadata.json") or {}
  npz = pathlib.Path(f"runs/data/{env}/demos.npz")
  summary["envs"][env] = {
      "demos_rc": rc(logs / f"demos_{env}.rc"),
      "expert_dir": m.get("expert_dir"),
      **{k: m.get(k) for k in ("num_episodes", "return_mean", "return_std",
                               "episode_returns", "full_episode_fraction",
                               "all_episodes_return_mean", "timings")},
      "demos_npz_bytes": npz.stat().st_size if npz.is_file() else None,
      "log_tail": (logs / f"demos_{env}.log").read_text()[-1500:]
                  if (logs / f"demos_{env}.log").is_file() else None,
  }
pathlib.Path(out).write_text(json.dumps(summary, indent=1) + "\n")
for name, j in summary["jobs"].items():
  best = j.get("best") or {}
  print(f"job {name}: rc {j['rc']} {j.get('status')} steps {j.get('env_steps')} "
        f"best {best.get('eval_return')} @ {best.get('env_steps')} "
        f"sps {j.get('sps_median')} timings {j.get('timings')}")
for env, v in summary["envs"].items():
  print(f"demos {env}: rc {v['demos_rc']} from {v['expert_dir']} "
        f"n {v['num_episodes']} return {v['return_mean']} +/- {v['return_std']} "
        f"full {v['full_episode_fraction']} bytes {v['demos_npz_bytes']}")
EOF
log "summary written (rc $?)"

# Demos were written to runs/data/<env> (so a stale data/<env> in this tree can
# never pass for a fresh one); they unpack as $DATA_AS/<env>.
pack=(runs/experts "$LOGS")
[ -d runs/data ] && pack+=(runs/data)
tar czf "$OUT/experts.tar.gz" --transform "s,^runs/data,$DATA_AS," "${pack[@]}" \
  2>> "$LOGS/driver.log"
size=$(stat -c %s "$OUT/experts.tar.gz")
if [ "$size" -gt $((15 * 1024 * 1024)) ]; then
  split -b 15m -d "$OUT/experts.tar.gz" "$OUT/experts.tar.gz.part"
  rm -f "$OUT/experts.tar.gz"
  log "packed ${size} bytes, split: $(ls "$OUT" | tr '\n' ' ')"
else
  log "packed ${size} bytes"
fi
cp "$LOGS/driver.log" "$OUT/driver.log"
log "done"
