"""Solve-layer benchmark: the builtin LM (and the optimistix / jaxopt backends) next to Open3D
and small_gicp ICP, from a 10 degree start.

Pair: :func:`splatreg.synthetic.make_pair` on the asymmetric object, ``--n`` target and source
points (20k; ``--quick`` 5k), independent surface samplings, 0.1 % position noise, rotation 10 deg
about a random axis plus a translation of about 2 % of the bbox diagonal (what is left after
``register`` re-centres both clouds), float32. Every method starts at identity with all points
(no downsampling) and no correspondence-distance cap.

Cases: ``splatreg.solvers.solve`` with ``[ICP()]`` (point-to-point),
``[ICP(point_to_plane=True)]``, ``[ICP(), SDF(trunc_sigmas=3, weight=0.3, n_points=5000)]``,
Sim(3) point-to-point, and the point-to-point problem through ``backend="optimistix"`` /
``"jaxopt"``; Open3D ``registration_icp`` point-to-point and point-to-plane (target normals by
``estimate_normals`` k=30, timed separately as ``normals_s``), small_gicp ``ICP`` /
``PLANE_ICP`` (1 thread; its ``align`` includes its own normal estimation and KD-tree). Each
splatreg case reports the first call in the process (compile + prepare + solve), then the median
of ``--repeats`` warm calls as ``total_s`` with its ``prepare_s`` (index, normals, sampling:
every call, as ``register`` pays it) and ``solve_s`` (the compiled loop) from
``info["timings"]``. Peers report the median of ``--repeats`` calls. Accuracy: rotation /
translation error against the ground truth, iterations, stop reason. The machine's load is
printed: on a shared machine compare ratios within one run, not absolute times.

Run: ``python bench/solve_bench.py`` (or ``--quick``). Writes ``bench/results/solve_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

TRANSLATION = (0.03, -0.02, 0.015)  # ~2 % of the object's 1.9-unit bbox diagonal


def make(n: int, seed: int = 0):
    from splatreg.synthetic import make_pair

    target, source, T_gt = make_pair("asymmetric", n, rotation_deg=10.0, translation=TRANSLATION,
                                     noise=0.001, seed=seed)
    return target, source, np.asarray(T_gt, np.float64)


def err(T, T_gt) -> dict:
    from splatreg.synthetic import pose_error

    e = pose_error(np.asarray(T, np.float64), T_gt)
    return {"rot_err_deg": e["rot_deg"], "trans_err": e["trans"]}


def splatreg_cases():
    from splatreg.residuals import ICP, SDF

    return [
        ("splatreg ICP p2p (se3)", [ICP()], "se3", "builtin"),
        ("splatreg ICP p2plane (se3)", [ICP(point_to_plane=True)], "se3", "builtin"),
        ("splatreg ICP + SDF trunc 5k (se3)",
         [ICP(), SDF(trunc_sigmas=3.0, weight=0.3, n_points=5000)], "se3", "builtin"),
        ("splatreg ICP p2p (sim3)", [ICP()], "sim3", "builtin"),
        ("optimistix ICP p2p (se3)", [ICP()], "se3", "optimistix"),
        ("jaxopt ICP p2p (se3)", [ICP()], "se3", "jaxopt"),
    ]


def run_splatreg(tgt, src, T_gt, repeats: int) -> list[dict]:
    from splatreg.solvers import solve

    rows = []  # target / source are Gaussians (the SDF's sigma comes from the target's scales)
    for name, residuals, transform, backend in splatreg_cases():
        t0 = time.perf_counter()
        solve(residuals, tgt, src, transform=transform, backend=backend, max_iters=100)
        first = time.perf_counter() - t0
        runs = []
        for _ in range(repeats):
            T, info = solve(residuals, tgt, src, transform=transform, backend=backend,
                            max_iters=100)
            runs.append(info)
        med = lambda k: statistics.median(r["timings"][k] for r in runs)  # noqa: E731
        rows.append({"method": name, "first_call_s": first, "total_s": med("total_s"),
                     "prepare_s": med("prepare_s"), "solve_s": med("solve_s"),
                     "n_iters": info["n_iters"], "stop": info["stop_reason"], **err(T, T_gt)})
    return rows


def run_open3d(tgt, src, T_gt, repeats: int) -> list[dict]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt.astype(np.float64)))
    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.astype(np.float64)))
    t0 = time.perf_counter()
    t.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    normals_s = time.perf_counter() - t0
    crit = reg.ICPConvergenceCriteria(max_iteration=100)
    dist = 1e3  # no cap
    rows = []
    for name, est in (("open3d ICP p2p", reg.TransformationEstimationPointToPoint()),
                      ("open3d ICP p2plane", reg.TransformationEstimationPointToPlane())):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = reg.registration_icp(s, t, dist, np.eye(4), est, crit)
            times.append(time.perf_counter() - t0)
        row = {"method": name, "total_s": statistics.median(times), **err(res.transformation, T_gt)}
        if "plane" in name:
            row["normals_s"] = normals_s
        rows.append(row)
    return rows


def run_small_gicp(tgt, src, T_gt, repeats: int) -> list[dict]:
    import small_gicp

    rows = []
    for kind in ("ICP", "PLANE_ICP"):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = small_gicp.align(tgt.astype(np.float64), src.astype(np.float64),
                                   registration_type=kind, downsampling_resolution=1e-4,
                                   max_correspondence_distance=1e3, max_iterations=100,
                                   num_threads=1)
            times.append(time.perf_counter() - t0)
        rows.append({"method": f"small_gicp {kind}", "total_s": statistics.median(times),
                     "n_iters": int(res.iterations), **err(res.T_target_source, T_gt)})
    return rows


def table(rows) -> str:
    cols = ["method", "first_call_s", "total_s", "prepare_s", "solve_s", "normals_s", "n_iters",
            "stop", "rot_err_deg", "trans_err"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5k points, 2 repeats")
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    n, repeats = (5000, 2) if args.quick else (args.n, args.repeats)
    target, source, T_gt = make(n)
    rows = run_splatreg(target, source, T_gt, repeats)
    tgt, src = np.asarray(target.means), np.asarray(source.means)
    rows += run_open3d(tgt, src, T_gt, repeats)
    rows += run_small_gicp(tgt, src, T_gt, repeats)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"n = {n} points, float32, start 10 deg; {platform.machine()}, "
          f"{os.cpu_count()} cpus, load {load:.1f}")
    print(table(rows))
    out = Path(__file__).resolve().parent / "results" / "solve_bench.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"n": n, "repeats": repeats, "machine": platform.platform(),
                               "load": load, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
