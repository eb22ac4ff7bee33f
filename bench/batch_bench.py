"""Batch benchmark: ``register_batch`` against a Python loop over ``register``, 1 and 2 host devices.

Pairs: ``--pairs`` (64; ``--quick`` 8) pairs from :func:`splatreg.synthetic.make_pair` on the
asymmetric object, ``--n`` (5000; ``--quick`` 1000) Gaussians per splat plus a few per pair (all
pairs in one shape bucket), independent surface samplings, 0.1 % noise, 10 degree rotation about a
seeded random axis plus make_pair's default translation (10 % of the bbox diagonal, random
direction), float32, identity init, the same residual list for every method
(``--residuals icp``: ``[ICP()]`` point-to-point; ``default``: the ``register`` default
ICP + truncated SDF).

Each configuration runs in its own subprocess (``XLA_FLAGS=--xla_force_host_platform_device_count``
1 or 2), which times:

* ``loop``: ``[splatreg.register(t, s, residuals=...) for t, s in pairs]`` (1-device run only);
* ``batch``: ``splatreg.register_batch(targets, sources, residuals=...)`` over every local device;
* peer ``small_gicp``: ``small_gicp.align(..., registration_type="ICP")`` looped over the pairs
  (1 thread per call, downsampling 1e-4 so every point is kept, 100 iterations; 1-device
  run only).

The first pass (compile + run) and the warm pass (median of ``--repeats``) are reported
separately; throughput = pairs / warm seconds. Accuracy: median / max rotation error (degrees).

Run: ``python bench/batch_bench.py`` (or ``--quick``). Writes ``bench/results/batch_bench.json``.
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

RESULTS = Path(__file__).resolve().parent / "results" / "batch_bench.json"


def make_pairs(n_pairs: int, n: int):
    from splatreg.synthetic import make_pair

    out = []
    for i in range(n_pairs):
        t, s, T = make_pair("asymmetric", n + i, rotation_deg=10.0, noise=0.001, seed=i)
        T = np.asarray(T, np.float64)
        out.append((t, s, T))
    return out


def residual_list(kind: str, targets):
    from splatreg.residuals import ICP

    if kind == "icp":
        return [ICP()]
    from splatreg.api import default_residuals
    from splatreg.quality import resolve_quality

    return default_residuals(targets[0], resolve_quality("full"))


def _timed(fn, repeats: int):
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        warm.append(time.perf_counter() - t0)
    return out, first, statistics.median(warm) if warm else first


def _rot_errors(Ts, pairs):
    from splatreg.synthetic import pose_error

    return [pose_error(np.asarray(T), p[2])["rot_deg"] for T, p in zip(Ts, pairs)]


def child(args) -> dict:
    import jax

    import splatreg

    pairs = make_pairs(args.pairs, args.n)
    targets, sources = [p[0] for p in pairs], [p[1] for p in pairs]
    res = residual_list(args.residuals, targets)
    rows = []

    def record(method, Ts, first, warm):
        err = _rot_errors(Ts, pairs)
        rows.append({"method": method, "n_devices": len(jax.devices()), "first_s": first,
                     "warm_s": warm, "pairs_per_s": len(pairs) / warm,
                     "rot_err_median_deg": float(np.median(err)),
                     "rot_err_max_deg": float(np.max(err))})

    out, first, warm = _timed(lambda: splatreg.register_batch(targets, sources, residuals=res),
                              args.repeats)
    record("register_batch", [r.T for r in out], first, warm)
    if args.with_loop:
        out, first, warm = _timed(
            lambda: [splatreg.register(t, s, residuals=res) for t, s in zip(targets, sources)],
            args.repeats)
        record("loop over register", [r.T for r in out], first, warm)
        import small_gicp

        def gicp():
            return [small_gicp.align(np.asarray(t.means, np.float64), np.asarray(s.means, np.float64),
                                     registration_type="ICP", downsampling_resolution=1e-4,
                                     max_correspondence_distance=1e3, max_iterations=100,
                                     num_threads=1).T_target_source
                    for t, s in zip(targets, sources)]

        out, first, warm = _timed(gicp, args.repeats)
        record("small_gicp ICP loop (peer)", out, first, warm)
    return {"rows": rows}


def run_child(n_dev: int, args, with_loop: bool) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_dev}",
               JAX_PLATFORMS="cpu")
    cmd = [sys.executable, __file__, "--child", "--pairs", str(args.pairs), "--n", str(args.n),
           "--repeats", str(args.repeats), "--residuals", args.residuals]
    if with_loop:
        cmd.append("--with-loop")
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"child ({n_dev} devices) failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 pairs of 1000 Gaussians")
    ap.add_argument("--pairs", type=int, default=None)
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--residuals", choices=("icp", "default"), default="icp")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--with-loop", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.pairs = args.pairs or (8 if args.quick else 64)
    args.n = args.n or (1000 if args.quick else 5000)
    if args.child:
        print(json.dumps(child(args)))
        return
    rows = run_child(1, args, with_loop=True)["rows"] + run_child(2, args, with_loop=False)["rows"]
    loop = next(r for r in rows if r["method"] == "loop over register")
    for r in rows:
        r["x_vs_loop"] = r["pairs_per_s"] / loop["pairs_per_s"]
    print(f"\n{args.pairs} pairs x {args.n} Gaussians, residuals={args.residuals}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores\n")
    print("| method | host devices | first call s | warm s | pairs/s | x loop | rot err median / max deg |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['method']} | {r['n_devices']} | {r['first_s']:.2f} | {r['warm_s']:.2f} | "
              f"{r['pairs_per_s']:.2f} | {r['x_vs_loop']:.2f} | "
              f"{r['rot_err_median_deg']:.3f} / {r['rot_err_max_deg']:.3f} |")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    meta = {"pairs": args.pairs, "n": args.n, "residuals": args.residuals,
            "repeats": args.repeats, "cpu_count": os.cpu_count(), "quick": args.quick,
            "load_avg": os.getloadavg()}
    RESULTS.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"\nwrote {RESULTS}")


if __name__ == "__main__":
    main()
