"""Sequence bench: 15 real scan pairs of differing sizes in one process, compiles included.

The pairs are the Stanford bunny's six neighbouring ring scans (bun000-bun045-bun090-bun180-
bun270-bun315-bun000, 30-40k points each at full resolution), then the same six with both
scans thinned to every 2nd point, then the first three thinned to every 3rd: 15 pairs, sizes
10k-40k. Each starts from the test gate's perturbed ground truth (``perturb_pose``, up to 15 deg
off). Success: within 1 deg and 2 mm.

Methods, each in a fresh process running all 15 pairs in order:

* ``default``: ``register(target, source, init=T0)``;
* ``open3d p2plane``: Open3D point-to-plane ICP with 30-neighbour target normals estimated
  inside the timing and a 1 cm correspondence cap (its best setting on these scans).

``default`` runs twice: with the persistent compilation cache off (every program traced and
compiled in the process), and with a warm cache (a scratch cache directory filled by a first
process, then a second process timed). ``total_s`` is the whole sequence's wall time in the
process, import excluded.

Run ``python bench/sequence_bench.py``; writes ``bench/results/sequence_bench.json`` and prints
a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _common as C  # noqa: E402

RING = ("bun000", "bun045", "bun090", "bun180", "bun270", "bun315")


def pairs() -> list:
    """``(target, source, stride)`` names and thinning of the 15 pairs, in run order."""
    ring = [(RING[i], RING[(i + 1) % len(RING)]) for i in range(len(RING))]
    return [(a, b, 1) for a, b in ring] + [(a, b, 2) for a, b in ring] + \
        [(a, b, 3) for a, b in ring[:3]]


def child(method: str) -> dict:
    import warnings

    from splatreg.synthetic import perturb_pose

    poses = C.bunny_poses()
    data = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # plyfile's empty range_grid cells
        for k, (a, b, stride) in enumerate(pairs()):
            tp = C._bunny_points(a + ".ply", stride)
            sp = C._bunny_points(b + ".ply", stride)
            T_gt = np.linalg.inv(poses[a + ".ply"]) @ poses[b + ".ply"]
            data.append((f"{a}/{b}/{stride}", tp, sp, T_gt, perturb_pose(T_gt, seed=k)))
    if method != "open3d p2plane":
        import splatreg
    rows = []
    t_all = time.perf_counter()
    for name, tp, sp, T_gt, T0 in data:
        t0 = time.perf_counter()
        if method == "open3d p2plane":
            T, converged = C.o3d_icp(tp, sp, T0, plane=True, max_dist=0.01)[0], True
        else:
            r = splatreg.register(C.scan_gaussians(tp), C.scan_gaussians(sp), init=T0)
            T, converged = r.T, r.converged
        err = C.errors(T, T_gt)
        rows.append({"pair": name, "n": (len(tp), len(sp)), "s": time.perf_counter() - t0,
                     "converged": bool(converged), **err,
                     "success": C.success(err, 0, trans_abs=2e-3)})
    return {"method": method, "total_s": time.perf_counter() - t_all, "pairs": rows}


def _run(method: str, cache: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["SPLATREG_CACHE_DIR"] = cache
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", method]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{method}: child failed\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def summary(run: dict, label: str, ref: float) -> dict:
    p = run["pairs"]
    return {"method": label, "total_s": run["total_s"], "vs_open3d": run["total_s"] / ref,
            "success": f"{sum(r['success'] for r in p)}/{len(p)}",
            "wrong_unflagged": sum(r["converged"] and not r["success"] for r in p),
            "median_rot_err_deg": float(np.median([r["rot_err_deg"] for r in p])),
            "median_trans_err_mm": 1e3 * float(np.median([r["trans_err"] for r in p]))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "sequence_bench.json")
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child), default=float))
        return 0
    if not (C.BUNNY / "bun000.ply").exists():
        print(f"skipping: {C.BUNNY} missing")
        return 0
    runs = {"open3d p2plane": _run("open3d p2plane", "off"),
            "default, empty cache": _run("default", "off")}
    with tempfile.TemporaryDirectory() as cache:
        _run("default", cache)  # fills the scratch cache
        runs["default, warm cache"] = _run("default", cache)
    ref = runs["open3d p2plane"]["total_s"]
    table = [summary(r, k, ref) for k, r in runs.items()]
    print(C.markdown(table, list(table[0])))
    C.write_json(args.out, {**C.machine(), "summary": table, "runs": runs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
