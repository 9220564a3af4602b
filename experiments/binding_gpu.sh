#!/usr/bin/env bash
# The keypoint-binding table on one GPU host (or a CPU, slowly): one stream of
# experiments/binding.py per task x seed x variant group, all at once (one GPU runs them side by
# side), each scored on a second dataset of its task and resumable (a finished run is kept and
# skipped, so the same command continues a stopped table). Run from the repository root:
#
#   TASKS=block SEEDS="0 1" A=bound-block B=paper SUFFIX=_e96 PRESET=tiny BF16=0 \
#     bash experiments/binding_gpu.sh
#
# Datasets, made here where missing (tiny preset, 20 steps an episode, 64 px; DATA/bind_TASK64*):
# the training data bind_TASK64$SUFFIX (24 episodes, or N for a suffix _eN) and the binding data
# bind_TASK64_s1 (24 episodes of data seed 1). Out: RESULTS/bind_TASK$SUFFIX_sSEED_GROUP.json, .md
# (the table), their logs, gpu.txt (devices, commit), dmon.txt (GPU use), bench_precision.json;
# the run folders (config, checkpoints, eval_test.png, metrics.jsonl) under RUNS/train$SUFFIX.
#
# Environment (default): TASKS ("block door"); SEEDS ("0 1"); STEPS (6000); PRESET (paper: the
# paper's field, batch and samples; tiny: the binding tables' scale); BF16 (1: bfloat16 matmuls in
# the fields, the geometry stays at full float32); HALVES ("A B"): the variant groups, each one
# stream per task and seed, A (robot+chan+cover+rest@half+reach) and B (paper) their variants
# (binding.py --variants names or the recipes bound-block, bound-door), A_block, B_door, ...: a
# task's own variants for a group; SUFFIX (the training data's suffix, e.g. _e96 for 96 episodes;
# SUFFIX_A, SUFFIX_B, ...: one group's); LIMIT (seconds each stream may take; 0: no limit);
# PRECISION (1: also `kpnerf bench precision`, frames at default against highest precision);
# DATA (data); RUNS (runs/binding_gpu); RESULTS (RUNS/results); PY (python3); WHEELS (a folder of
# wheels installed first into RUNS/site, for a host whose jax stack lacks mujoco: `make wheelhouse
# PY_WHEELS=3.12` on a networked machine).
set -u
TASKS=${TASKS:-"block door"}
SEEDS=${SEEDS:-"0 1"}
STEPS=${STEPS:-6000}
PRESET=${PRESET:-paper}
BF16=${BF16:-1}
A=${A:-"robot+chan+cover+rest@half+reach"}
B=${B:-"paper"}
HALVES=${HALVES:-"A B"}  # any number of groups: C, D, ... take their variants as A
SUFFIX=${SUFFIX:-}
LIMIT=${LIMIT:-0}
PRECISION=${PRECISION:-1}
DATA=${DATA:-data}
RUNS=${RUNS:-runs/binding_gpu}
# Relative paths keep the JSONs free of this host's absolute paths.
RESULTS=${RESULTS:-$RUNS/results}
PY=${PY:-python3}
mkdir -p "$RESULTS"
if [ -n "${WHEELS:-}" ]; then
  mkdir -p "$RUNS/site" && site=$(cd "$RUNS/site" && pwd)
  $PY -m pip install -q --no-index --no-deps --no-compile --target "$site" "$WHEELS"/*.whl || exit 3
  export PYTHONPATH=$site:$PWD/src:${PYTHONPATH:-}
fi
export MUJOCO_GL=${MUJOCO_GL:-egl} XLA_PYTHON_CLIENT_PREALLOCATE=false
K="$PY -m kpnerf_jax"

data() {  # NAME TASK EPISODES SEED: a binding dataset, unless it is there
  [ -f "$DATA/$1/meta.json" ] || $K data --env "$2" --preset tiny --episodes "$3" --steps 20 \
    --size 64 --seed "$4" --out "$DATA/$1" --quiet >> "$RESULTS/log_data.txt" 2>&1
}
episodes() { case "$1" in _e*) echo "${1#_e}" ;; *) echo 24 ;; esac; }

{ nvidia-smi -L 2>/dev/null; git rev-parse HEAD 2>/dev/null
  $PY -c "import jax; print(jax.__version__, jax.devices())" 2>&1; } > "$RESULTS/gpu.txt"
dmon=""
if command -v nvidia-smi > /dev/null; then
  nvidia-smi dmon -s u -d 5 > "$RESULTS/dmon.txt" 2>&1 &
  dmon=$!
fi
pids=()
if [ "$PRECISION" = 1 ]; then
  (timeout "$LIMIT" $K bench precision --sizes 64 --out "$RESULTS/bench_precision.json" \
     > "$RESULTS/log_precision.txt" 2>&1; echo "rc $?" >> "$RESULTS/log_precision.txt") &
  pids+=($!)
fi
flag=""; [ "$BF16" = 1 ] && flag="--bf16"
for task in $TASKS; do
  data "bind_${task}64_s1" "$task" 24 1
  for group in $HALVES; do
    own=SUFFIX_$group; sfx=${!own-$SUFFIX}
    data "bind_${task}64$sfx" "$task" "$(episodes "$sfx")" 0
  done
done
for task in $TASKS; do for seed in $SEEDS; do for group in $HALVES; do
  own=SUFFIX_$group; sfx=${!own-$SUFFIX}
  variants=${!group-}
  own=${group}_$task; variants=${!own-$variants}
  [ -n "$variants" ] || continue
  name=bind_$task${sfx}_s${seed}_$group
  (timeout "$LIMIT" $PY experiments/binding.py --data "$task=$DATA/bind_${task}64$sfx" \
     --binding-data "$task=$DATA/bind_${task}64_s1" --seeds "$seed" --steps "$STEPS" \
     --variants $variants --preset "$PRESET" $flag --runs "$RUNS/train$sfx" \
     --out "$RESULTS/$name.json" \
     > "$RESULTS/log_$name.txt" 2>&1
   echo "rc $?" >> "$RESULTS/log_$name.txt") &
  pids+=($!)
done; done; done
[ ${#pids[@]} -gt 0 ] && wait "${pids[@]}"
[ -n "$dmon" ] && kill "$dmon" 2>/dev/null
ls -la "$RESULTS"
