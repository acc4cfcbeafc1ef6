#!/usr/bin/env bash
# Run the `gpu` profile's stages 01 -> 02 -> 03 (and the GPU benchmarks) as a sequence of short calls on a GPU
# machine whose commands are time-limited (e.g. 10 minutes each), keeping state in artifacts/gpu_run/.
#
#   bash scripts/gpu_session.sh train MINUTES   stage 01 (S-TS, gpu profile); resumes from artifacts/gpu_run/ckpt;
#                                                stops cleanly at a checkpoint after MINUTES (exit 75 = call again)
#   bash scripts/gpu_session.sh data             stage 02 (paper size: 100 envs, 10k frames) + stage 03 (4 variants)
#                                                on the policy folder from `train` (partial runs included)
#   bash scripts/gpu_session.sh eval             stage 04 (gpu profile) on the same policy and U-Nets
#   bash scripts/gpu_session.sh bench            physics sweep (1024 / 4096 / 8192 envs, per-slot cost at 4096)
#   bash scripts/gpu_session.sh bench-more       max_contact_points row + per-phase step breakdown at 4096 envs
#   bash scripts/gpu_session.sh pack DEST.tgz    everything small (no MCAP, no checkpoints) into one archive
#
# Every stage gets exactly the arguments the pipeline runner would give it for the profile
# (`gaphl.pipeline.resolve_params`), plus in/out folders under artifacts/gpu_run/. On a GPU box without a time
# limit, `make reproduce PROFILE=gpu` is the same run through the cache. Stage logs: artifacts/gpu_run/*.log.
set -uo pipefail
PY=${PY:-python3}
PROFILE=${PROFILE:-gpu}
R=${R:-artifacts/gpu_run}
mkdir -p "$R"

stage_args() {  # the runner's arguments for stage $1 under $PROFILE, one per line
  "$PY" - "$1" "$PROFILE" <<'EOF'
import sys
from gaphl import pipeline as p
from gaphl.cli import params_to_argv
pl = p.load_pipeline("pipeline.yaml")
print("\n".join(params_to_argv(p.resolve_params(pl, pl.stage(sys.argv[1]), sys.argv[2]))))
EOF
}

run_stage() {  # run_stage NAME SCRIPT OUT_DIR [extra args...]
  local name=$1 script=$2 out=$3; shift 3
  local -a args; mapfile -t args < <(stage_args "$name") || return 1
  mkdir -p "$out"
  echo "== $name: $script --out-dir $out ${args[*]} $*" | tee -a "$R/commands.txt"
  local t0=$SECONDS
  "$PY" "$script" --out-dir "$out" "${args[@]}" "$@" 2>&1 | tee -a "$R/$name.log"
  local rc=${PIPESTATUS[0]}
  echo "== $name: exit $rc after $((SECONDS - t0)) s" | tee -a "$R/commands.txt"
  return "$rc"
}

case "${1:-}" in
  train)
    minutes=${2:?minutes}
    run_stage 01_train_teacher_student stages/01_train_teacher_student.py "$R/01" \
      --checkpoint-dir "$R/ckpt" --resume --max-minutes "$minutes"
    ;;
  data)
    run_stage 02_collect_depth stages/02_collect_depth.py "$R/02" --policies-dir "$R/01/policies" || exit
    run_stage 03_train_unet stages/03_train_unet.py "$R/03" --dataset-dir "$R/02/dataset" ${UNET_EXTRA:-}
    ;;
  eval)
    run_stage 04_eval_sim stages/04_eval_sim.py "$R/04" --policies-dir "$R/01/policies" \
      --unet-dir "$R/03/unet" --curves-dir "$R/01/curves"
    ;;
  bench)  # ~9.5 min on an H100 (six ~40 s compiles): fills one 10-minute call
    "$PY" bench/physics_throughput.py --num-envs 1024 4096 8192 --slot-sweep 0 4 8 --slot-sweep-envs 4096 --repeats 2 \
      --no-variants --control-steps 50 --out results/bench/physics_gpu.md 2>&1 | tee "$R/bench.log"
    ;;
  bench-more)  # the max_contact_points row and the per-phase breakdown at 4096 envs (~4 min)
    "$PY" bench/physics_throughput.py --num-envs --slot-sweep --slot-sweep-envs 4096 --repeats 2 \
      --control-steps 50 --out results/bench/physics_gpu_variants.md 2>&1 | tee "$R/bench_more.log"
    "$PY" bench/step_breakdown.py --num-envs 4096 --slot-counts 0 4 2>&1 | tee -a "$R/bench_more.log"
    ;;
  pack)
    dest=${2:?dest.tgz}
    tar czf "$dest" --exclude='*.mcap' --exclude='ckpt' --exclude='tb' "$R" results 2>/dev/null
    ls -la "$dest"
    ;;
  *)
    sed -n 2,15p "$0"; exit 2 ;;
esac
