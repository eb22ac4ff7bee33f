"""Kernel benchmarks, one section per kernel family (``--sections knn,...``; all by default).

* ``knn`` -- exact k-nearest search, k = 1 and k = 16, N queries against N surface-like
  anchors (N = 20k and 200k; ``--quick`` 5k and 20k): anchors and queries are two independent
  area-uniform samplings of the synthetic ``asymmetric`` object (queries jittered by a quarter
  of the anchor spacing, as ICP correspondences are), float32. Methods: splatreg's
  :class:`~splatreg.spatial_index.SpatialIndex` (``build_index`` + ``knn_query``), scipy's
  ``cKDTree`` (build + ``query``, its default single worker), Open3D's ``KDTreeFlann`` (build +
  one ``search_knn_vector_3d`` call per query, the Python loop its API requires) and Open3D's
  batched ``core.nns.NearestNeighborSearch`` (build + ``knn_search``). Times are the best of
  ``--repeats`` interleaved runs (``block_until_ready``); splatreg's compile time (first call
  minus the best warm call) is reported apart. ``x ckd`` is the total over cKDTree's total,
  ``q x ckd`` the query alone over cKDTree's query (the ICP loop reuses one index). ``max|dd|``
  is the largest distance difference to cKDTree (all methods must be exact).

Run: ``python bench/kernels_bench.py`` (``--quick`` for the small sizes). Prints one table per
section and merges its results into ``bench/results/kernels_bench.json`` under the section's key
(other sections' keys are kept).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "kernels_bench.json"
SHAPE = "asymmetric"


def _best(fn, repeats: int):
    """Best wall time of ``repeats`` calls of ``fn`` and its last result."""
    best, out = np.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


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


def _splatreg_knn(anchors, queries, k: int, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    from splatreg.spatial_index import build_index, knn_query

    a, q = jnp.asarray(anchors), jnp.asarray(queries)

    def build():
        index = build_index(a)
        jax.block_until_ready(index.cell)
        return index

    def query(index):
        return jax.block_until_ready(knn_query(index, q, k))

    t0 = time.perf_counter()
    query(build())
    cold = time.perf_counter() - t0
    tb, index = _best(build, repeats)
    tq, (idx, dist) = _best(lambda: query(index), repeats)
    return dict(build=tb, query=tq, compile=max(cold - tb - tq, 0.0), idx=np.asarray(idx),
                dist=np.asarray(dist))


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


def bench_knn(args) -> dict:
    sizes = [5000, 20000] if args.quick else [20000, 200000]
    rows = []
    for n in sizes:
        anchors, queries = _knn_data(n)
        for k in (1, 16):
            res = {}
            for name, fn in KNN_METHODS.items():
                res[name] = fn(anchors, queries, k, args.repeats)
            ref = res["scipy cKDTree"]
            ref_total = ref["build"] + ref["query"]
            for name, r in res.items():
                total = r["build"] + r["query"]
                rows.append(dict(
                    size=n, k=k, method=name, build_s=r["build"], query_s=r["query"],
                    total_s=total, ratio_vs_ckdtree=total / ref_total,
                    query_ratio_vs_ckdtree=r["query"] / ref["query"],
                    compile_s=r.get("compile"),
                    max_abs_dist_diff=float(np.max(np.abs(r["dist"] - ref["dist"]))),
                    index_agreement=float(np.mean(r["idx"] == ref["idx"])),
                ))
            print(f"  knn n={n} k={k} done", file=sys.stderr, flush=True)
    return dict(machine=_machine(), shape=SHAPE, repeats=args.repeats, rows=rows)


def print_knn(out: dict) -> None:
    head = ("size", "k", "method", "build s", "query s", "total s", "x ckd", "q x ckd",
            "compile s", "max|dd|")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in out["rows"]:
        comp = "" if r["compile_s"] is None else f"{r['compile_s']:.2f}"
        print(f"| {r['size']} | {r['k']} | {r['method']} | {r['build_s']:.4f} | "
              f"{r['query_s']:.4f} | {r['total_s']:.4f} | {r['ratio_vs_ckdtree']:.2f} | "
              f"{r['query_ratio_vs_ckdtree']:.2f} | {comp} | {r['max_abs_dist_diff']:.1e} |")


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
