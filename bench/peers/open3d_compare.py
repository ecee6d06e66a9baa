#!/usr/bin/env python3
"""Side-by-side registration against Open3D (FPFH + RANSAC + point-to-plane ICP).

Not part of the product: a developer's comparison, run in a venv outside the
repository (`python3 -m venv /tmp/peers && /tmp/peers/bin/pip install
open3d-cpu numpy`). Both register the same real KITTI pairs under the same
perturbations (placemap's `eval registration --perturb` set) in one run, so
the timings compare on the same machine state.

Open3D is set up as the issue asks: voxel 0.5 m, normals in 1.0 m (30 NN),
FPFH in 2.5 m (100 NN), mutual-filter RANSAC (100k iterations, 0.999,
0.75 m), then point-to-plane ICP (1.0 m). Its time is given two ways: the
whole pair, and the query side only (the target's features precomputed, as
a map stores them and as placemap's figure is taken).

usage: open3d_compare.py PLACEMAP_BINARY KITTI_ROOT [PAIRS]   (PAIRS: 95:94,199:198)
       open3d_compare.py PLACEMAP_BINARY KITTI_ROOT --relocalize [QUERY CANDIDATES]

--relocalize times what `placemap bench relocalize` times, in the same run:
one query (95) against its candidates (94, 199, 198, 10, 0), their features
precomputed, so the query's preparation plus one registration each; the
ratio of the medians is the README's "against Open3D" figure.
"""
import json, os, subprocess, sys, time

import numpy as np
import open3d as o3d

binary, root = sys.argv[1], sys.argv[2]
relocalize = len(sys.argv) > 3 and sys.argv[3] == "--relocalize"
pairs = [] if relocalize else [tuple(int(x) for x in p.split(":")) for p in (sys.argv[3] if len(sys.argv) > 3 else "95:94,199:198").split(",")]
PERTURBATIONS = [(0.0, (0.0, 0.0)), (90.0, (3.0, -2.0)), (180.0, (-2.5, 1.5)), (-143.0, (1.0, 4.0))]
VOXEL = 0.5

def read_poses(path):
    rows = np.loadtxt(path).reshape(-1, 3, 4)
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :] = rows
    return out

def read_tr(path):
    for line in open(path):
        if line.startswith("Tr:"):
            m = np.eye(4)
            m[:3, :] = np.array([float(v) for v in line.split()[1:]]).reshape(3, 4)
            return m
    raise SystemExit("no Tr in " + path)

tr = read_tr(os.path.join(root, "00", "calib.txt"))
cam = read_poses(os.path.join(root, "poses", "00.txt"))
lidar = np.linalg.inv(tr) @ cam @ tr

def scan(i):
    return np.fromfile(os.path.join(root, "00", "velodyne", f"{i:06d}.bin"), dtype=np.float32).reshape(-1, 4)[:, :3]

def prepare(xyz):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    down = pc.voxel_down_sample(VOXEL)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=2.5, max_nn=100))
    return down, fpfh

def register(src, tgt):
    (sd, sf), (td, tf) = src, tgt
    reg = o3d.pipelines.registration
    ransac = reg.registration_ransac_based_on_feature_matching(
        sd, td, sf, tf, True, 1.5 * VOXEL,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(1.5 * VOXEL)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    icp = reg.registration_icp(sd, td, 1.0, ransac.transformation,
                               reg.TransformationEstimationPointToPlane())
    return icp.transformation

def errors(est, gt):
    d = np.linalg.inv(gt) @ est
    rot = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return rot, np.linalg.norm(est[:3, 3] - gt[:3, 3])

def relocalize_run():
    query = int(sys.argv[4]) if len(sys.argv) > 4 else 95
    cands = [int(c) for c in (sys.argv[5] if len(sys.argv) > 5 else "94,199,198,10,0").split(",")]
    truth_of = {c: np.linalg.inv(lidar[c]) @ lidar[query] for c in cands}
    prepared = {c: prepare(scan(c)) for c in cands}  # the map's side, once
    times, best = [], None
    for _ in range(5):
        t0 = time.perf_counter()
        q = prepare(scan(query))
        ests = {c: register(q, prepared[c]) for c in cands}
        times.append((time.perf_counter() - t0) * 1e3)
        best = ests
    ours = json.loads(subprocess.check_output(
        [binary, "bench", "relocalize", "--scans", os.path.join(root, "00", "velodyne"),
         "--query", f"{query:06d}", "--candidates", ",".join(f"{c:06d}" for c in cands), "--json"]))
    p50 = next(s["p50_ms"] for s in ours["stages"] if s["stage"] == "end to end")
    rot, te = errors(best[cands[0]], truth_of[cands[0]])
    print("| method | query + candidates | ms (median of runs) | error to the true candidate |")
    print("|---|---|---|---|")
    print(f"| Open3D FPFH + RANSAC + ICP | {query} + {len(cands)} | {np.median(times):.0f} | {rot:.2f}°, {te:.3f} m |")
    print(f"| placemap bench relocalize | {query} + {len(cands)} | {p50:.1f} (p50) | best {ours['best']['candidate']} |")
    print(f"placemap is {np.median(times) / p50:.1f}× faster on the same query and candidates")
    sys.exit(0)

if relocalize:
    relocalize_run()

rows = []
for (i, j) in pairs:
    truth = np.linalg.inv(lidar[j]) @ lidar[i]
    tgt_xyz = scan(j)
    tgt = prepare(tgt_xyz)
    for yaw, (dx, dy) in PERTURBATIONS:
        c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        delta = np.array([[c, -s, 0, dx], [s, c, 0, dy], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        src_xyz = scan(i) @ delta[:3, :3].T + delta[:3, 3]
        gt = truth @ np.linalg.inv(delta)
        t0 = time.perf_counter()
        src = prepare(src_xyz)
        t1 = time.perf_counter()
        est = register(src, tgt)
        t2 = time.perf_counter()
        full_t = time.perf_counter()
        prepare(tgt_xyz)  # what the whole pair costs: the target's side too
        full = (t2 - t0) + (time.perf_counter() - full_t)
        rot, te = errors(est, gt)
        rows.append(dict(pair=f"{i}:{j}", yaw=yaw, rot=rot, te=te, success=bool(rot <= 5 and te <= 2),
                         query_ms=(t2 - t0) * 1e3, pair_ms=full * 1e3))

ours = json.loads(subprocess.check_output(
    [binary, "eval", "registration", "--dataset", root, "--seq", "00", "--pairs",
     ",".join(f"{i}:{j}" for i, j in pairs), "--perturb", "--details", "--json"]))

o3d_q = np.median([r["query_ms"] for r in rows])
o3d_p = np.median([r["pair_ms"] for r in rows])
ours_ms = np.median([r["ms"] for r in ours["results"]])
print("| method | pairs | success | max rot ° | max trans m | ms a pair (query side) | ms a pair (both sides) |")
print("|---|---|---|---|---|---|---|")
print(f"| Open3D FPFH + RANSAC + ICP | {len(rows)} | {100*np.mean([r['success'] for r in rows]):.1f} % | "
      f"{max(r['rot'] for r in rows):.2f} | {max(r['te'] for r in rows):.3f} | {o3d_q:.0f} | {o3d_p:.0f} |")
print(f"| placemap (nfc) | {ours['pairs']} | {100*ours['success_rate']:.1f} % | "
      f"{ours['max_rotation_error_deg']:.2f} | {ours['max_translation_error_m']:.3f} | {ours_ms:.0f} | |")
print(f"placemap is {o3d_q / ours_ms:.1f}× faster on the query side (medians)")
