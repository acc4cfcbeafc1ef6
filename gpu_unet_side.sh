# The U-Net side job of a device call (issue #32): scripts/unet_paper_chain.py's Table III at the stones setting
# (table_level_stones60k_32000steps: 4 variants x seeds 0-2, 32000 steps each, on this machine's own
# collections of the 5735 policy, --code-here: a device copy has no git history; then Ours seed 0 at
# --lambda-edge 2, level_stones60k_32000steps_edge2, for the BCE), beside the walking arms of
# gpu_call1.sh, allocating GPU memory on demand up to 0.08 of it (its training split lives there: ~150 k frames,
# an estimated 1-2 GB), so it never takes the arms' preallocated 0.9.
# /tmp/u survives back-to-back calls: each call's `start` continues it.
# The device image lacks zstandard: stage 02 writes uncompressed MCAP (--compression none).
# usage: bash gpu_unet_side.sh start | stop   (stop: the chain's group ended, the finished runs and the running
#        run's progress copied into artifacts/unet_gpu_keep, that and the published pages into $OUT/unet_gpu.tgz.part00...;
#        here, from the repo root: cat <files_at>/unet_gpu.tgz.part* | tar xz: the kept runs and the log land in
#        artifacts/unet_gpu_keep, the pages in results/experiments/)
W=/tmp/u; KEEP=artifacts/unet_gpu_keep; TAG=2026-12-25_unet_paper_gpu
SHA="$(cat artifacts/gpu_src/SHA)"
CHAIN=(python3 scripts/unet_paper_chain.py --code-here "$SHA" --work-dir $W --keep-dir $KEEP --pgid-file $W/pgid
       --policy-run checkpoints/walk_terrain_stiff_stop_h100 --policy-recipe walk_terrain_v6_stiff_stop_noclock
       --collect-flags "--compression none" --stones-publish-tag $TAG --max-minutes 2
       --publish-dir "" --steps table_level_stones60k_32000steps level_stones60k_32000steps_edge2:0)
# a local rehearsal: UNET_SIDE_EXTRA="--profile smoke --more-frames 64 --more-frames-2 64 --steps
# table_level_stones1k_40steps" OUT=/tmp/out bash gpu_unet_side.sh start (later flags win)
read -r -a EXTRA <<< "${UNET_SIDE_EXTRA:-}"; CHAIN+=("${EXTRA[@]}")
mkdir -p $W
if [ "$1" = start ]; then
  [ -d $W/keep ] && rm -rf $KEEP && cp -r $W/keep $KEEP  # the previous call's kept runs
  XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=0.08 GAPHL_JAX_CACHE_DIR=$W/jax_cache \
      setsid "${CHAIN[@]}" >> $W/chain.log 2>&1 < /dev/null &
  echo "unet side job started (log $W/chain.log)"
elif [ "$1" = stop ]; then
  [ -f $W/pgid ] && kill -TERM -"$(cat $W/pgid)" 2>/dev/null; sleep 3
  [ -f $W/pgid ] && kill -KILL -"$(cat $W/pgid)" 2>/dev/null
  "${CHAIN[@]}" --keep-now --keep-progress >> $W/chain.log 2>&1
  rm -rf $W/keep && cp -r $KEEP $W/keep 2>/dev/null
  tail -5 $W/chain.log
  mkdir -p $KEEP && cp $W/chain.log $KEEP/chain.log
  tar czf $W/unet_gpu.tgz --ignore-failed-read $KEEP results/experiments/${TAG}_*
  split -b 15M -d -a 2 $W/unet_gpu.tgz $OUT/unet_gpu.tgz.part  # files over 15 MiB do not come back
  ls -la $OUT/unet_gpu.tgz.part*
fi
