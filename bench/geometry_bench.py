"""Geometry / fuse benchmark: the Gaussian-SDF gradient field and the fusion dedupe passes.

Sections (``--sections sdf,dedupe``; both by default):

* ``sdf`` -- :func:`splatreg.functional.sdf_field` / :func:`sdf_field_trunc` (what
  ``gaussian_sdf_grad`` runs) on N queries against N anchors (20k; ``--quick`` 5k): two
  independent samplings of the synthetic ``asymmetric`` object, float32, queries jittered by
  sigma = 2 x the anchor spacing. Cases: the untruncated full field; ``trunc_sigmas=3`` with
  k=50 through the brute-force top-k and through the spatial index (its build timed
  separately); the truncated value differentiated by ``jax.value_and_grad`` instead of the closed
  form; and scipy's cKDTree k=50 query (build + query) as the neighbour-search reference.
  Compile time (first call minus a warm call) is reported apart from the warm run time (median
  of ``--repeats``, ``block_until_ready``); ``x full`` is the full field's warm time over the
  case's; ``|d - d_full| / sigma`` is the median deviation of the truncated proxy.
* ``dedupe`` -- :func:`splatreg.pipelines.fuse.voxel_dedupe` and :func:`splatreg.pipelines.fuse.knn_dedupe`
  (``use_index=True``) on a 2 x 100k concatenation (``--quick`` 2 x 20k) of two independent
  samplings of the same object, with the voxel / radius from ``auto_voxel_size`` /
  ``auto_knn_radius`` of the first splat; Open3D's ``voxel_down_sample`` on the same means with
  the same voxel is the reference for the voxel pass (it averages each voxel instead of keeping
  a member, so only its time and count compare). Each case runs in a fresh subprocess: one
  warm-up call (compilation), then the timed call. Peak memory is the rise of the process's peak
  RSS (``VmHWM``, reset through ``/proc/self/clear_refs`` after the warm-up) over its RSS just
  before the timed call.

Run: ``python bench/geometry_bench.py`` (or ``--quick``). Writes
``bench/results/geometry_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SHAPE = "asymmetric"
DEDUPE_CASES = ["voxel_dedupe", "knn_dedupe_index", "open3d_voxel_down_sample"]


def _has_index() -> bool:
    try:
        import splatreg.search.index  # noqa: F401
    except ImportError:
        return False
    return True


def _timed(fn, repeats: int):
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    warm = statistics.median(runs)
    return out, warm, max(0.0, first - warm)


# --------------------------------------------------------------------------- sdf section


def _sdf_data(n: int):
    import jax.numpy as jnp

    from splatreg.synthetic import sample_surface

    a, b = sample_surface(SHAPE, n, seed=0), sample_surface(SHAPE, n, seed=1)
    sigma = 2.0 * float(np.sqrt(a.area / n))
    jitter = np.random.default_rng(0).normal(scale=sigma, size=b.points.shape)
    f32 = jnp.float32
    return (jnp.asarray(a.points, f32), jnp.asarray(a.normals, f32),
            jnp.asarray(b.points + jitter, f32), sigma)


def bench_sdf(n: int, repeats: int) -> list[dict]:
    """Rows of the ``sdf`` section (see the module docstring)."""
    import jax

    from splatreg.functional import sdf_field, sdf_field_trunc

    q, nrm, p, sigma = _sdf_data(n)
    trunc = dict(k=50, trunc_sigmas=3.0)
    cases = [
        ("full field (every anchor)", lambda: sdf_field(q, nrm, None, p, sigma), None),
        ("trunc 3 sigma, brute top-k", lambda: sdf_field_trunc(q, nrm, None, p, sigma, **trunc),
         None),
    ]
    if _has_index():
        from splatreg.search.index import build_index

        t0 = time.perf_counter()
        index = jax.block_until_ready(build_index(q))
        build_s = time.perf_counter() - t0
        cases.append(("trunc 3 sigma, spatial index",
                      lambda: sdf_field_trunc(q, nrm, None, p, sigma, index=index, **trunc),
                      build_s))
    vg = jax.jit(jax.value_and_grad(
        lambda x: sdf_field_trunc(q, nrm, None, x, sigma, **trunc)[0].sum()))
    cases.append(("trunc brute, autodiff gradient", lambda: vg(p), None))
    rows, d_full, t_full = [], None, None
    for label, fn, build_s in cases:
        out, warm, compile_s = _timed(fn, repeats)
        d = np.asarray(out[0])
        if d_full is None:
            d_full, t_full = d, warm
        dev = float(np.median(np.abs(d - d_full)) / sigma) if d.ndim == 1 else None
        rows.append({"case": label, "warm_s": warm, "compile_s": compile_s,
                     "points_per_s": n / warm, "x_full": t_full / warm,
                     "index_build_s": build_s, "median_dev_over_sigma": dev})
    rows.append(_kdtree_row(np.asarray(q), np.asarray(p), repeats, t_full))
    return rows


def _kdtree_row(q: np.ndarray, p: np.ndarray, repeats: int, t_full: float) -> dict:
    from scipy.spatial import cKDTree

    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        cKDTree(q).query(p, k=50)
        runs.append(time.perf_counter() - t0)
    warm = statistics.median(runs)
    return {"case": "peer: scipy cKDTree k=50 (build+query)", "warm_s": warm, "compile_s": 0.0,
            "points_per_s": len(p) / warm, "x_full": t_full / warm, "index_build_s": None,
            "median_dev_over_sigma": None}


# --------------------------------------------------------------------------- dedupe section


def _dedupe_data(n: int):
    from splatreg.core.types import concat_gaussians
    from splatreg.pipelines.fuse import auto_knn_radius, auto_voxel_size
    from splatreg.synthetic import sample_surface, splat_from_surface

    g1 = splat_from_surface(sample_surface(SHAPE, n, seed=0), seed=0)
    g2 = splat_from_surface(sample_surface(SHAPE, n, seed=1), seed=1)
    return concat_gaussians([g1, g2]), auto_voxel_size(g1), auto_knn_radius(g1)


def dedupe_worker(case: str, n: int) -> dict:
    import gc

    import jax

    from splatreg.pipelines.fuse import knn_dedupe, voxel_dedupe

    cat, voxel, radius = _dedupe_data(n)
    jax.block_until_ready(cat.means)
    if case == "voxel_dedupe":
        def run():
            return len(voxel_dedupe(cat, voxel))
    elif case == "knn_dedupe_index":
        def run():
            return len(knn_dedupe(cat, radius, use_index=True))
    elif case == "open3d_voxel_down_sample":
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(cat.means, np.float64)))

        def run():
            return len(pcd.voxel_down_sample(voxel).points)
    else:
        raise ValueError(f"unknown case {case!r}")
    t0 = time.perf_counter()
    run()  # warm-up: compilation and first-touch allocations
    first = time.perf_counter() - t0
    gc.collect()
    base = _rss_kib()
    exact = _reset_hwm()
    t0 = time.perf_counter()
    kept = run()
    elapsed = time.perf_counter() - t0
    return {"case": case, "time_s": elapsed, "first_call_s": first, "kept": kept,
            "n_in": len(cat), "voxel": voxel, "radius": radius,
            "peak_rss_delta_mib": max(0, _hwm_kib() - base) / 1024, "peak_exact": exact}


def bench_dedupe(n: int) -> list[dict]:
    """Rows of the ``dedupe`` section, one fresh subprocess per case."""
    rows = []
    for case in DEDUPE_CASES:
        if case == "knn_dedupe_index" and not _has_index():
            continue
        cmd = [sys.executable, __file__, "--worker", case, "--n", str(n)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return rows


def _rss_kib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


def _hwm_kib() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("VmHWM not found in /proc/self/status")


def _reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# --------------------------------------------------------------------------- driver


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def print_sdf(rows: list[dict], n: int) -> None:
    print(f"\n### gaussian_sdf_grad: {n} queries x {n} anchors, float32, k=50\n")
    print("| case | warm s | compile s | points/s | x full | index build s "
          "| median abs(d - d_full) / sigma |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['warm_s']:.3f} | {r['compile_s']:.2f} | "
              f"{r['points_per_s']:,.0f} | {r['x_full']:.2f} | {_fmt(r['index_build_s'], '.3f')} | "
              f"{_fmt(r['median_dev_over_sigma'], '.2e')} |")


def print_dedupe(rows: list[dict], n: int) -> None:
    print(f"\n### dedupe: 2 x {n} concatenation ({2 * n} Gaussians)\n")
    print("| case | time s | first call s | kept | peak RSS rise MiB |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['time_s']:.3f} | {r['first_call_s']:.2f} | {r['kept']} | "
              f"{r['peak_rss_delta_mib']:.1f} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="5k SDF queries, 2 x 20k dedupe")
    ap.add_argument("--sections", default="sdf,dedupe", help="comma list of: sdf, dedupe")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--worker", choices=DEDUPE_CASES, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(dedupe_worker(args.worker, args.n)))
        return
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = set(sections) - {"sdf", "dedupe"}
    if unknown:
        ap.error(f"unknown section(s): {', '.join(sorted(unknown))}")
    n_sdf, n_dd = (5_000, 20_000) if args.quick else (20_000, 100_000)
    result = {"machine": platform.platform(), "cpus": os.cpu_count(),
              "python": sys.version.split()[0], "quick": args.quick,
              "memory": "peak RSS rise (VmHWM reset via /proc/self/clear_refs), fresh subprocess"}
    if "sdf" in sections:
        result["sdf"] = {"n": n_sdf, "rows": bench_sdf(n_sdf, args.repeats)}
        print_sdf(result["sdf"]["rows"], n_sdf)
    if "dedupe" in sections:
        result["dedupe"] = {"n_per_splat": n_dd, "rows": bench_dedupe(n_dd)}
        print_dedupe(result["dedupe"]["rows"], n_dd)
    out = Path(__file__).resolve().parent / "results" / "geometry_bench.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
