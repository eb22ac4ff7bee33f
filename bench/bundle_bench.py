"""Bundle benchmark: the ten Stanford bunny scans registered jointly, against chaining the same
pairwise edges and against Open3D's multiway registration (PoseGraph + global_optimization).

Data: ``../shared/data/stanford_bunny`` (10 Cyberware range scans + ``bun.conf``). Each scan is
voxel-thinned to 2 mm and evenly strided to exactly ``--n`` points (3000; ``--quick`` 1500) so
every pairwise solve reuses one compiled program. Start: the ``bun.conf`` poses, each
non-reference scan perturbed by 5 deg about a random axis and 5 mm in a random direction
(seeded); errors are measured against ``bun.conf`` (bun000 is the identity reference).

Pipeline (shared by every method, measured once): 16 pairwise edges (the 6-scan ring, its
chords and the top / chin / ear scans to their overlapping neighbours), each
``splatreg.register(scans[i], scans[j], init=inv(P_i) P_j, residuals=[ICP(point_to_plane=True,
trim=0.4)])`` from the perturbed poses. Then, from the SAME edges:

* ``chain``: the sequential composition along the spanning tree (``BundleResult.chain_poses``).
* ``splatreg joint``: :func:`splatreg.bundle_register` with ``pairs={edge: T_ij}`` (Huber by
  default; Cauchy and plain least squares too), first call (compile + solve) and the median
  warm call, reported separately.
* ``open3d multiway``: ``PoseGraph`` with the chain as node poses, the spanning-tree edges
  certain and the rest uncertain, information matrices from
  ``get_information_matrix_from_point_clouds`` (1.5 x the 2 mm voxel), ``global_optimization``
  with Levenberg-Marquardt, ``edge_prune_threshold=0.25``, ``reference_node=0``.

Reported per method: median / max rotation error (deg) and translation error (mm) over the 9
non-reference scans, the per-scan errors, the max edge inconsistency (tangent norm) and time.
Run: ``python bench/bundle_bench.py`` (or ``--quick``); writes ``bench/results/bundle_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "stanford_bunny"
# indices in bun.conf order: bun000 bun045 bun090 bun180 bun270 top2 top3 bun315 chin ear_back
EDGES = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 7), (7, 0), (1, 6), (0, 6), (2, 6), (3, 9),
         (5, 9), (3, 5), (2, 9), (7, 8), (0, 8), (1, 7)]
VOXEL = 0.002


def read_scan(name: str) -> np.ndarray:
    """Vertices of an ASCII range-scan PLY (the range_grid element is skipped)."""
    with open(DATA / f"{name}.ply", "rb") as f:
        n = None
        while (line := f.readline().decode("ascii").strip()) != "end_header":
            if line.startswith("element vertex"):
                n = int(line.split()[2])
        return np.loadtxt(f, max_rows=n, usecols=(0, 1, 2))


def read_conf() -> dict:
    """``{name: T}`` scan -> world (bun.conf, read by :func:`_common.bunny_poses`), keyed
    without the ``.ply`` suffix."""
    return {name[:-4]: T for name, T in C.bunny_poses().items()}


def thin(p: np.ndarray, n: int) -> np.ndarray:
    _, first = np.unique(np.floor(p / VOXEL).astype(np.int64), axis=0, return_index=True)
    p = p[np.sort(first)]
    return p[np.linspace(0, len(p) - 1, n).astype(int)]


def as_splat(p: np.ndarray):
    import jax.numpy as jnp

    from splatreg.core.types import Gaussians

    m = len(p)
    return Gaussians(jnp.asarray(p, jnp.float32),
                     jnp.tile(jnp.asarray([1.0, 0, 0, 0], jnp.float32), (m, 1)),
                     jnp.full((m, 3), 1e-3, jnp.float32), jnp.zeros(m, jnp.float32))


def perturb(GT: np.ndarray, seed: int = 0) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = [GT[0]]
    for T in GT[1:]:
        ax, d = rng.normal(size=3), rng.normal(size=3)
        Tp = T.copy()
        Tp[:3, :3] = Rotation.from_rotvec(np.radians(5.0) * ax / np.linalg.norm(ax)).as_matrix() \
            @ T[:3, :3]
        Tp[:3, 3] += 0.005 * d / np.linalg.norm(d)
        out.append(Tp)
    return np.stack(out)


def errors(P: np.ndarray, GT: np.ndarray, names) -> dict:
    from splatreg.synthetic import pose_error

    e = [pose_error(P[k], GT[k]) for k in range(1, len(GT))]
    rot, tr = np.array([x["rot_deg"] for x in e]), 1e3 * np.array([x["trans"] for x in e])
    return {"median_rot_deg": float(np.median(rot)), "max_rot_deg": float(rot.max()),
            "median_trans_mm": float(np.median(tr)), "max_trans_mm": float(tr.max()),
            "per_scan": {names[k + 1]: {"rot_deg": float(rot[k]), "trans_mm": float(tr[k])}
                         for k in range(len(rot))}}


def measure_edges(scans, P0):
    from splatreg.pipelines.register import register
    from splatreg.residuals import ICP

    res = [ICP(point_to_plane=True, trim=0.4)]
    rel, times = {}, []
    for i, j in EDGES:
        t0 = time.perf_counter()
        r = register(scans[i], scans[j], init=np.linalg.inv(P0[i]) @ P0[j], residuals=res)
        times.append(time.perf_counter() - t0)
        rel[(i, j)] = np.asarray(r.T, np.float64)
    return rel, times


def splatreg_joint(scans, rel, P0, robust, repeats):
    from splatreg.pipelines.bundle import bundle_register

    def run():
        t0 = time.perf_counter()
        poses, info = bundle_register(scans, pairs=rel, init=P0, robust=robust, return_info=True)
        return np.stack(poses), info, time.perf_counter() - t0

    P, info, first = run()
    warm = [run() for _ in range(repeats)]
    info.timings["solve_s"] = statistics.median(w[1].timings["solve_s"] for w in warm)
    return P, info, first, statistics.median(w[2] for w in warm)


def open3d_multiway(pts, rel, chain):
    import open3d as o3d

    reg = o3d.pipelines.registration
    clouds = []
    for p in pts:
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        clouds.append(c)
    tree = _tree_edges(len(pts))
    t0 = time.perf_counter()
    graph = reg.PoseGraph()
    for T in chain:
        graph.nodes.append(reg.PoseGraphNode(T))
    for (i, j), T in rel.items():  # Open3D edge: source j -> target i, pose_i @ T_ij = pose_j
        info = reg.get_information_matrix_from_point_clouds(clouds[j], clouds[i], 1.5 * VOXEL, T)
        graph.edges.append(reg.PoseGraphEdge(j, i, T, info, uncertain=(i, j) not in tree))
    t_info = time.perf_counter() - t0
    opt = reg.GlobalOptimizationOption(max_correspondence_distance=1.5 * VOXEL,
                                       edge_prune_threshold=0.25, reference_node=0)
    t1 = time.perf_counter()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), opt)
    t_opt = time.perf_counter() - t1
    return np.stack([np.asarray(n.pose) for n in graph.nodes]), t_info, t_opt


def _tree_edges(n):
    from splatreg.pipelines.bundle import spanning_tree

    return {(i, j) for _, i, j in spanning_tree(n, EDGES)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1500 points per scan, 1 warm repeat")
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    n, repeats = (1500, 1) if args.quick else (args.n, args.repeats)

    import jax

    jax.config.update("jax_enable_x64", True)
    from splatreg.pipelines.bundle import pairwise_consistency

    conf = read_conf()
    names = list(conf)
    GT = np.stack([conf[k] for k in names])
    pts = [thin(read_scan(k), n) for k in names]
    scans = [as_splat(p) for p in pts]
    P0 = perturb(GT)
    print(f"bunny: {len(names)} scans x {n} points, {len(EDGES)} edges, start 5 deg / 5 mm; "
          f"{platform.processor() or platform.machine()}")
    rel, edge_times = measure_edges(scans, P0)
    print(f"pairwise register: {sum(edge_times):.1f} s total (first {edge_times[0]:.1f} s incl. "
          f"compile, median {statistics.median(edge_times[1:]):.2f} s)")

    results, joint_rows = {}, {}
    for robust in ("huber", "cauchy", None):  # the first call compiles the joint solve
        P, info, first, warm = splatreg_joint(scans, rel, P0, robust, repeats)
        results[robust] = info
        joint_rows[f"splatreg joint ({robust or 'least squares'})"] = dict(
            errors(P, GT, names), max_inconsistency=info.max_inconsistency, first_call_s=first,
            warm_s=warm, solve_s=info.timings["solve_s"],
            rejected_edges=[list(e) for e in info.rejected_edges], n_iters=info.n_iters)
    chain = results["huber"].chain_poses
    rows = {"start (perturbed conf)": dict(errors(P0, GT, names),
                                           max_inconsistency=pairwise_consistency(P0, rel)[0]),
            "chain (sequential)": dict(errors(chain, GT, names),
                                       max_inconsistency=results["huber"].chain_max_inconsistency),
            **joint_rows}
    P3, t_info, t_opt = open3d_multiway([np.asarray(p, np.float64) for p in pts], rel, chain)
    rows["open3d multiway"] = dict(errors(P3, GT, names),
                                   max_inconsistency=pairwise_consistency(P3, rel)[0],
                                   info_matrices_s=t_info, warm_s=t_opt)

    print(f"\n| method | median rot (deg) | max rot (deg) | median trans (mm) | max trans (mm) "
          f"| max edge inconsistency | warm time (s) |")
    print("|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        t = r.get("warm_s")
        ts = "" if t is None else f"{t:.4f}"
        if "first_call_s" in r:
            ts += f" (solve {r['solve_s']:.4f}; first call {r['first_call_s']:.2f})"
        print(f"| {name} | {r['median_rot_deg']:.3f} | {r['max_rot_deg']:.3f} | "
              f"{r['median_trans_mm']:.3f} | {r['max_trans_mm']:.3f} | "
              f"{r['max_inconsistency']:.4f} | {ts} |")
    print("\nper-scan rotation error (deg) / translation error (mm):")
    print("| scan | " + " | ".join(rows) + " |")
    print("|---|" + "---|" * len(rows))
    for k in names[1:]:
        cells = [f"{r['per_scan'][k]['rot_deg']:.2f} / {r['per_scan'][k]['trans_mm']:.2f}"
                 for r in rows.values()]
        print(f"| {k} | " + " | ".join(cells) + " |")
    out = Path(__file__).resolve().parent / "results" / "bundle_bench.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"n_points": n, "edges": EDGES, "repeats": repeats,
                               "pairwise_register_s": edge_times, "machine": platform.platform(),
                               "methods": rows}, indent=2))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
