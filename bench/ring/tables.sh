#!/usr/bin/env bash
# The place-recognition and relocalization tables of issue 12 (README:
# "Place recognition"), Scan Context and RING side by side, plus the
# learned model's row: simulated worlds whose seeds (7, 21) were not used
# while RING was tuned (seed 11 was), at stride 3.
#
#   bench/ring/tables.sh OUT [SEEDS]     (release build; ~40 min on 2 cores)
#
# OUT gets the simulated sequences, one JSON a cell, and the PR-curve and
# track PNGs.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:?usage: bench/ring/tables.sh OUT [SEEDS]}
seeds=${2:-7 21}
pm=./target/release/placemap
data=../shared/data
poses=$data/kitti/poses
mkdir -p "$out"
sim() { # SEQ SEED DIR [FRAMES]
  local calib=$poses/Tr_04-12.txt
  [[ $1 == 00 ]] && calib=$poses/Tr_00-02.txt
  [[ -d $3 ]] || $pm simulate --trajectory "$poses/$1.txt" --calib "$calib" --out "$3" \
    --seed "$2" --stride 3 ${4:+--frames $4} >/dev/null
}
for seed in $seeds; do
  for seq in 00 08; do
    d=$out/sim$seq-s$seed
    sim $seq $seed "$d"
    for desc in scan-context ring; do
      $pm eval place-recognition --dataset "$d" --descriptor $desc --ground weight \
        --plot "$out/pr-$desc-$seq-s$seed.png" --json >"$out/pr-$desc-$seq-s$seed.json"
    done
    $pm eval place-recognition --dataset "$d" --model default --ground weight \
      --json >"$out/pr-learned-$seq-s$seed.json"
  done
  # reverse revisits through the service: a map of 08's frames 0–1500,
  # its later scans within 5 m that drive the other way
  sim 08 $seed "$out/08map-s$seed" 0..1500
  sim 08 $seed "$out/08later-s$seed" 1500..
  for desc in scan-context ring; do
    $pm eval cross-session --map "$out/08map-s$seed" --queries "$out/08later-s$seed" \
      --reverse-only --descriptor $desc --plot "$out/reverse-$desc-s$seed.png" \
      --json >"$out/reverse-$desc-s$seed.json"
  done
done
# cross-session: one world around MulRan KAIST01 and KAIST02, every 6th pose
k=$out/kaist-s11
[[ -d $k ]] || $pm simulate --trajectory $data/mulran/kaist01_poses.txt \
  --trajectory $data/mulran/kaist02_poses.txt --out "$k" --seed 11 --stride 6 >/dev/null
for desc in scan-context ring; do
  $pm eval cross-session --map "$k/00" --queries "$k/01" --descriptor $desc \
    --plot "$out/kaist-$desc.png" --json >"$out/kaist-$desc.json"
done
# descriptor time on the real scans, and queries at 1k–100k keyframes
$pm bench scan-context $data/kitti/00/velodyne --json >"$out/bench-scan-context.json"
$pm bench ring $data/kitti/00/velodyne --json >"$out/bench-ring.json"
python3 bench/ring/tables.py "$out"
