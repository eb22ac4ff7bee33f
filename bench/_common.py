"""Helpers shared by the registration benchmarks: peers from one start, errors, tables, data.

* :func:`o3d_icp` / :func:`small_gicp_align` run the peers (Open3D ``registration_icp``
  point-to-point / point-to-plane, small_gicp ``align``) from a given start and return
  ``(T, seconds)``; Open3D's target normals (k = 30 nearest by default, ``normal_knn``) are
  estimated inside the timed call unless a prepared cloud is passed.
* :func:`errors` / :func:`success`: rotation (deg), translation and scale error against the
  truth, and the accuracy gate of the registration issue.
* :func:`bunny_pair`: a Stanford bunny scan pair (every 4th vertex, as the tests load them) as
  ``Gaussians`` with isotropic 0.5 mm scales, plus the ground truth from ``bun.conf``
  (``p_world = R(q)^T p + t``, see ``shared/data/README.md``).
* :func:`markdown`: a markdown table of dict rows.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
import platform
import time
from pathlib import Path

import numpy as np

BUNNY = Path(__file__).resolve().parents[2] / "shared" / "data" / "stanford_bunny"
NORMAL_KNN = 30


def machine() -> dict:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {"machine": platform.platform(), "cpus": os.cpu_count(), "load": load}


def errors(T, T_gt) -> dict:
    from splatreg.synthetic import pose_error

    e = pose_error(np.asarray(T, np.float64), np.asarray(T_gt, np.float64))
    return {"rot_err_deg": e["rot_deg"], "trans_err": e["trans"], "scale_err": e["scale_err"]}


def success(err: dict, diag: float, rot_deg=1.0, trans_frac=0.005, scale=0.01,
            trans_abs=None) -> bool:
    """Within ``rot_deg``, ``trans_frac`` of the bbox diagonal (or ``trans_abs``) and ``scale``."""
    tr = trans_abs if trans_abs is not None else trans_frac * diag
    return bool(err["rot_err_deg"] < rot_deg and err["trans_err"] < tr
                and err["scale_err"] < scale)


def bbox_diag(points) -> float:
    p = np.asarray(points, np.float64)
    return float(np.linalg.norm(p.max(0) - p.min(0)))


def centroid_start(target_pts, source_pts) -> np.ndarray:
    """Identity rotation, translation aligning the centroids (what the peers start from)."""
    T = np.eye(4)
    T[:3, 3] = np.mean(np.asarray(target_pts, np.float64), 0) - np.mean(
        np.asarray(source_pts, np.float64), 0)
    return T


def o3d_cloud(points, normals: bool = False, normal_knn: int = NORMAL_KNN):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(normal_knn))
    return pc


def o3d_icp(target_pts, source_pts, T0, *, plane: bool, max_dist: float, max_iters=100,
            target_cloud=None, normal_knn: int = NORMAL_KNN):
    """Open3D ICP; ``(T, seconds)``. Point-to-plane estimates target normals (``normal_knn``
    nearest) inside the timing unless ``target_cloud`` (with normals) is given."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d_cloud(source_pts)
    t0 = time.perf_counter()
    tgt = target_cloud if target_cloud is not None else o3d_cloud(target_pts, normals=plane,
                                                                  normal_knn=normal_knn)
    est = (reg.TransformationEstimationPointToPlane() if plane
           else reg.TransformationEstimationPointToPoint())
    res = reg.registration_icp(src, tgt, max_dist, np.asarray(T0, np.float64), est,
                               reg.ICPConvergenceCriteria(max_iteration=max_iters))
    return np.asarray(res.transformation), time.perf_counter() - t0


def small_gicp_align(target_pts, source_pts, T0, *, kind="GICP", max_dist: float,
                     max_iters=100, threads=None):
    """small_gicp ``align`` (its covariance / normal estimation and KD-trees inside the timing);
    ``(T, seconds)``. Its voxel downsampling cannot be switched off: the resolution is set to
    ``max |coordinate| / 2^16`` (well inside its 21-bit voxel keys; micrometres on the bunny,
    far below the point spacing), which merges nothing."""
    import small_gicp

    tgt = np.asarray(target_pts, np.float64)
    src = np.asarray(source_pts, np.float64)
    res_v = max(np.abs(tgt).max(), np.abs(src).max(), 1e-12) / 2.0**16
    t0 = time.perf_counter()
    res = small_gicp.align(tgt, src, np.asarray(T0, np.float64), registration_type=kind,
                           downsampling_resolution=res_v, max_correspondence_distance=max_dist,
                           max_iterations=max_iters, num_threads=threads or os.cpu_count())
    return np.asarray(res.T_target_source), time.perf_counter() - t0


def _bunny_points(name: str, stride: int = 4) -> np.ndarray:
    from plyfile import PlyData

    v = PlyData.read(str(BUNNY / name))["vertex"]
    return np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float32)[::stride]


def bunny_poses() -> dict:
    from scipy.spatial.transform import Rotation

    poses = {}
    for line in (BUNNY / "bun.conf").read_text().splitlines():
        parts = line.split()
        if parts[:1] != ["bmesh"]:
            continue
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(np.array(parts[5:9], float)).as_matrix().T
        T[:3, 3] = np.array(parts[2:5], float)
        poses[parts[1]] = T
    return poses


def bunny_pair(target_name: str, source_name: str):
    """``(target Gaussians, source Gaussians, T_gt source -> target)``."""
    import warnings

    poses = bunny_poses()
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # plyfile's empty range_grid cells
        for name in (target_name, source_name):
            out.append(scan_gaussians(_bunny_points(name)))
    return out[0], out[1], np.linalg.inv(poses[target_name]) @ poses[source_name]


def scan_gaussians(p):
    """A range scan's points as isotropic 0.5 mm Gaussians (the real-scan benches' splat)."""
    from splatreg.core.types import Gaussians

    n = len(p)
    return Gaussians(p, np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                     np.full((n, 3), 5e-4, np.float32), np.zeros(n, np.float32))


def write_json(path: Path, result) -> None:
    """``result`` as indented JSON at ``path`` (its folder made), and a line saying so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float))
    print(f"wrote {path}")


def fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(v)


def markdown(rows, cols) -> str:
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(out)


_PHASES = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
           "/jax/core/compile/backend_compile_duration": "compile_s"}


def phase_seconds(events) -> dict:
    """Per-program seconds of tracing, lowering and XLA compile (or cache load), heaviest
    first, and the phase totals, from ``(event, fun_name, seconds)`` triples recorded by a
    ``jax.monitoring`` duration listener."""
    per = defaultdict(lambda: {"trace_s": 0.0, "lower_s": 0.0, "compile_s": 0.0, "n": 0})
    for event, name, d in events:
        if event in _PHASES:
            key = (name or "?").removeprefix("jit(").removesuffix(")")
            per[key][_PHASES[event]] += d
            per[key]["n"] += _PHASES[event] == "compile_s"
    phases = ("trace_s", "lower_s", "compile_s")
    totals = {p: sum(v[p] for v in per.values()) for p in phases}
    top = sorted(per.items(), key=lambda kv: -sum(kv[1][p] for p in phases))
    return {"programs": sum(v["n"] for v in per.values()), **totals, "per_program": dict(top)}
