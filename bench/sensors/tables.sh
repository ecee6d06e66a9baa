#!/usr/bin/env bash
# The any-LiDAR table of issue 25 (README: "Queries from any LiDAR"):
# HDL-64 maps, queries seen by other sensors, relocalized through the
# service with no prior.
#
#   bench/sensors/tables.sh OUT [QUERIES]   (release build; ~30 min on 2 cores)
#
# - MulRan: one world around KAIST01 and KAIST02 (seed 11, every 6th
#   pose for the map, every 24th for the other sensors' queries), KAIST01 the map; KAIST02's queries as an HDL-64 saw them, as an
#   OS1-128 saw them (simulated), and cut from those: the 120° ahead of the
#   HDL-64 (at128), every 4th and every 8th beam of the OS1-128 (os1-32,
#   vlp16); and simulated with the at128 itself.
# - KITTI 08 (seed 21, stride 3): frames 0–1500 the map, the later scans
#   that drive those streets the other way the queries, the same rows.
# QUERIES a row (60 unless given), evenly spread; OUT gets one JSON and
# one track plot a row, and a PR-curve plot a sensor on sim 08.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:?usage: bench/sensors/tables.sh OUT [QUERIES]}
n=${2:-60}
pm=${PLACEMAP:-./target/release/placemap}
data=../shared/data
poses=$data/kitti/poses
mkdir -p "$out"
kaist() { # SENSOR DIR STRIDE (the world is the same at any stride)
  [[ -d $2 ]] || $pm simulate --trajectory $data/mulran/kaist01_poses.txt \
    --trajectory $data/mulran/kaist02_poses.txt --out "$2" --seed 11 --stride "$3" \
    --sensor "$1" >/dev/null
}
kitti08() { # SENSOR DIR FRAMES
  [[ -d $2 ]] || $pm simulate --trajectory "$poses/08.txt" --calib "$poses/Tr_04-12.txt" \
    --out "$2" --seed 21 --stride 3 --frames "$3" --sensor "$1" >/dev/null
}
row() { # NAME MAP QUERIES [FLAGS…]
  local name=$1 map=$2 q=$3
  shift 3
  $pm eval cross-session --map "$map" --queries "$q" --max-queries "$n" \
    --plot "$out/$name.png" --details --json "$@" >"$out/$name.json"
}
kitti08 hdl64 "$out/08map" 0..1500
kitti08 hdl64 "$out/08later" 1500..
kitti08 os1-128 "$out/08later-os1" 1500..
for s in hdl64 os1-128 os1-32 vlp16 at128; do
  case $s in
    hdl64) q=$out/08later; f=() ;;
    os1-128) q=$out/08later-os1; f=() ;;
    os1-32 | vlp16) q=$out/08later-os1; f=(--query-sensor $s) ;;
    at128) q=$out/08later; f=(--query-sensor at128) ;;
  esac
  row "08-$s" "$out/08map" "$q" --reverse-only "${f[@]}"
done
kaist hdl64 "$out/kaist" 6
kaist os1-128 "$out/kaist-os1" 24
kaist at128 "$out/kaist-at128" 24
row kaist-hdl64 "$out/kaist/00" "$out/kaist/01"
row kaist-os1-128 "$out/kaist/00" "$out/kaist-os1/01"
row kaist-os1-32 "$out/kaist/00" "$out/kaist-os1/01" --query-sensor os1-32
row kaist-vlp16 "$out/kaist/00" "$out/kaist-os1/01" --query-sensor vlp16
row kaist-at128-cut "$out/kaist/00" "$out/kaist/01" --query-sensor at128
row kaist-at128 "$out/kaist/00" "$out/kaist-at128/01"
# place recognition on sim 08, a PR curve a query sensor
kitti08 hdl64 "$out/sim08" 0..
for s in hdl64 os1-32 vlp16 at128; do
  $pm eval place-recognition --dataset "$out/sim08" --descriptor ring \
    --query-sensor $s --plot "$out/pr-08-$s.png" --json >"$out/pr-08-$s.json"
done
python3 bench/sensors/tables.py "$out"
