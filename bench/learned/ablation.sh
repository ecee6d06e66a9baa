#!/usr/bin/env bash
# The learned-features ablation of issue 6, end to end, as measured for the
# README: simulate the training and test sequences, train uniform, ground
# and nfc with two seeds each (the default config), then evaluate every
# model and the handcrafted path. Each step is one placemap command; the
# results land as JSON in $WORK/eval.
#
#   bench/learned/ablation.sh [WORK]   (default: ./placemap-ablation)
#
# About 2 h 30 on a 2-core machine: 6 × 13 min of training, the rest
# evaluation. Set STEPS=simulate,train,eval to run only some steps, and
# VARIANTS="handcrafted nfc-s1 …" to run only some variants.
set -euo pipefail
cd "$(dirname "$0")/../.."
work=${1:-placemap-ablation}
steps=${STEPS:-simulate,train,eval}
mkdir -p "$work/models" "$work/eval"
b=${PLACEMAP_BIN:-}
if [[ -z $b ]]; then
    cargo build --release --bin placemap
    b=target/release/placemap
fi
poses=../shared/data/kitti/poses
data=../shared/data

if [[ $steps == *simulate* ]]; then
    # training worlds: seed 0 along the paper's training split
    for s in 05 06 07 09; do
        $b simulate --trajectory $poses/$s.txt --calib $poses/Tr_04-12.txt \
            --out "$work/sim$s" --seed 0 --stride 2
    done
    # test worlds: another seed, along the paper's test sequences
    $b simulate --trajectory $poses/00.txt --calib $poses/Tr_00-02.txt --out "$work/test00" --seed 7 --stride 3
    $b simulate --trajectory $poses/08.txt --calib $poses/Tr_04-12.txt --out "$work/test08" --seed 7 --stride 3
fi

train_set="$work/sim05,$work/sim06,$work/sim07,$work/sim09"
# VARIANTS picks some (handcrafted is the FPFH + Scan Context path)
read -r -a variants <<< "${VARIANTS:-handcrafted nfc-s1 uniform-s1 ground-s1 nfc-s2 uniform-s2 ground-s2}"
if [[ $steps == *train* ]]; then
    for v in "${variants[@]}"; do
        [[ $v == handcrafted ]] && continue
        w=${v%-s*}
        seed=${v#*-s}
        # models/default is nfc-s1: the same command with --out models/default
        $b train --dataset "$train_set" --weighting "$w" --seed "$seed" --out "$work/models/$v" --json \
            > "$work/models/$v.out"
    done
fi

# one variant's evaluations: place recognition (protocols 1 and 2) on both
# test sequences (once a variant), registration on their revisit pairs and
# on the real pairs under the given inference weighting
evaluate() {
    local name=$1 weighting=$2
    shift 2
    for seq in 00 08; do
        if [[ ! -s $work/eval/$name-pr$seq.json ]]; then
            if [[ $# -gt 0 ]]; then
                $b eval place-recognition --dataset "$work/test$seq" "$@" --json > "$work/eval/$name-pr$seq.json"
            else
                $b eval place-recognition --dataset "$work/test$seq" --ground weight --json \
                    > "$work/eval/$name-pr$seq.json"
            fi
        fi
        $b eval registration --dataset "$work/test$seq" --weighting "$weighting" --max-pairs 120 "$@" --json \
            > "$work/eval/$name-$weighting-reg$seq.json"
    done
    $b eval registration --dataset $data/kitti --seq 00 --pairs 95:94,199:198 --perturb \
        --weighting "$weighting" "$@" --json > "$work/eval/$name-$weighting-kitti.json"
    $b eval registration --dataset $data/ouster/os1-128 --sensor os1-128 --pairs 1:0,2:1 --perturb \
        --weighting "$weighting" "$@" --json > "$work/eval/$name-$weighting-ouster.json"
}

if [[ $steps == *eval* ]]; then
    for v in "${variants[@]}"; do
        if [[ $v == handcrafted ]]; then
            evaluate handcrafted nfc
            evaluate handcrafted uniform
            continue
        fi
        # each model as it would be deployed (its own weighting at
        # inference), and under LCDNet's and NFC's inference both, to
        # separate what training did from what inference does
        for w in $(printf '%s\n' "${v%-s*}" uniform nfc | awk '!seen[$0]++'); do
            evaluate "$v" "$w" --model "$work/models/$v"
        done
    done
fi
