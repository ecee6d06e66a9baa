#!/usr/bin/env python3
"""Prints issue 25's tables from bench/sensors/tables.sh's JSON files."""
import json
import pathlib
import sys

out = pathlib.Path(sys.argv[1])
rows = [
    ("HDL-64, as the map", "hdl64"),
    ("OS1-128", "os1-128"),
    ("OS1-32 (every 4th beam of the OS1-128)", "os1-32"),
    ("16 beams (every 8th)", "vlp16"),
    ("the 120° ahead of an HDL-64", "at128-cut"),
    ("an AT128, simulated", "at128"),
]


def cell(name):
    p = out / f"{name}.json"
    if not p.exists():
        return "—"
    r = json.loads(p.read_text())
    return (f"{100 * r['success_rate']:.1f} % / {100 * r['accurate_rate']:.1f} % "
            f"(retrieval {100 * r['recall_at_1']:.1f} %; {r['queries']} q; "
            f"{r['ms_per_query']:.0f} ms; failed ≤ {r['max_failed_confidence']:.2f})")


print("| queries | MulRan KAIST01 map → KAIST02 | KITTI 08 reverse revisits |")
print("|---|---|---|")
for label, s in rows:
    k08 = {"at128-cut": "08-at128"}.get(s, f"08-{s}")
    print(f"| {label} | {cell('kaist-' + s)} | {cell(k08)} |")
print()
print("| sim 08, RING, queries seen by | Protocol 1 AP | max F1 | R@1 | R@5 | query p50 / p99 ms |")
print("|---|---|---|---|---|---|")
for s in ["hdl64", "os1-32", "vlp16", "at128"]:
    p = out / f"pr-08-{s}.json"
    if p.exists():
        r = json.loads(p.read_text())
        print(f"| {s} | {r['protocol1_ap']:.3f} | {r['max_f1']:.3f} | {r['recall_at_1']:.3f} | "
              f"{r['recall_at_5']:.3f} | {r['query_ms_p50']:.1f} / {r['query_ms_p99']:.1f} |")
