"""Kernel benchmarks, one section per kernel family (``--sections knn,...``; all by default).

* ``knn`` -- exact k-nearest search, k = 1 and k = 16, N queries against N surface-like
  anchors (N = 20k and 200k; ``--quick`` 5k and 20k): anchors and queries are two independent
  area-uniform samplings of the synthetic ``asymmetric`` object (queries jittered by a quarter
  of the anchor spacing, as ICP correspondences are), float32. Besides these ``aligned``
  queries, each size also runs the same queries as a registration solver sees them in its
  first iterations, off the anchor surface: rotated 10 and 30 degrees about the centroid
  (``rot10`` / ``rot30``) and shifted by 5% of the bounding-box diagonal (``offset5%``); these
  rows compare splatreg, cKDTree and Open3D's batched search only. Methods: splatreg's
  :class:`~splatreg.search.index.SpatialIndex` (``build_index`` + ``knn_query``), scipy's
  ``cKDTree`` (build + ``query``, its default single worker), Open3D's ``KDTreeFlann`` (build +
  one ``search_knn_vector_3d`` call per query, the Python loop its API requires) and Open3D's
  batched ``core.nns.NearestNeighborSearch`` (build + ``knn_search``). Times are the best of
  ``--repeats`` runs (``block_until_ready``); splatreg's compile time (first call minus the best
  warm call) is reported apart. ``x ckd`` is the wall total over cKDTree's, ``q x ckd`` the
  query alone over cKDTree's query (the ICP loop reuses one index); ``cpu s`` / ``cpu x ckd``
  are the same totals in process CPU time (all threads), which a machine shared with other
  jobs distorts far less than wall time. ``max|dd|`` is the largest distance difference to
  cKDTree (all methods must be exact).

Run: ``python bench/kernels_bench.py`` (``--quick`` for the small sizes). Prints one table per
section and merges its results into ``bench/results/kernels_bench.json`` under the section's key
(other sections' keys are kept).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmark this checkout's splatreg, not another installed one
RESULTS = ROOT / "bench" / "results" / "kernels_bench.json"
SHAPE = "asymmetric"


class Clock:
    """Best wall and best process-CPU time of repeated calls (``Clock.best(fn, repeats)``)."""

    def __init__(self, wall: float = np.inf, cpu: float = np.inf):
        self.wall, self.cpu = wall, cpu

    def __add__(self, other):
        return Clock(self.wall + other.wall, self.cpu + other.cpu)

    @staticmethod
    def best(fn, repeats: int):
        clock, out = Clock(), None
        for _ in range(repeats):
            w, c = time.perf_counter(), time.process_time()
            out = fn()
            clock.wall = min(clock.wall, time.perf_counter() - w)
            clock.cpu = min(clock.cpu, time.process_time() - c)
        return clock, out


def _best(fn, repeats: int):
    return Clock.best(fn, repeats)


def _machine() -> dict:
    import jax

    return {
        "platform": platform.platform(), "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "jax": jax.__version__, "device": str(jax.devices()[0]),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "loadavg_start": os.getloadavg()[0],
    }


# --------------------------------------------------------------------------- knn


def _knn_data(n: int):
    from scipy.spatial import cKDTree

    from splatreg.synthetic.shapes import sample_surface

    anchors = sample_surface(SHAPE, n, seed=0).points.astype(np.float32)
    spacing = float(np.median(cKDTree(anchors[:20000]).query(anchors[:2000], 2)[0][:, 1]))
    spacing *= np.sqrt(min(n, 20000) / n)
    rng = np.random.default_rng(1)
    queries = sample_surface(SHAPE, n, seed=1).points
    queries = (queries + 0.25 * spacing * rng.standard_normal(queries.shape)).astype(np.float32)
    return anchors, queries


def _query_sets(anchors, queries) -> dict:
    """The aligned queries and their off-surface variants (see the module docstring)."""
    centre = anchors.mean(0)
    diag = float(np.linalg.norm(anchors.max(0) - anchors.min(0)))
    ax = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    kx = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])

    def rotated(deg):
        t = np.deg2rad(deg)
        r = np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx
        return ((queries - centre) @ r.T + centre).astype(np.float32)

    shift = 0.05 * diag * np.ones(3) / np.sqrt(3.0)
    return {"aligned": queries, "rot10": rotated(10), "rot30": rotated(30),
            "offset5%": (queries + shift).astype(np.float32)}


OFF_SURFACE_METHODS = ("splatreg SpatialIndex", "scipy cKDTree", "open3d core.nns (batched)")


def _splatreg_knn(anchors, queries, k: int, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    from splatreg.search.index import build_index, knn_query

    a, q = jnp.asarray(anchors), jnp.asarray(queries)

    def build():
        return jax.block_until_ready(build_index(a))

    def query(index):
        return jax.block_until_ready(knn_query(index, q, k))

    t0 = time.perf_counter()
    query(build())
    cold = time.perf_counter() - t0
    tb, index = _best(build, repeats)
    tq, (idx, dist) = _best(lambda: query(index), repeats)
    return dict(build=tb, query=tq, compile=max(cold - tb.wall - tq.wall, 0.0),
                idx=np.asarray(idx), dist=np.asarray(dist))


def _ckdtree_knn(anchors, queries, k: int, repeats: int) -> dict:
    from scipy.spatial import cKDTree

    tb, tree = _best(lambda: cKDTree(anchors), repeats)
    tq, (dist, idx) = _best(lambda: tree.query(queries, k), repeats)
    return dict(build=tb, query=tq, idx=idx.reshape(len(queries), k),
                dist=dist.reshape(len(queries), k))


def _open3d_flann_knn(anchors, queries, k: int, repeats: int) -> dict:
    import open3d as o3d

    def build():
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(anchors.astype(np.float64)))
        return o3d.geometry.KDTreeFlann(pcd)

    tb, tree = _best(build, repeats)
    q64 = queries.astype(np.float64)

    def query():
        idx = np.empty((len(q64), k), np.int64)
        d2 = np.empty((len(q64), k))
        for i, p in enumerate(q64):
            _, ii, dd = tree.search_knn_vector_3d(p, k)
            idx[i], d2[i] = np.asarray(ii), np.asarray(dd)
        return idx, d2

    tq, (idx, d2) = _best(query, 1)  # a Python loop over queries: one run is enough
    return dict(build=tb, query=tq, idx=idx, dist=np.sqrt(d2))


def _open3d_nns_knn(anchors, queries, k: int, repeats: int) -> dict:
    import open3d as o3d

    pts = o3d.core.Tensor(anchors)
    qs = o3d.core.Tensor(queries)

    def build():
        nns = o3d.core.nns.NearestNeighborSearch(pts)
        nns.knn_index()
        return nns

    tb, nns = _best(build, repeats)
    tq, (idx, d2) = _best(lambda: nns.knn_search(qs, k), repeats)
    return dict(build=tb, query=tq, idx=idx.numpy(), dist=np.sqrt(d2.numpy()))


KNN_METHODS = {
    "splatreg SpatialIndex": _splatreg_knn,
    "scipy cKDTree": _ckdtree_knn,
    "open3d KDTreeFlann (per-query loop)": _open3d_flann_knn,
    "open3d core.nns (batched)": _open3d_nns_knn,
}


def _knn_row(n, qname, k, name, r, ref) -> dict:
    total, ref_total = r["build"] + r["query"], ref["build"] + ref["query"]
    return dict(
        size=n, queries=qname, k=k, method=name, build_s=r["build"].wall,
        query_s=r["query"].wall, total_s=total.wall, ratio_vs_ckdtree=total.wall / ref_total.wall,
        query_ratio_vs_ckdtree=r["query"].wall / ref["query"].wall, cpu_total_s=total.cpu,
        cpu_ratio_vs_ckdtree=total.cpu / ref_total.cpu, compile_s=r.get("compile"),
        max_abs_dist_diff=float(np.max(np.abs(r["dist"] - ref["dist"]))),
        index_agreement=float(np.mean(r["idx"] == ref["idx"])))


def bench_knn(args) -> dict:
    sizes = [5000, 20000] if args.quick else [20000, 200000]
    rows = []
    for n in sizes:
        anchors, aligned = _knn_data(n)
        for (qname, queries), k in itertools.product(_query_sets(anchors, aligned).items(),
                                                     (1, 16)):
            res = {name: fn(anchors, queries, k, args.repeats)
                   for name, fn in KNN_METHODS.items()
                   if qname == "aligned" or name in OFF_SURFACE_METHODS}
            ref = res["scipy cKDTree"]
            rows += [_knn_row(n, qname, k, name, r, ref) for name, r in res.items()]
            print(f"  knn n={n} {qname} k={k} done", file=sys.stderr, flush=True)
    return dict(machine=_machine(), shape=SHAPE, repeats=args.repeats, rows=rows)


def print_knn(out: dict) -> None:
    head = ("size", "queries", "k", "method", "build s", "query s", "total s", "x ckd",
            "q x ckd", "cpu s", "cpu x ckd", "compile s", "max|dd|")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in out["rows"]:
        comp = "" if r["compile_s"] is None else f"{r['compile_s']:.2f}"
        print(f"| {r['size']} | {r.get('queries', 'aligned')} | {r['k']} | {r['method']} | "
              f"{r['build_s']:.4f} | "
              f"{r['query_s']:.4f} | {r['total_s']:.4f} | {r['ratio_vs_ckdtree']:.2f} | "
              f"{r['query_ratio_vs_ckdtree']:.2f} | {r['cpu_total_s']:.4f} | "
              f"{r['cpu_ratio_vs_ckdtree']:.2f} | {comp} | {r['max_abs_dist_diff']:.1e} |")


SECTIONS = {"knn": (bench_knn, print_knn)}


# --------------------------------------------------------------------------- main


def _merge(results: dict) -> None:
    """Write ``results`` into the JSON file, keeping the other sections' keys (atomic)."""
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    data.update(results)
    tmp = RESULTS.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float))
    os.replace(tmp, RESULTS)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sections", default=",".join(SECTIONS),
                   help=f"comma-separated subset of {sorted(SECTIONS)}")
    p.add_argument("--quick", action="store_true", help="small sizes")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per case (best kept)")
    args = p.parse_args(argv)
    names = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(names) - set(SECTIONS))
    if unknown:
        p.error(f"unknown section(s) {unknown}; choose from {sorted(SECTIONS)}")
    results = {}
    for name in names:
        run, show = SECTIONS[name]
        out = run(args)
        out["quick"] = bool(args.quick)
        out["machine"]["loadavg_end"] = os.getloadavg()[0]
        print(f"\n## {name}\n")
        show(out)
        results[name] = out
    _merge(results)
    print(f"\nwrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
