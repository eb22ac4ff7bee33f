"""Global init benchmark: splatreg.init.global_sweep.global_align next to Open3D and small_gicp.

Pairs come from :func:`splatreg.synthetic.make_pair` (the asymmetric object, independent surface
samplings, position noise ``0.3 %`` of the bbox diagonal, ``5 %`` uniform outliers in the source,
a random translation of 10 % of the diagonal).

* **Timing** (``global_align``, float32, default options): the first call in the process (compile
  + run) and the median of ``--repeats`` warm calls, at each size in ``--sizes``. The compiled
  program depends only on the sample sizes, so it compiles once for every cloud size and for both
  ``se3`` and ``sim3``; ``compile_s`` is first call minus warm call at the first size.
* **Recovery** at ``--n`` points over ``--seeds`` x rotations {5, 30, 90, 120, 180} deg: success
  is rotation error < 5 deg and translation error < 1 % of the bbox diagonal (the basin a local
  polish converges from). Peers in the same run: Open3D FPFH + RANSAC (a global registrar; voxel
  ``diag/50``, FPFH radius 5 voxels, 100k iterations, confidence 0.999), and two local methods
  started at identity, Open3D point-to-point ICP and small_gicp GICP (max correspondence distance
  10 % of the diagonal), which show where a local method alone fails.

Run: ``python bench/global_align_bench.py`` (5k/20k/50k timing, 3 seeds at 20k) or ``--quick``
(5k/20k timing, 1 seed at 5k). Writes ``bench/results/global_align_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np

ROTATIONS = (5.0, 30.0, 90.0, 120.0, 180.0)


def make(n: int, deg: float, seed: int):
    from splatreg.synthetic import make_pair

    target, source, T_gt = make_pair("asymmetric", n, rotation_deg=deg, noise=0.003,
                                     outliers=0.05, seed=seed)
    return np.asarray(target.means), np.asarray(source.means), T_gt


def time_global(sizes, repeats: int) -> list[dict]:
    import jax

    from splatreg.init.global_sweep import global_align

    rows, compile_s = [], None
    for n in sizes:
        tgt, src, _ = make(n, 120.0, 0)
        for transform in ("se3", "sim3"):
            t0 = time.perf_counter()
            jax.block_until_ready(global_align(tgt, src, transform=transform)[0])
            first = time.perf_counter() - t0
            warm = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(global_align(tgt, src, transform=transform)[0])
                warm.append(time.perf_counter() - t0)
            w = statistics.median(warm)
            if compile_s is None:
                compile_s = first - w
            rows.append(dict(n=n, transform=transform, first_s=first, warm_s=w))
    for r in rows:
        r["compile_s"] = compile_s
    return rows


def o3d_cloud(x, voxel):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(x, np.float64)))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    return pc


def peer_o3d_ransac(tgt, src, diag):
    import open3d as o3d

    reg = o3d.pipelines.registration
    voxel = diag / 50.0
    t, s = o3d_cloud(tgt, voxel), o3d_cloud(src, voxel)
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    ft, fs = reg.compute_fpfh_feature(t, param), reg.compute_fpfh_feature(s, param)
    res = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(res.transformation)


def peer_o3d_icp(tgt, src, diag):
    import open3d as o3d

    reg = o3d.pipelines.registration
    voxel = diag / 100.0
    res = reg.registration_icp(o3d_cloud(src, voxel), o3d_cloud(tgt, voxel), 0.1 * diag,
                               np.eye(4), reg.TransformationEstimationPointToPoint(),
                               reg.ICPConvergenceCriteria(max_iteration=50))
    return np.asarray(res.transformation)


def peer_small_gicp(tgt, src, diag):
    import small_gicp

    res = small_gicp.align(np.asarray(tgt, np.float64), np.asarray(src, np.float64),
                           registration_type="GICP", downsampling_resolution=diag / 100.0,
                           max_correspondence_distance=0.1 * diag, max_iterations=50)
    return np.asarray(res.T_target_source)


def ours(tgt, src, diag):
    from splatreg.init.global_sweep import global_align

    return np.asarray(global_align(tgt, src)[0], np.float64)


METHODS = {"splatreg global_align": ours, "open3d FPFH+RANSAC": peer_o3d_ransac,
           "open3d ICP (identity)": peer_o3d_icp, "small_gicp GICP (identity)": peer_small_gicp}


def recovery(n: int, seeds: int) -> list[dict]:
    from splatreg.synthetic import pose_error

    ours(*make(2000, 30.0, 99)[:2], 1.0)  # compile outside the timed runs
    rows = []
    for seed in range(seeds):
        for deg in ROTATIONS:
            tgt, src, T_gt = make(n, deg, seed)
            diag = float(np.linalg.norm(np.ptp(tgt, axis=0)))
            for name, fn in METHODS.items():
                t0 = time.perf_counter()
                T = fn(tgt, src, diag)
                dt = time.perf_counter() - t0
                err = pose_error(T, T_gt)
                rows.append(dict(method=name, seed=seed, rotation_deg=deg, time_s=dt,
                                 rot_deg=err["rot_deg"], trans_rel=err["trans"] / diag,
                                 success=bool(err["rot_deg"] < 5.0 and err["trans"] < 0.01 * diag)))
    return rows


def summarise(rows):
    out = []
    for name in METHODS:
        line = {"method": name}
        for deg in ROTATIONS:
            sel = [r for r in rows if r["method"] == name and r["rotation_deg"] == deg]
            line[f"{deg:g}"] = f"{sum(r['success'] for r in sel)}/{len(sel)}"
        sel = [r for r in rows if r["method"] == name]
        ok = [r["rot_deg"] for r in sel if r["success"]]
        line["median rot err (ok)"] = f"{statistics.median(ok):.2f}" if ok else "-"
        line["median time s"] = f"{statistics.median(r['time_s'] for r in sel):.3f}"
        out.append(line)
    return out


def table(rows, cols) -> str:
    head = "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n"
    return head + "\n".join("| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sizes", type=int, nargs="*")
    ap.add_argument("--n", type=int)
    ap.add_argument("--seeds", type=int)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    sizes = a.sizes or ([5000, 20000] if a.quick else [5000, 20000, 50000])
    n = a.n or (5000 if a.quick else 20000)
    seeds = a.seeds or (1 if a.quick else 3)
    timing = time_global(sizes, a.repeats)
    print("global_align timing (float32, default options; compile once for all sizes)")
    print(table([{k: (f"{v:.3f}" if isinstance(v, float) else v) for k, v in r.items()}
                 for r in timing], ["n", "transform", "first_s", "warm_s", "compile_s"]))
    rows = recovery(n, seeds)
    summary = summarise(rows)
    print(f"\nrecovery at n={n}: successes per rotation (deg), {seeds} seed(s), noise 0.3 % diag,"
          " 5 % outliers")
    print(table(summary, ["method"] + [f"{d:g}" for d in ROTATIONS]
                + ["median rot err (ok)", "median time s"]))
    out = Path(__file__).parent / "results" / "global_align_bench.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(dict(machine=platform.platform(), processor=platform.processor(),
                                   timing=timing, recovery=rows, summary=summary), indent=1))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
