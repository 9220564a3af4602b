#!/usr/bin/env bash
# Control from a goal image with the bound model, on any GPU host (or a CPU, slowly): for one task,
# fresh data of seeds the recipe was not tuned on, the bound recipe trained in SEEDS training seeds
# at once and scored for binding (experiments/binding.py, on a dataset of another seed), then for
# the first seed the keypoint dynamics on the tracked keypoints (train-dyn --track auto) and
# eval-mpc under the best protocol (keypoints read with memory in the loop) and the paper's.
#
# Run from the repository root; the reported block rows (REPORT.md, "Control from a goal image"):
#
#   TASK=block bash experiments/closed_loop_gpu.sh                  # data, binding of seeds 0-2
#   for s in 0 1 2; do TASK=block SEEDS=$s STAGES="dyn mpc" MPC_PRESET=paper \
#     DYN_ARGS="--steps 6000" bash experiments/closed_loop_gpu.sh; done
#
# Out: RUNS/results (binding_sSEED.json and .md, mpc_PROTOCOL_sSEED.json and .gif,
# dyn_metrics_sSEED.jsonl, logs); the datasets in RUNS/data, the runs in RUNS/train and
# RUNS/dyn_sSEED. Each stage is skipped where its output exists, so a second call continues the
# first; the dyn and mpc stages act on the first seed of SEEDS. COPY=DIR copies the results (and
# the first seed's run and dynamics, small) there at the end; RESTORE=FILE.tgz puts such a copy of
# the runs back first (on a fresh host the data stage makes the same datasets again).
#
# Environment (default): TASK (block|door), SEEDS ("0 1 2"), STAGES ("data binding dyn mpc"),
# STEPS (6000), EPISODES (96, the bound block's), DYN_EPISODES (400), TRIALS (32), MPC_STEPS (40),
# MPC_PRESET (tiny: the CPU's CEM budget; paper: 256 x 4), DYN_ARGS and MPC_ARGS (more train-dyn
# and eval-mpc options), LIMIT (seconds each stage may take; 0: no limit; 560), RUNS
# (runs/closed_loop), PY (python3), WHEELS (a folder of wheels installed first into RUNS/site, for
# a host whose jax stack lacks mujoco: `make wheelhouse PY_WHEELS=3.12`).
set -u
TASK=${TASK:-block}
SEEDS=${SEEDS:-"0 1 2"}
STEPS=${STEPS:-6000}
EPISODES=${EPISODES:-96}
DYN_EPISODES=${DYN_EPISODES:-400}
TRIALS=${TRIALS:-32}
MPC_STEPS=${MPC_STEPS:-40}
MPC_PRESET=${MPC_PRESET:-tiny}
LIMIT=${LIMIT:-560}
RUNS=${RUNS:-runs/closed_loop}
OUT=$RUNS/results
STAGES=${STAGES:-"data binding dyn mpc"}
PY=${PY:-python3}
if [ -n "${WHEELS:-}" ]; then
  mkdir -p "$RUNS/site" && site=$(cd "$RUNS/site" && pwd)
  $PY -m pip install -q --no-index --no-deps --no-compile --target "$site" "$WHEELS"/*.whl || exit 3
  export PYTHONPATH=$site:$PWD/src:${PYTHONPATH:-}
fi
export MUJOCO_GL=${MUJOCO_GL:-egl} XLA_PYTHON_CLIENT_PREALLOCATE=false
K="$PY -m kpnerf_jax"
recipe=bound-$TASK
D=$RUNS/data && mkdir -p "$D" "$OUT"
t0=$(date +%s)
stamp() { echo "$(($(date +%s) - t0)) s: $*" | tee -a "$OUT/log.txt"; }
stamp "start ($TASK, seeds $SEEDS, $STEPS steps)"
if [ -n "${RESTORE:-}" ]; then
  tar xzf "$RESTORE" -C "$RUNS" && stamp "restored $RESTORE"
fi
has() { case " $STAGES " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }
# Data of seeds 5 (training), 6 (binding) and 7 (dynamics, the probe and the reference spreads):
# none of them one the recipe was tuned on (0 and 1).
data() {  # NAME SEED ARGS...: a dataset, unless it is there
  local name=$1 seed=$2; shift 2
  [ -f "$D/$name/meta.json" ] || $K data --env "$TASK" --preset tiny --steps 20 --size 64 \
    --seed "$seed" --out "$D/$name" --quiet "$@" >> "$OUT/log_data.txt" 2>&1
}
if has data; then
  data train 5 --episodes "$EPISODES" &
  data binding 6 --episodes 24 &
  data dyn 7 --views single --episodes "$DYN_EPISODES" &
  wait
  stamp "data"
fi
if has binding; then
  for seed in $SEEDS; do  # every seed at once: one GPU runs them side by side
    (timeout "$LIMIT" $PY experiments/binding.py --data "$TASK=$D/train" \
      --binding-data "$TASK=$D/binding" --seeds "$seed" --steps "$STEPS" --variants "$recipe" \
      --preset tiny --runs "$RUNS/train" --out "$OUT/binding_s$seed.json" \
      > "$OUT/log_binding_s$seed.txt" 2>&1
     echo "rc $?" >> "$OUT/log_binding_s$seed.txt") &
  done
  wait
  stamp "binding"
fi
first=${SEEDS%% *}
run=$RUNS/train/$TASK/${recipe}_seed$first  # binding.py's run folder
dyn=$RUNS/dyn_s$first
if has dyn && [ ! -f "$dyn/metrics.jsonl" ]; then
  [ -f "$run/config.json" ] || { stamp "no run of seed $first"; exit 4; }
  timeout "$LIMIT" $K train-dyn --run "$run" --data "$D/dyn" --out "$dyn" --quiet ${DYN_ARGS:-} \
    > "$OUT/log_dyn_s$first.txt" 2>&1
  stamp "train-dyn ($(tail -1 "$OUT/log_dyn_s$first.txt"))"
  cp "$dyn/metrics.jsonl" "$OUT/dyn_metrics_s$first.jsonl"
fi
if has mpc; then
  for protocol in best paper; do
    name=mpc_${protocol}_s$first
    [ -f "$OUT/$name.json" ] && continue
    timeout "$LIMIT" $K eval-mpc --env "$TASK" --method kpnerf --run "$run" --dyn "$dyn" \
      --data "$D/dyn" --preset "$MPC_PRESET" --protocol "$protocol" --trials "$TRIALS" \
      --steps "$MPC_STEPS" --seed 9001 --out "$OUT/$name.json" ${MPC_ARGS:-} \
      > "$OUT/log_$name.txt" 2>&1
    stamp "eval-mpc $protocol ($(tail -1 "$OUT/log_$name.txt"))"
  done
fi
if [ -n "${COPY:-}" ]; then
  mkdir -p "$COPY" && cp -r "$OUT" "$COPY/results_$TASK"
  tar czf "$COPY/runs_$TASK.tgz" --exclude='*.npz' -C "$RUNS" "train/$TASK/${recipe}_seed$first" \
    "dyn_s$first" 2>/dev/null
fi
