#!/usr/bin/env python3
"""Side-by-side check of placemap's P_G against Patchwork++ (pypatchworkpp).

Not part of the product: a developer's comparison, run in a venv outside the
repository (`python3 -m venv /tmp/peers && /tmp/peers/bin/pip install
pypatchworkpp numpy`). Both run in this one process tree on the same scans in
the same order, so the timings compare on the same machine state.

usage: patchwork_compare.py PLACEMAP_BINARY SCAN_DIR [REPEAT]
"""
import glob, json, os, subprocess, sys, tempfile, time

import numpy as np
import pypatchworkpp

binary, scans = sys.argv[1], sys.argv[2]
repeat = int(sys.argv[3]) if len(sys.argv) > 3 else 5
files = sorted(glob.glob(os.path.join(scans, "*.bin")))
clouds = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]

params = pypatchworkpp.Parameters()
params.verbose = False
times, labels = [], []
for rep in range(repeat):
    pw = pypatchworkpp.patchworkpp(params)
    for c in clouds:
        t = time.perf_counter()
        pw.estimateGround(c)
        times.append(time.perf_counter() - t)
        if rep == 0:
            g = np.zeros(len(c), bool)
            g[np.asarray(pw.getGroundIndices(), dtype=np.int64)] = True
            labels.append(g)

ours = json.loads(subprocess.check_output(
    [binary, "bench", "ground", scans, "--repeat", str(repeat), "--json"]))

with tempfile.TemporaryDirectory() as out:
    subprocess.check_output([binary, "ground", scans, "--out", out, "--pcd-data", "ascii"])
    tp = fp = fn = 0
    for f, theirs in zip(files, labels):
        lines = open(os.path.join(out, os.path.basename(f)[:-4] + ".pcd")).read().split("\n")
        fields = next(l for l in lines if l.startswith("FIELDS")).split()[1:]
        data = lines[next(i for i, l in enumerate(lines) if l.startswith("DATA")) + 1:]
        p = np.array([float(l.split()[fields.index("ground_prob")]) for l in data if l.strip()])
        mine = p > 0.5
        tp += int((mine & theirs).sum()); fp += int((mine & ~theirs).sum()); fn += int((~mine & theirs).sum())

pw_ms = 1e3 * float(np.mean(times))
print("| | ms a scan (mean) | ratio to Patchwork++ |")
print("|---|---|---|")
print(f"| Patchwork++ (pypatchworkpp, 1 thread) | {pw_ms:.2f} | 1.00 |")
one = ours["one_thread_ms"]["mean"]; allt = ours["all_threads_ms"]["mean"]
print(f"| placemap P_G, 1 thread | {one:.2f} | {pw_ms / one:.2f}x faster |")
print(f"| placemap P_G, {ours['all_threads']} threads | {allt:.2f} | {pw_ms / allt:.2f}x faster |")
print(f"agreement on ground (P_G > 0.5 vs Patchwork++ ground), {len(files)} scans: "
      f"F1 {2*tp/(2*tp+fp+fn):.4f}, precision {tp/(tp+fp):.4f}, recall {tp/(tp+fn):.4f}")
