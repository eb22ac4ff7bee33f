"""Scale bench: ``register`` at capture sizes (100k / 300k / 1M Gaussians) against Open3D.

Scenes (a pair of independent samplings of one surface, the source moved by a known transform,
10 deg about a random axis and 5 % of the diagonal off, started from the identity):

* ``room``: the synthetic room (:func:`splatreg.synthetic.room_scene` sampling), 0.1 % noise;
* ``donut``: the largest trained splat in the shared data (45,624 Gaussians), resampled to size
  by drawing a point from each of ``n`` randomly chosen Gaussians (its mean plus its own
  covariance), independently for target and source.

Methods: ``default`` (``register(target, source)``: point-to-plane ICP with the truncated kernel),
``p2plane`` (``residuals=[ICP(point_to_plane=True)]``) and ``open3d p2plane`` (target normals
from 30 neighbours estimated inside the timing, no distance cap). Every (scene, size, method)
runs in a fresh process with the persistent compilation cache off, so ``first_s`` includes every
trace and compile; ``warm_s`` is the same call again. ``peak_rss_gib`` is the process's peak
resident set, ``rss_rise_gib`` that minus the resident set once the pair was built.

Run ``python bench/scale_bench.py [--sizes 100000 300000 1000000] [--scenes room donut]``;
writes ``bench/results/scale_bench.json`` and prints a table with the time ratio to Open3D.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _common as C  # noqa: E402

DONUT = HERE.parents[1] / "shared" / "data" / "3dgs" / "donut" / "fused.ply"
METHODS = ("default", "p2plane", "open3d p2plane")
SIZES = (100_000, 300_000, 1_000_000)


def _rss_gib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**30


def _resampled_donut(n: int, seed: int):
    """``n`` randomly chosen rows of the donut splat, each mean replaced by a point drawn from
    that Gaussian's own covariance."""
    from splatreg.core import lie
    from splatreg.io import load_ply
    from splatreg.synthetic.pairs import _take

    g = load_ply(str(DONUT))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(g), n)
    sub = _take(g, idx)
    R = np.asarray(lie.quat_to_rotmat(lie.quat_normalize(np.asarray(sub.quats, np.float64))))
    s = np.exp(np.asarray(sub.scales, np.float64)) if sub.log_scales else np.asarray(sub.scales)
    p = np.asarray(sub.means, np.float64) + np.einsum("nij,nj->ni", R, s * rng.normal(size=(n, 3)))
    return sub.replace(means=p.astype(np.float32))


def _pair(scene: str, n: int):
    from splatreg.synthetic import make_pair, make_transform_gt, transform_gaussians
    from splatreg.synthetic.primitives import rotation_matrix

    if scene == "room":
        t, s, T = make_pair("room", n, rotation_deg=10.0, noise=0.001, seed=0)
    else:
        t = _resampled_donut(n, seed=1)
        rng = np.random.default_rng(2)
        diag = C.bbox_diag(np.asarray(t.means))
        T = make_transform_gt(rotation_matrix(rng.normal(size=3), 10.0),
                              0.05 * diag * rng.normal(size=3) / np.sqrt(3.0))
        s = transform_gaussians(_resampled_donut(n, seed=3), np.linalg.inv(T))
    return t, s, T


def child(scene: str, n: int, method: str) -> dict:
    t, s, T_gt = _pair(scene, n)
    rss0 = _rss_gib()
    tp, sp = np.asarray(t.means), np.asarray(s.means)
    if method == "open3d p2plane":
        def run():
            return C.o3d_icp(tp, sp, np.eye(4), plane=True, max_dist=1e3 * C.bbox_diag(tp),
                             normal_knn=30)[0], {}
    else:
        import splatreg
        from splatreg.residuals import ICP

        kw = {} if method == "default" else {"residuals": [ICP(point_to_plane=True)]}

        def run():
            r = splatreg.register(t, s, **kw)
            return r.T, {"converged": r.converged, "n_iters": r.info.get("n_iters"),
                         "coarse_iters": r.info.get("coarse_iters")}
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        T, info = run()
        times.append(time.perf_counter() - t0)
    err = C.errors(T, T_gt)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {"scene": scene, "n": n, "method": method, "first_s": times[0], "warm_s": times[1],
            "peak_rss_gib": peak, "rss_rise_gib": peak - rss0, **err, **info}


def _run_child(scene, n, method, timeout):
    env = dict(os.environ, SPLATREG_CACHE_DIR="off")
    env = {k: v for k, v in env.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", scene, str(n), method]
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"scene": scene, "n": n, "method": method, "status": f"timeout {timeout} s"}
    if proc.returncode != 0:
        return {"scene": scene, "n": n, "method": method,
                "status": f"failed: {proc.stderr.strip().splitlines()[-1:]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", nargs=3, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    ap.add_argument("--scenes", nargs="+", default=["room", "donut"], choices=["room", "donut"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per child process")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "scale_bench.json")
    a = ap.parse_args(argv)
    if a.child:
        scene, n, method = a.child
        print(json.dumps(child(scene, int(n), method), default=float))
        return 0
    out = {**C.machine(), "rows": []}
    print(f"{out['machine']}, {out['cpus']} cpus, load {out['load']:.1f}")
    for scene in a.scenes:
        for n in a.sizes:
            base = None
            for m in ["open3d p2plane"] + [x for x in a.methods if x != "open3d p2plane"]:
                r = _run_child(scene, n, m, a.timeout)  # Open3D first: the others' baseline
                if m == "open3d p2plane":
                    base = r.get("warm_s")
                if base and r.get("warm_s"):
                    r["vs_open3d"] = r["warm_s"] / base
                out["rows"].append(r)
                print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                                  for k, v in r.items()}), flush=True)
    cols = ["scene", "n", "method", "first_s", "warm_s", "vs_open3d", "rot_err_deg", "trans_err",
            "peak_rss_gib", "rss_rise_gib", "n_iters", "status"]
    print(C.markdown(out["rows"], cols))
    C.write_json(a.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
