#!/usr/bin/env python3
"""Prints the README's place-recognition tables from bench/ring/tables.sh's JSON."""
import glob
import json
import os
import sys

out = sys.argv[1]


def load(name):
    try:
        return json.load(open(os.path.join(out, name)))
    except (OSError, ValueError):  # not run (yet)
        return None


seeds = sorted({p.rsplit("-s", 1)[1][:-5] for p in glob.glob(os.path.join(out, "pr-ring-*-s*.json"))})
print("| descriptor | seq | seed | Protocol 1 AP | Protocol 2 AP | max F1 | R@1 | R@5 | descriptor ms | query p50 / p99 ms |")
print("|---|---|---|---|---|---|---|---|---|---|")
for seq in ["00", "08"]:
    for seed in seeds:
        for desc, label in [("scan-context", "Scan Context"), ("ring", "RING"), ("learned", "learned NetVLAD (default model)")]:
            r = load(f"pr-{desc}-{seq}-s{seed}.json")
            if r is None:
                continue
            p2 = "–" if r["protocol2_ap"] is None else f"{r['protocol2_ap']:.3f}"
            print(f"| {label} | sim {seq} | {seed} | {r['protocol1_ap']:.3f} | {p2} | {r['max_f1']:.3f} | "
                  f"{r['recall_at_1']:.3f} | {r['recall_at_5']:.3f} | {r['descriptor_ms']:.1f} | "
                  f"{r['query_ms_p50']:.2f} / {r['query_ms_p99']:.2f} |")
print()
print("| through the service | descriptor | queries | R@1 | R@5 | relocalized (5°, 2 m) | accurate (1°, 0.3 m) | ms a query |")
print("|---|---|---|---|---|---|---|---|")
rows = [(f"reverse-{d}-s{s}.json", f"sim 08 reverse revisits, seed {s}") for s in seeds for d in ["scan-context", "ring"]]
rows += [(f"kaist-{d}.json", "MulRan KAIST01 map, KAIST02 queries") for d in ["scan-context", "ring"]]
for name, label in rows:
    r = load(name)
    if r is None:
        continue
    print(f"| {label} | {r['descriptor']} | {r['queries']} | {r['recall_at_1']:.3f} | {r['recall_at_5']:.3f} | "
          f"{100 * r['success_rate']:.1f} % | {100 * r['accurate_rate']:.1f} % | {r['ms_per_query']:.0f} |")
print()
for d in ["scan-context", "ring"]:
    b = load(f"bench-{d}.json")
    if b is None:
        continue
    q = " · ".join(f"{r['keyframes']}: p50 {r['query_ms_p50']:.2f} / p99 {r['query_ms_p99']:.2f} ms" for r in b["queries"])
    print(f"- {b['descriptor']}: descriptor p50 {b['descriptor_ms_p50']:.2f} ms, p99 {b['descriptor_ms_p99']:.2f} ms; queries {q}")
