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
#
# The table of issue 47 (REPORT, "Control from a goal image"), after the data and binding stages:
#   TASK=block STAGES="baselines dyns rows" COPY=OUT RUNS_COPY=1 bash experiments/closed_loop_gpu.sh
#   python experiments/figure7_protocols.py --collect block=OUT/results_block/rows --machine "..."
# with P (eval-mpc processes at once, 8), ROW_TRIALS (32, the tiny preset's rows), PAPER_TRIALS
# (100, the paper CEM budget's), DYN_STEPS (6000) and ROWS_ONLY (a grep -E pattern of the rows).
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
  # ten times the dynamics data (seed 8) for the table's remedies; the simulator makes it cheaply
  case " $STAGES " in *" dyns "*) data dyn4k 8 --views single --episodes 4000 & ;; esac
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
# ---- The table of issue 47 (STAGES "baselines dyns rows"; not in the default STAGES): every
# learned method beside the bound one, the two diagnostic rows and two dynamics remedies, under
# the paper's protocol and the best one, each row an eval-mpc JSON in RUNS/results/rows
# (experiments/figure7_protocols.py --collect turns them into figure7_protocols.{json,md}).
T=$RUNS/train/$TASK
P=${P:-8}  # eval-mpc processes at once (their compiles are what takes the time)
ROW_TRIALS=${ROW_TRIALS:-32}  # trials of a tiny-preset row; PAPER_TRIALS (100) at the paper's CEM
PAPER_TRIALS=${PAPER_TRIALS:-100}
if has baselines; then  # the paper's KP-NeRF (scored for binding too), NeRF and the VAE, seed 0
  (timeout "$LIMIT" $PY experiments/binding.py --data "$TASK=$D/train" \
    --binding-data "$TASK=$D/binding" --seeds 0 --steps "$STEPS" --variants paper \
    --preset tiny --runs "$RUNS/train" --out "$OUT/binding_paper_s0.json" \
    > "$OUT/log_binding_paper.txt" 2>&1; echo "rc $?" >> "$OUT/log_binding_paper.txt") &
  [ -f "$T/nerf_seed0/config.json" ] || (timeout "$LIMIT" $K train-render --data "$D/train" \
    --model nerf --preset tiny --steps "$STEPS" --out "$T/nerf_seed0" --quiet \
    > "$OUT/log_nerf.txt" 2>&1; echo "rc $?" >> "$OUT/log_nerf.txt") &
  [ -f "$T/vae_seed0/config.json" ] || (timeout "$LIMIT" $K train-vae --data "$D/dyn" \
    --preset tiny --out "$T/vae_seed0" --quiet > "$OUT/log_vae.txt" 2>&1
    echo "rc $?" >> "$OUT/log_vae.txt") &
  wait
  stamp "baselines"
fi
# label dataset train-dyn-arguments (the run's representation on the dynamics data). The paper's
# recipe (tiny MLP 2 x 128, H = 5, 6,000 steps, 400 episodes) and the table's (NOTES, "Dynamics
# from perfect keypoints"): ten times the data, 20,000 steps, windows shifted across the table and
# the hand-relative inputs where z has the robot's state (keypoints); for an embedding, which has
# neither, the paper's 4 x 512 MLP instead.
KP="--steps 20000 --shift 0.1"
BIG="--steps 20000 --width 512 --depth 4"
dyn_jobs() {
  echo "bound dyn --run $T/${recipe}_seed0"
  echo "paper dyn --run $T/paper_seed0"
  echo "paper_sure dyn --run $T/paper_seed0 --track sure"
  echo "nerf dyn --run $T/nerf_seed0"
  echo "vae dyn --run $T/vae_seed0"
  echo "truth dyn --truth"
  echo "bound_big dyn4k --run $T/${recipe}_seed0 $KP --relative"
  echo "bound_cover_big dyn4k --run $T/${recipe}_seed0 $KP --relative --track cover"
  echo "paper_big dyn4k --run $T/paper_seed0 --track sure $KP"
  echo "nerf_big dyn4k --run $T/nerf_seed0 $BIG"
  echo "vae_big dyn4k --run $T/vae_seed0 $BIG"
  echo "truth_big dyn4k --truth $KP --relative"
}
if has dyns; then
  dyn_jobs | grep -E -- "${DYNS_ONLY:-.}" | while read -r label data args; do
    d=$RUNS/dyns/$label
    [ -f "$d/metrics.jsonl" ] && continue
    echo "timeout $LIMIT $K train-dyn $args --data $D/$data --out $d --steps ${DYN_STEPS:-6000} --quiet > $OUT/log_dyn_$label.txt 2>&1; echo rc \$? >> $OUT/log_dyn_$label.txt"
  done | xargs -P "$P" -I{} bash -c {}
  for f in "$RUNS"/dyns/*/metrics.jsonl; do
    label=$(basename "$(dirname "$f")") && cp "$f" "$OUT/dyn_metrics_$label.jsonl"
  done
  stamp "dyns"
fi
# name preset method protocol [eval-mpc arguments]: one row; "best" for an embedding (nerf, vae)
# is the best protocol as it applies to a z without keypoints: iCEM, the scripted goal image,
# eq. (9) on all of z, no reach term.
EMB="--cost-keypoints all --reach-weight 0"
row_jobs() {
  local R=$RUNS/dyns
  for pr in tiny paper; do
    n=$ROW_TRIALS && [ $pr = paper ] && n=$PAPER_TRIALS
    n="$n --horizon 10"  # both presets plan 10 steps ahead (figure7_protocols.py's tiny rows too)
    for protocol in best paper; do  # the paper's dynamics recipe
      echo "bound $pr kpnerf $protocol $n --run $T/${recipe}_seed0 --dyn $R/bound"
      pd=$R/paper && [ $protocol = best ] && pd=$R/paper_sure  # read as its dynamics learned
      echo "paper_kpnerf $pr kpnerf $protocol $n --run $T/paper_seed0 --dyn $pd"
      e="" && [ $protocol = best ] && e=$EMB
      echo "nerf $pr nerf $protocol $n --run $T/nerf_seed0 --dyn $R/nerf $e"
      echo "vae $pr vae $protocol $n --run $T/vae_seed0 --dyn $R/vae $e"
      echo "perfect $pr oracle_keypoints $protocol $n"
    done
    echo "perfect_dyn $pr oracle_keypoints_dyn best $n --dyn $R/truth"
    # the table's dynamics recipe, under the best protocol
    echo "bound_big $pr kpnerf best $n --run $T/${recipe}_seed0 --dyn $R/bound_big"
    echo "bound_cover_big $pr kpnerf best $n --run $T/${recipe}_seed0 --dyn $R/bound_cover_big --track cover"
    echo "paper_kpnerf_big $pr kpnerf best $n --run $T/paper_seed0 --dyn $R/paper_big"
    echo "nerf_big $pr nerf best $n --run $T/nerf_seed0 --dyn $R/nerf_big $EMB"
    echo "vae_big $pr vae best $n --run $T/vae_seed0 --dyn $R/vae_big $EMB"
    echo "perfect_dyn_big $pr oracle_keypoints_dyn best $n --dyn $R/truth_big"
    echo "expert $pr expert paper $n"
    echo "random $pr random paper $n"
    echo "oracle $pr oracle paper $n"
  done
  echo "bound_sim tiny kpnerf_sim best $ROW_TRIALS --horizon 10 --run $T/${recipe}_seed0"
}
if has rows; then
  mkdir -p "$OUT/rows"
  row_jobs | grep -E -- "${ROWS_ONLY:-.}" | while read -r name pr method protocol n args; do
    f=$OUT/rows/${name}_${protocol}_$pr.json
    [ -f "$f" ] && continue
    gif="--no-gif" && [ "$name $protocol" = "bound_big best" ] && gif="--gif-trial success"
    echo "timeout $LIMIT $K eval-mpc --env $TASK --method $method --data $D/dyn --preset $pr --protocol $protocol --trials $n --steps $MPC_STEPS --seed 9001 --out $f $gif $args > $OUT/rows/log_${name}_${protocol}_$pr.txt 2>&1"
  done | xargs -P "$P" -I{} bash -c {}
  stamp "rows ($(ls "$OUT"/rows/*.json 2>/dev/null | wc -l) JSONs)"
fi
if [ -n "${COPY:-}" ]; then
  mkdir -p "$COPY" && cp -r "$OUT" "$COPY/results_$TASK"
  tar czf "$COPY/runs_$TASK.tgz" --exclude='*.npz' -C "$RUNS" "train/$TASK/${recipe}_seed$first" \
    "dyn_s$first" 2>/dev/null
  # the table's runs (RUNS_COPY=1): every seed's bound run, the baselines and the dynamics
  [ -n "${RUNS_COPY:-}" ] && tar czf "$COPY/table_runs_$TASK.tgz" --exclude='*.npz' \
    --exclude='*/tb/*' -C "$RUNS" "train/$TASK" dyns 2>/dev/null
fi
