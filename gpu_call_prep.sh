# Snapshot HEAD's code (not the working tree, which may hold another engineer's uncommitted edits) for the device.
set -e
cd /work/main
mkdir -p artifacts/gpu_src
git rev-parse HEAD > artifacts/gpu_src/SHA
git archive --format=tar.gz -o artifacts/gpu_src/head.tgz HEAD src stages tests scripts pipeline.yaml
git status --short src stages tests scripts pipeline.yaml > artifacts/gpu_src/dirty.txt || true
ls -la artifacts/gpu_src; cat artifacts/gpu_src/SHA
# what travels (tracked files + the two carried paths) against the device's 64 MiB
git ls-files -z | xargs -0 stat -c %s | awk -v extra="$(du -sb .whl artifacts/gpu_src | awk '{s+=$1} END {print s}')" \
  '{s+=$1} END {t=(s+extra)/1048576; printf "travels: %.2f MiB of 64 (tracked %.2f)\n", t, s/1048576; exit (t > 63.9)}' \
  || { echo "over the device's 64 MiB: make room in the tree first"; exit 1; }
