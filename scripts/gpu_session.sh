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
#   bash scripts/gpu_session.sh bench-multi [N..|side]  issue #18: stage-01 env steps/s of sts data parallel over N
#                                                devices at a fixed per-device batch (PER_DEVICE_ENVS, 4096), N = 1 2 4 8
#                                                (those the host has; ~3-4 min each on an H100), and `side` (4+ devices):
#                                                the four methods at once, one per device -> results/bench/multi_gpu.md
#                                                (BENCH_EXTRA: more stage-01 flags, e.g. the tests' fake env on a CPU)
#   bash scripts/gpu_session.sh walk RECIPE MIN  the walking run (results/train/walk.md): stage 01 with --recipe RECIPE
#                                                (walk_flat, then walk_terrain) at 4096 envs for MIN minutes, resumed
#                                                from artifacts/walk/ckpt (transfer checkpoint: networks, optimizers,
#                                                normalizer, curricula), then stage 04's flat (and, for walk_terrain,
#                                                stairs/gap) cells for teacher and student; packs ckpt, policy,
#                                                logs and the JAX compilation cache into $OUT for the next call
#   bash scripts/gpu_session.sh bench-throughput row cuts (bare physics) + training env steps/s per recipe, 4096 envs
#   bash scripts/gpu_session.sh restore checkpoints/RUN   here: a committed run -> artifacts/walk/ (then `walk` resumes it)
#   bash scripts/gpu_session.sh unpack DIR       here: unpack a call's $OUT files into artifacts/walk/ (the carry)
#   bash scripts/gpu_session.sh save checkpoints/RUN   here: artifacts/walk/ -> the committed run folder (newest transfer
#                                                checkpoint, policy folder, metrics); the next call restores from it
#   bash scripts/gpu_session.sh slim-wheels      here: drop the viewer/studio binaries and test data from .whl/
#                                                (35 -> 11 MB, so wheels + repo + a checkpoint fit the 64 MiB carry)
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
from gaphl import pipeline as pl
from gaphl.core.cli import params_to_argv
pipe = pl.load_pipeline("pipeline.yaml")
print("\n".join(params_to_argv(pl.stage_inputs(pl.resolve_params(pipe, pipe.stage(sys.argv[1]), sys.argv[2])))))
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
  walk)
    recipe=${2:?recipe}; minutes=${3:?minutes}
    W=${W:-artifacts/walk}
    case $W in /*) wabs=$W ;; *) wabs=$PWD/$W ;; esac
    export GAPHL_JAX_CACHE_DIR=${GAPHL_JAX_CACHE_DIR:-$wabs/jax_cache}
    mkdir -p "$W" "$GAPHL_JAX_CACHE_DIR"
    echo "== jax cache before: $(du -sh "$GAPHL_JAX_CACHE_DIR" | cut -f1) in $GAPHL_JAX_CACHE_DIR" | tee -a "$W/commands.txt"
    init=()
    if [ "$recipe" = walk_terrain ] && [ ! -d "$W/ckpt_terrain/sts/transfer" ]; then init=(--init-from "$W/ckpt"); fi
    # a lost transfer checkpoint: warm start from the run's policy folder (networks + normalizer)
    if [ "$recipe" = walk_flat ] && ! ls "$W"/ckpt/sts/transfer/iter_* >/dev/null 2>&1 && [ -d "$W/01_walk_flat/policies/sts" ]; then
      init=(--init-from-policy "$W/01_walk_flat/policies"); fi
    ck="$W/ckpt"; [ "$recipe" = walk_terrain ] && ck="$W/ckpt_terrain"
    t0=$SECONDS
    cmd=("$PY" stages/01_train_teacher_student.py --out-dir "$W/01_$recipe" --recipe "$recipe" --methods sts
         --ppo.num-envs "${NUM_ENVS:-4096}" --num-iterations "${ITERS:-6000}" --ppo.unroll-length 24 --checkpoint-every 50
         --log-every 10 --ppo.gate-start-iteration "${GATE_START:-1000}" --ppo.gate-ramp-iterations 300
         --checkpoint-dir "$ck" --resume --max-minutes "$minutes" "${init[@]}")
    echo "== ${cmd[*]}" | tee -a "$W/commands.txt"
    "${cmd[@]}" 2>&1 | tee -a "$W/train_$recipe.log"
    echo "== train exit ${PIPESTATUS[0]} after $((SECONDS - t0)) s" | tee -a "$W/commands.txt"
    if [ "${SKIP_EVAL:-0}" = 1 ]; then scen=(); else scen=(flat_forward_0.5 flat_forward_1.0); fi
    [ "$recipe" = walk_terrain ] && scen+=(stairs15_backward_0.5 stairs20_forward_0.5 stairs20_forward_0.8 gap40_forward_0.5)
    t1=$SECONDS
    [ ${#scen[@]} -gt 0 ] && "$PY" stages/04_eval_sim.py --out-dir "$W/04_$recipe" --policies-dir "$W/01_$recipe/policies" \
      --scenarios "${scen[@]}" --actors teacher student --modes height_noisy --num-rollouts 64 --no-trace \
      --curves-dir "$W/01_$recipe/curves" 2>&1 | tee -a "$W/eval_$recipe.log"
    echo "== eval exit ${PIPESTATUS[0]} after $((SECONDS - t1)) s" | tee -a "$W/commands.txt"
    echo "== jax cache after: $(du -sh "$GAPHL_JAX_CACHE_DIR" | cut -f1)" | tee -a "$W/commands.txt"
    if [ -n "${OUT:-}" ]; then
      tar czf "$OUT/ckpt.tgz" -C "$W" --exclude='iter_*' "$(basename "$ck")" && \
        tar czf - -C "$W" "$(basename "$ck")/sts/transfer" | split -b 15m - "$OUT/ckpt_transfer.tgz.part"
      tar czf "$OUT/run.tgz" -C "$W" --exclude='tb' "01_$recipe/policies" "01_$recipe/curves" "04_$recipe" \
        commands.txt "train_$recipe.log" "eval_$recipe.log" "01_$recipe/metrics.json" 2>/dev/null
      tar czf - -C "$W" jax_cache | split -b 15m - "$OUT/jax_cache.tgz.part"
      ls -la "$OUT"
    fi
    ;;
  bench-throughput)  # issue #15: row cuts (bare physics) + training iteration per recipe, 4096 envs (~8 min)
    "$PY" bench/physics_throughput.py --num-envs --slot-sweep --slot-sweep-envs 4096 --no-variants --control-steps 50 \
      --repeats 2 --row-cut-labels default "condim 1 + legs_waist" "condim 1 + legs_waist + ls 5" \
      --out results/bench/physics_rowcuts_gpu.md 2>&1 | tee "$R/bench_rows.log"
    "$PY" bench/train_throughput.py --num-envs 4096 --iterations 5 \
      --cases paper walk_flat walk_flat+cuts walk_terrain walk_terrain+cuts \
      --out results/bench/train_gpu.md 2>&1 | tee "$R/bench_train.log"
    [ -n "${OUT:-}" ] && cp results/bench/physics_rowcuts_gpu.md results/bench/train_gpu.md "$R"/bench_*.log "$OUT"/ ;;
  restore)  # here: a committed run (checkpoints/<run>/) -> artifacts/walk/, ready to carry into `walk`
    src=${2:?checkpoints/RUN}; W=${W:-artifacts/walk}; mkdir -p "$W/ckpt/sts" "$W/01_walk_flat"
    tar xzf "$src"/ckpt_transfer_iter*.tgz -C "$W"
    zcat "$src/metrics.jsonl.gz" > "$W/ckpt/sts/metrics.jsonl"
    rm -rf "$W/01_walk_flat/policies"; cp -r "$src/policies" "$W/01_walk_flat/policies"
    ls "$W"/ckpt/sts/transfer ;;
  unpack)  # here, after a call: DIR = the call's files_at
    src=${2:?dir}; W=${W:-artifacts/walk}; mkdir -p "$W"
    if ls "$src"/ckpt_transfer.tgz.part* >/dev/null 2>&1; then cat "$src"/ckpt_transfer.tgz.part* | tar xzf - -C "$W"; fi
    [ -f "$src/ckpt.tgz" ] && tar xzf "$src/ckpt.tgz" -C "$W"
    [ -f "$src/run.tgz" ] && tar xzf "$src/run.tgz" -C "$W"
    if ls "$src"/jax_cache.tgz.part* >/dev/null 2>&1; then rm -rf "$W/jax_cache"; cat "$src"/jax_cache.tgz.part* | tar xzf - -C "$W"; fi
    du -sh "$W"/* ;;
  save)  # here: artifacts/walk/ -> checkpoints/<run>/ (what `restore` reads; commit it)
    dest=${2:?checkpoints/RUN}; W=${W:-artifacts/walk}; recipe=${RECIPE:-walk_flat}
    ck=ckpt; [ "$recipe" = walk_terrain ] && ck=ckpt_terrain
    latest=$(ls -d "$W/$ck"/sts/transfer/iter_* 2>/dev/null | sort | tail -1)
    [ -n "$latest" ] || { echo "save: no transfer checkpoint under $W/$ck/sts/transfer (run unpack first)"; exit 1; }
    it=$(basename "$latest" | sed 's/iter_0*//')
    mkdir -p "$dest"; tmp=$(mktemp -d)
    tar czf "$tmp/ckpt_transfer_iter$it.tgz" -C "$W" "$ck/sts/transfer/$(basename "$latest")" || exit 1
    gzip -c "$W/$ck/sts/metrics.jsonl" > "$tmp/metrics.jsonl.gz" || exit 1
    cp -r "$W/01_$recipe/policies" "$tmp/policies" || exit 1
    rm -f "$dest"/ckpt_transfer_iter*.tgz; rm -rf "$dest/policies"
    mv "$tmp"/* "$dest"/ && rmdir "$tmp"
    ls -la "$dest"; echo "save: iteration $it -> $dest (commit it)" ;;
  slim-wheels)  # here: the mujoco viewer/studio/filament binaries and the mjx test data are not used on the device
    for w in .whl/mujoco-[0-9]*.whl; do zip -q -d "$w" 'mujoco/experimental/*' 'mujoco/_render_filament*' \
      'mujoco/_simulate*' 'mujoco/include/*' >/dev/null || true; done
    for w in .whl/mujoco_mjx-*.whl; do zip -q -d "$w" 'mujoco/mjx/test_data/*' >/dev/null || true; done
    du -sh .whl ;;
  bench-multi)  # issue #18 (README "Multiple GPUs"); one run per case, so a 10-minute call can take a few at a time
    shift; B=${B:-$R/bench_multi}; mkdir -p "$B"
    ndev=$("$PY" -c "import jax; print(jax.local_device_count())" 2>/dev/null | tail -1)
    per=${PER_DEVICE_ENVS:-4096}; iters=${ITERS:-20}
    cases=("$@")
    if [ ${#cases[@]} -eq 0 ]; then
      for n in 1 2 4 8; do [ "$n" -le "$ndev" ] && cases+=("$n"); done
      [ "$ndev" -ge 4 ] && cases+=(side)
    fi
    echo "== bench-multi: $ndev device(s), $per envs per device, $iters iterations per run: ${cases[*]}" | tee -a "$B/bench.log"
    for c in "${cases[@]}"; do
      if [ "$c" = side ]; then extra=(--methods sts cts baseline sts_nogait --ppo.num-envs "$per")
      elif [ "$c" -le "$ndev" ]; then extra=(--methods sts --ppo.num-envs $((per * c)) --devices-per-method "$c")
      else echo "== skip N=$c: only $ndev device(s)" | tee -a "$B/bench.log"; continue; fi
      rm -rf "${B:?}/$c"
      run_stage 01_train_teacher_student stages/01_train_teacher_student.py "$B/$c" --num-iterations "$iters" \
        --log-every 10 --checkpoint-every 100000 "${extra[@]}" ${BENCH_EXTRA:-} >> "$B/bench.log" 2>&1
      echo "== $c: exit $?" | tee -a "$B/bench.log"
    done
    "$PY" - "$B" "$per" "$iters" <<'PYEOF'
import json, sys
from pathlib import Path
b, per, iters = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
def info(case):
    p = b / case / "run_info" / "summary.json"
    return json.loads(p.read_text()) if p.is_file() else None
lines = ["# Multi-GPU stage-01 throughput (issue #18)", "",
         f"`bash scripts/gpu_session.sh bench-multi`: stage 01 (gpu profile flags, recipe paper) for {iters} iterations, "
         f"{per} envs per device; env steps/s of the last logged block of iterations (11-20 at ITERS=20; training "
         "incl. the update, without the compile; each run's run_info/summary.json).", "",
         "## One method (sts) data parallel over N devices", "",
         "| N | num_envs | device | env steps/s | per device | per device vs N=1 | compile s |",
         "|---|---|---|---|---|---|---|"]
base = None
for n in (1, 2, 4, 8):
    s = info(str(n))
    if not s:
        continue
    t = s["methods"]["sts"]
    sps = t["env_steps_per_s"]
    if n == 1:
        base = sps
    eff = f"{sps / n / base:.2f}" if base else "-"
    lines.append(f"| {n} | {per * n} | {t['device_kind']} | {sps:,.0f} | {sps / n:,.0f} | {eff} | {t['compile_s']:.0f} |")
s = info("side")
if s:
    lines += ["", "## The four methods side by side, one device each", "",
              f"Stage wall time {s['wall_s']:.0f} s for all four ({s['concurrent_device_groups']} device groups).", "",
              "| method | devices | env steps/s | compile s | wall s |", "|---|---|---|---|---|"]
    for m, t in s["methods"].items():
        visible = f"CUDA_VISIBLE_DEVICES={t['cuda_visible_devices']}: " if t.get("cuda_visible_devices") else ""
        lines.append(f"| {m} | {visible}{', '.join(t['devices'])} ({t['device_kind']}) | {t['env_steps_per_s']:,.0f} | "
                     f"{t['compile_s']:.0f} | {t['wall_s']:.0f} |")
out = Path("results/bench/multi_gpu.md")
out.parent.mkdir(parents=True, exist_ok=True)
out.write_text("\n".join(lines) + "\n")
print(out.read_text())
PYEOF
    if [ -n "${OUT:-}" ]; then cp results/bench/multi_gpu.md "$B/bench.log" "$OUT"/; fi ;;
  pack)
    dest=${2:?dest.tgz}
    tar czf "$dest" --exclude='*.mcap' --exclude='ckpt' --exclude='tb' "$R" results 2>/dev/null
    ls -la "$dest"
    ;;
  *)
    sed -n '2,/^set -uo/p' "$0" | sed '$d'; exit 2 ;;
esac
