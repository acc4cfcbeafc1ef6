# Snapshot HEAD's code (not the working tree, which may hold another engineer's uncommitted edits) for the device.
set -e
cd /work/main
mkdir -p artifacts/gpu_src
git rev-parse HEAD > artifacts/gpu_src/SHA
git archive --format=tar.gz -o artifacts/gpu_src/head.tgz HEAD src stages tests scripts pipeline.yaml
git status --short src stages tests scripts pipeline.yaml > artifacts/gpu_src/dirty.txt || true
ls -la artifacts/gpu_src; cat artifacts/gpu_src/SHA
