#!/usr/bin/env python3
"""The ablation's two tables, as markdown, from bench/learned/ablation.sh's
JSON (WORK/eval). Seeds are averaged; ± is half the seed-to-seed range.

    python3 bench/learned/tables.py [WORK]
"""
import json
import os
import sys

work = sys.argv[1] if len(sys.argv) > 1 else "placemap-ablation"
ev = os.path.join(work, "eval")


def load(name):
    path = os.path.join(ev, name + ".json")
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return None
    with open(path) as f:
        return json.load(f)


def cell(values, fmt):
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    mean = sum(values) / len(values)
    if len(values) == 1:
        return fmt.format(mean)
    half = (max(values) - min(values)) / 2
    return (fmt + " ± " + fmt).format(mean, half)


def runs(variant):
    if variant == "handcrafted":
        return ["handcrafted"]
    return [f"{variant}-s1", f"{variant}-s2"]


variants = [("handcrafted", "FPFH + Scan Context"), ("uniform", "learned, uniform (LCDNet)"),
            ("ground", "learned, ground"), ("nfc", "learned, nfc")]

print("Table 1: place recognition (test worlds, seed 7)\n")
print("| descriptor | seq | Protocol 1 AP | Protocol 2 AP | max F1 | R@1 | R@5 |")
print("|---|---|---|---|---|---|---|")
for v, label in variants:
    for seq in ["00", "08"]:
        rs = [load(f"{r}-pr{seq}") for r in runs(v)]
        rs = [r for r in rs if r]
        if not rs:
            continue
        get = lambda k: [r.get(k) for r in rs]
        print(f"| {label} | sim {seq} | {cell(get('protocol1_ap'), '{:.3f}')} | "
              f"{cell(get('protocol2_ap'), '{:.3f}')} | {cell(get('max_f1'), '{:.3f}')} | "
              f"{cell(get('recall_at_1'), '{:.3f}')} | {cell(get('recall_at_5'), '{:.3f}')} |")

print("\nTable 2: registration success (≤ 5° and ≤ 2 m), with RME / TME over the successes\n")
print("| features | inference | sim 00 | sim 08 (reverse) | real KITTI, turned | Ouster, turned |")
print("|---|---|---|---|---|---|")
for v, label in variants:
    for w in ["uniform", "ground", "nfc"]:
        cells = []
        for data in ["reg00", "reg08", "kitti", "ouster"]:
            rs = [load(f"{r}-{w}-{data}") for r in runs(v)]
            rs = [r for r in rs if r]
            if not rs:
                cells.append(None)
                continue
            get = lambda k: [r.get(k) for r in rs]
            pct = [x * 100 for x in get("success_rate")]
            cells.append(f"{cell(pct, '{:.1f}')} % ({cell(get('rme_deg'), '{:.2f}')}°, "
                         f"{cell(get('tme_m'), '{:.2f}')} m)")
        if all(c is None for c in cells):
            continue
        print(f"| {label} | {w} | " + " | ".join(c or "–" for c in cells) + " |")
