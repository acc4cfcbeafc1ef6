#!/usr/bin/env bash
# CPU screening of two recipes on the plane (results/train/walk_screen_cpu.md): paper_flat vs walk_flat, 32 envs,
# one core each, teacher only, MIN minutes (default 75). Resumes from artifacts/screen/ckpt_<recipe>.
cd "$(dirname "$0")/.."
export GAPHL_JAX_CACHE_DIR=$PWD/artifacts/screen/cache
run() {  # recipe cpu
  taskset -c $2 .venv/bin/python stages/01_train_teacher_student.py --out-dir artifacts/screen/01_$1 --recipe $1 --methods sts \
    --ppo.num-envs 32 --num-iterations 100000 --ppo.unroll-length 24 --ppo.num-minibatches 4 --checkpoint-every 25 \
    --log-every 5 --ppo.gate-start-iteration 100000 --checkpoint-dir artifacts/screen/ckpt_$1 --resume --max-minutes ${MIN:-75} > artifacts/screen/$1.log 2>&1
}
run paper_flat 0 &
run walk_flat 1 &
wait
