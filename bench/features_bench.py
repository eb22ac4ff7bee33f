"""Feature-based init benchmark: splatreg "fast" / "features" / "robust" vs Open3D, same run.

Grids (each source randomly rotated about its ground truth):

* ``rotation``: the asymmetric synthetic object under uniformly drawn SO(3) rotations (SE(3)),
  plus Sim(3) cells at scale 0.8 and 1.3;
* ``partial``: the asymmetric object with 30 / 50 / 70 % of the source cropped away;
* ``bunny``: Stanford bunny scan pairs (ground truth from bun.conf);
* ``rooms``: the synthetic room cropped by 40-60 %, 0.2 % noise, 5 % outliers, 30-170 deg;
* ``splats``: crops of the three shared trained splats (:func:`splatreg.synthetic.split_pair`:
  disjoint halves of the Gaussians, each plane-cut so they overlap on 57 % / 75 % of a crop,
  0.1 % noise, 5 % outliers, a uniform random rotation).

On ``rooms`` / ``splats`` the methods are whole registrations: ``register`` with
``init="fast"`` / ``init="features"`` and the default residuals (``converged=False`` counts as
flagged) against Open3D FPFH + RANSAC + point-to-plane ICP, and success also needs the
translation error at the source's centroid below 1 % of the target's bbox diagonal.

Methods: ``fast`` (FPFH + batched RANSAC + keypoint polish, the seed), ``fast+LM``
(``register(init="fast", residuals=[ICP(point_to_plane=True, max_correspondence_distance=1.5
voxel)])``: the seed polished by the LM on point-to-plane ICP capped like the Open3D peer's),
``features`` (the partial-overlap registrar; a flagged ambiguous result counts as "flagged",
never as a success), ``robust`` (Open3D seed + overlap-aware refine) and Open3D's
``registration_ransac_based_on_feature_matching`` + point-to-plane ICP (with_scaling on Sim(3)
cells), on the same auto voxel.

Success: rotation error < ``--deg`` (default 2) degrees and relative scale error < 1 %. Every
method runs twice per cell; times are medians of the second (warm) call, and the very first call
of each method, which compiles, is reported apart as ``first_s``. Run ``python bench/features_bench.py [--quick]``; writes
``bench/results/features_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

from splatreg.init.features import FeaturesUnavailable, feature_align, robust_feature_align
from splatreg.synthetic import make_pair, pose_error

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stanford_bunny"
OUT = Path(__file__).resolve().parent / "results" / "features_bench.json"


def _o3d_register(tgt, src, voxel, with_scale):
    import open3d as o3d

    reg = o3d.pipelines.registration

    def pcd(x):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(x, np.float64)))

    def describe(c):
        d = c.voxel_down_sample(voxel)
        d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        return d, reg.compute_fpfh_feature(
            d, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))

    ct, cs = pcd(tgt), pcd(src)
    (dt, ft), (ds, fs) = describe(ct), describe(cs)
    r = reg.registration_ransac_based_on_feature_matching(
        ds, dt, fs, ft, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(with_scale), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    ct.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    est = (reg.TransformationEstimationPointToPoint(True) if with_scale
           else reg.TransformationEstimationPointToPlane())
    return np.asarray(reg.registration_icp(cs, ct, 1.5 * voxel, r.transformation, est)
                      .transformation)


def _means(g):
    return np.asarray(g.means, np.float64)


def _as_gaussians(x):
    """Wrap a bare (N, 3) scan (the bunny) as isotropic Gaussians, as ``register`` expects."""
    from splatreg.core.types import Gaussians

    if hasattr(x, "means"):
        return x
    p = np.asarray(x, np.float32)
    n = len(p)
    return Gaussians(p, np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                     np.full((n, 3), 5e-4, np.float32), np.zeros(n, np.float32))


def _fast_lm(tgt, src, transform, voxel=None):
    """register(init="fast") + the LM on point-to-plane ICP, its correspondences capped at the
    same 1.5 voxels as the Open3D peer's ICP (partial-overlap scans need the cap)."""
    from splatreg.pipelines.register import register
    from splatreg.residuals.icp import ICP

    tgt, src = _as_gaussians(tgt), _as_gaussians(src)
    cap = None if voxel is None else 1.5 * voxel
    res = register(tgt, src, init="fast", transform=transform,
                   residuals=[ICP(point_to_plane=True, max_correspondence_distance=cap)])
    return np.asarray(res.T), {}


def _register_with(init):
    def run(tgt, src, transform):
        from splatreg.pipelines.register import register

        res = register(_as_gaussians(tgt), _as_gaussians(src), init=init, transform=transform)
        info = dict(res.info.get("init_info") or {})
        info["ambiguous"] = not res.converged  # a registration's flag is converged=False
        return np.asarray(res.T), info
    return run


def _partial_cells(grid, quick):
    """``rooms`` / ``splats`` cells: (name, target, source, T_gt, transform)."""
    from splatreg.io import load_ply
    from splatreg.synthetic import split_pair

    if grid == "rooms":
        cells = [(0.4, 30.0), (0.5, 60.0), (0.6, 120.0), (0.5, 170.0)] * (1 if quick else 2)
        for seed, (crop, rot) in enumerate(cells):
            t, s, T = make_pair("room", 8000, rotation_deg=rot, noise=0.002, outliers=0.05,
                                crop=crop, seed=seed)
            yield f"room{seed}_c{crop}_{rot:.0f}deg", t, s, T, "se3"
        return
    for name, path in SPLATS.items():
        if not path.exists():
            continue
        g = load_ply(str(path))
        for seed in range(2 if quick else 3):
            for keep in (0.7, 0.8):
                t, s, T = split_pair(g, keep, noise=0.001, outliers=0.05, seed=seed)
                yield f"{name}{seed}_k{keep}", t, s, T, "se3"


def _centroid_error(T, T_gt, src):
    """Translation error at the source's centroid (the origin may lie far from the scene)."""
    c = _means(src).mean(0) if hasattr(src, "means") else np.asarray(src, np.float64).mean(0)
    d = np.asarray(T, np.float64) - np.asarray(T_gt, np.float64)
    return float(np.linalg.norm(d[:3, :3] @ c + d[:3, 3]))


SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "3dgs"
SPLATS = {"donut": SHARED / "donut" / "fused.ply",
          "kacytran": SHARED / "kacytran1122_try_iter7000" / "point_cloud.ply",
          "fruit": SHARED / "supersplat_fruit_drops_minimal" / "fruit_drops_minimal.ply"}
PARTIAL_METHODS = ["register:fast", "register:features", "open3d"]

METHODS = {
    "fast": lambda t, s, tr: feature_align(t, s, mode="fast", transform=tr),
    "fast+LM": _fast_lm,
    "features": lambda t, s, tr: feature_align(t, s, mode="features", transform=tr),
    "robust": lambda t, s, tr: robust_feature_align(t, s, transform=tr),
    "register:fast": _register_with("fast"),
    "register:features": _register_with("features"),
}


def _bunny_pairs(n_pairs, rng):
    import open3d as o3d

    conf = C.bunny_poses()
    names = [("bun000.ply", "bun045.ply"), ("bun000.ply", "bun315.ply"),
             ("bun045.ply", "bun090.ply"), ("bun270.ply", "bun315.ply")][:n_pairs]
    for a, b in names:
        pa = np.asarray(o3d.io.read_point_cloud(str(DATA / a)).points)
        pb = np.asarray(o3d.io.read_point_cloud(str(DATA / b)).points)
        T_gt = np.linalg.inv(conf[a]) @ conf[b]
        R = Rotation.random(random_state=rng).as_matrix()
        c = pb.mean(0)
        T_rand = np.eye(4)
        T_rand[:3, :3], T_rand[:3, 3] = R, c - R @ c
        pb = pb @ R.T + T_rand[:3, 3]
        yield f"{a[:-4]}<-{b[:-4]}", pa.astype(np.float32), pb.astype(np.float32), \
            T_gt @ np.linalg.inv(T_rand), "se3"


def _synthetic(grid, n, quick):
    if grid == "rotation":
        Rs = Rotation.random(5 if quick else 20, random_state=7).as_matrix()
        for i, R in enumerate(Rs):
            t, s, T = make_pair("asymmetric", n, rotation_deg=R, seed=i)
            yield f"rot{i}", t, s, T, "se3"
        for i, scale in enumerate((0.8, 1.3) * (1 if quick else 2)):
            t, s, T = make_pair("asymmetric", n, rotation_deg=Rotation.random(random_state=100 + i)
                                .as_matrix(), scale=scale, transform="sim3", seed=50 + i)
            yield f"sim3_s{scale}_{i}", t, s, T, "sim3"
    else:
        for crop in (0.3, 0.5, 0.7):
            for seed in range(1 if quick else 3):
                t, s, T = make_pair("asymmetric", n, rotation_deg=Rotation.random(
                    random_state=200 + seed).as_matrix(), crop=crop, seed=seed)
                yield f"crop{crop}_s{seed}", t, s, T, "se3"


def _call(m, tgt, src, transform, voxel):
    if m == "open3d":
        if voxel is None:  # our seed fell back (no keypoint voxel): 1/33 of the diagonal
            pts = _means(tgt) if hasattr(tgt, "means") else np.asarray(tgt, np.float64)
            voxel = float(np.linalg.norm(np.ptp(pts, 0))) / 33
        return _o3d_register(_means(tgt) if hasattr(tgt, "means") else tgt,
                             _means(src) if hasattr(src, "means") else src,
                             voxel, transform == "sim3"), {}
    if m == "fast+LM":
        return _fast_lm(tgt, src, transform, voxel)
    return METHODS[m](tgt, src, transform)


def _run_cell(name, tgt, src, T_gt, transform, methods, deg, rows, first, trans_tol=None):
    """Each method runs twice on the cell: the first call (which may compile for a new shape
    bucket) is kept in ``cold_s``, the second is the warm ``time_s``. ``trans_tol`` (a fraction
    of the target's bbox diagonal) adds a centroid-translation bound to success."""
    voxel = None
    diag = float(np.linalg.norm(np.ptp(_means(tgt) if hasattr(tgt, "means") else tgt, 0)))
    for m in methods:
        status, info, times = "ok", {}, []
        for _ in range(2):
            t0 = time.perf_counter()
            try:
                T, info = _call(m, tgt, src, transform, voxel)
            except FeaturesUnavailable as e:
                T, status = np.eye(4), f"unavailable: {e}"
            except Exception as e:  # a peer or the LM failing on a cell is a failed cell
                T, status = np.eye(4), f"error: {type(e).__name__}: {e}"
            times.append(time.perf_counter() - t0)
        if m in ("fast", "register:fast") and "feature" in info:
            voxel = info["feature"]["voxel"]
        if not np.isfinite(np.asarray(T)).all():  # a failed cell, reported (never ours so far)
            T, status = np.eye(4), "error: non-finite transform returned"
        e = pose_error(T, T_gt)
        e["trans_centroid"] = _centroid_error(T, T_gt, src)
        ok = e["rot_deg"] < deg and e["scale_err"] < 0.01 and (
            trans_tol is None or e["trans_centroid"] < trans_tol * diag)
        flagged = bool(info.get("ambiguous", False))
        rows.append(dict(cell=name, method=m, transform=transform, time_s=times[1],
                         cold_s=times[0], success=bool(ok and not flagged), flagged=flagged,
                         wrong_unflagged=bool(not ok and not flagged), status=status, **e))
        first.setdefault(m, times[0])


def _summary(rows, first):
    out = {}
    for (grid, m) in sorted({(r["grid"], r["method"]) for r in rows}):
        rs = [r for r in rows if r["grid"] == grid and r["method"] == m]
        warm = [r["time_s"] for r in rs]
        out[f"{grid}/{m}"] = dict(
            n=len(rs), success=sum(r["success"] for r in rs),
            flagged=sum(r["flagged"] for r in rs),
            wrong_unflagged=sum(r["wrong_unflagged"] for r in rs),
            median_rot_deg=statistics.median(r["rot_deg"] for r in rs),
            median_time_s=statistics.median(warm), first_s=first.get(m))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small grids, 8k-point clouds")
    ap.add_argument("--n", type=int, default=None, help="points per synthetic cloud (20000)")
    ap.add_argument("--deg", type=float, default=2.0, help="success threshold in degrees")
    ap.add_argument("--no-lm", action="store_true", help="skip the fast+LM column")
    ap.add_argument("--grids", default="rotation,partial,bunny,rooms,splats",
                    help="comma-separated subset of rotation, partial, bunny, rooms, splats")
    args = ap.parse_args()
    n = args.n or (8000 if args.quick else 20000)
    methods = ["fast", "fast+LM", "features", "robust", "open3d"]
    if args.no_lm:
        methods.remove("fast+LM")
    rows, first = [], {}
    rng = np.random.default_rng(0)
    want = set(args.grids.split(","))
    grids = [(g, _synthetic(g, n, args.quick)) for g in ("rotation", "partial") if g in want]
    if "bunny" in want and (DATA / "bun.conf").exists():
        grids.append(("bunny", _bunny_pairs(2 if args.quick else 4, rng)))
    grids += [(g, _partial_cells(g, args.quick)) for g in ("rooms", "splats") if g in want]
    for grid, cells in grids:
        partial = grid in ("rooms", "splats")
        for name, tgt, src, T_gt, tr in cells:
            start = len(rows)
            _run_cell(name, tgt, src, T_gt, tr, PARTIAL_METHODS if partial else methods,
                      args.deg, rows, first, trans_tol=0.01 if partial else None)
            for r in rows[start:]:
                r["grid"] = grid
            print(f"{grid:8s} {name:22s} " + "  ".join(
                f"{r['method']}:{r['rot_deg']:.2f}deg/{r['time_s']:.2f}s"
                + ("(amb)" if r["flagged"] else "") for r in rows[start:]), flush=True)
    summ = _summary(rows, first)
    print("\n| grid / method | success | flagged | wrong unflagged | median err (deg) | "
          "warm median (s) | first call (s) |\n|---|---|---|---|---|---|---|")
    for k, s in summ.items():
        print(f"| {k} | {s['success']}/{s['n']} | {s['flagged']} | {s['wrong_unflagged']} | "
              f"{s['median_rot_deg']:.3f} | {s['median_time_s']:.3f} | {s['first_s']:.2f} |")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(dict(config=dict(n=n, quick=args.quick, deg=args.deg),
                                   summary=summ, rows=rows), indent=1))
    print(f"\nwrote {OUT}")


if __name__ == "__main__":
    main()
