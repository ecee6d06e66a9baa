#!/usr/bin/env bash
# The GPU check, for the day a device is lent: both UOT engines side by
# side in one short run. It needs only a built binary (with --features
# wgpu) and ../shared; on a GPU machine it finishes within 8 minutes.
#
#   bench/gpu/run.sh [BINARY]        # default: target/release/placemap
#
# OUT=DIR keeps the raw outputs (default: a temp folder, printed at the end;
# bench serve's simulated scans are kept in $OUT/work, so a rerun skips
# simulating). QUICK=1 runs smaller shapes, for a software adapter such as
# lavapipe, where the point is that the path runs, not how fast.
#
# What it runs, each on the cpu engine and then on wgpu:
#   1. bench uot, B = 1, 5, 32, N = M = 1024, 5 iterations (the kernel);
#   2. bench relocalize, one real KITTI query against 5 candidates;
#   3. bench serve, 32 concurrent clients (wgpu with batches of up to 32).
set -euo pipefail
cd "$(dirname "$0")/../.."
exe="${1:-target/release/placemap}"
[ -x "$exe" ] || { echo "no binary at $exe: cargo build --release --features wgpu" >&2; exit 2; }
[ -f ../shared/data/README.md ] || { echo "../shared/data is missing" >&2; exit 2; }
out="${OUT:-$(mktemp -d)}"
mkdir -p "$out"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
export RUST_LOG="${RUST_LOG:-warn}"

if [ "${QUICK:-0}" = 1 ]; then
    batches=1,5 uot_repeat=3 reloc_repeat=3 requests=32 queries=8 stride=12
    # a software device takes a minute a batch of 32 requests, past the
    # server's 30 s request deadline
    export PLACEMAP_REQUEST_TIMEOUT_MS="${PLACEMAP_REQUEST_TIMEOUT_MS:-600000}"
else
    batches=1,5,32 uot_repeat=7 reloc_repeat=15 requests=256 queries=40 stride=6
fi
start=$(date +%s)
step() { echo; echo "== $* ($(( $(date +%s) - start )) s in)"; }

step "the machine"
"$exe" --version 2>/dev/null || true
nproc | sed 's/^/cores: /'
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
command -v vulkaninfo >/dev/null && vulkaninfo --summary 2>/dev/null | grep -E "deviceName|driverInfo|deviceType" || true

step "1. bench uot: B = $batches, N = M = 1024, 5 iterations, both engines"
"$exe" bench uot --engine cpu,wgpu --batch "$batches" --size 1024 --iterations 5 \
    --repeat "$uot_repeat" --max-gib 64 | tee "$out/uot.md"

for engine in cpu wgpu; do
    step "2. bench relocalize, engine $engine"
    "$exe" bench relocalize --engine "$engine" --repeat "$reloc_repeat" | tee "$out/relocalize-$engine.md"
done

for engine in cpu wgpu; do
    # the CPU's batches are its default (8); a device wants them as large as
    # the clients make them
    batch=8
    [ "$engine" = wgpu ] && batch=32
    step "3. bench serve, 32 clients, engine $engine, batches of up to $batch"
    "$exe" bench serve --engine "$engine" --max-batch "$batch" --clients 32 \
        --requests "$requests" --queries "$queries" --stride "$stride" \
        --work "$out/work" | tee "$out/serve-$engine.md"
done

step "done"
echo "outputs in $out"
