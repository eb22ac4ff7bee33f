"""Batch benchmark: ``register_batch`` vs a Python loop over ``register``, 1 and 2 host devices.

Pairs: ``--pairs`` (64; ``--quick`` 8) pairs from :func:`splatreg.synthetic.make_pair` on the
asymmetric object, ``--n`` (5000; ``--quick`` 1000) Gaussians per splat plus a few per pair (all
pairs in one shape bucket), independent surface samplings, 0.1 % noise, 10 degree rotation about a
seeded random axis plus make_pair's default translation (10 % of the bbox diagonal, random
direction), float32, identity init, the same keyword arguments for every method
(``--residuals icp``: ``residuals=[ICP()]`` point-to-point; ``default``: the ``register`` default
ICP + truncated SDF; default ``quality`` and ``max_iters``).

Each configuration runs in its own subprocess (``XLA_FLAGS=--xla_force_host_platform_device_count``
1 or 2), which times:

* ``loop``: ``[splatreg.register(t, s, residuals=...) for t, s in pairs]`` (1-device run only),
  with where its time goes per pair (``register``'s own timings: the compiled solve call, the
  objective preparation, and the rest: validation, conditioning, padding, packaging);
* ``register_batch``: ``splatreg.register_batch(targets, sources, residuals=...)`` over every
  local device (``search="tiled"``, the default);
* ``register_batch search="index"``: the same with the voxel-hash index (the mapped, sharded
  program alone, without the kd-tile search);
* peer ``small_gicp``: ``small_gicp.align(..., registration_type="ICP")`` looped over the pairs
  (1 thread per call, downsampling 1e-4 so every point is kept, 100 iterations; 1-device
  run only).

The first pass (compile + run) and the warm pass (median of ``--repeats``) are reported
separately (``compile_s`` = first - warm); throughput = pairs / warm wall seconds, and pairs per
CPU second (user + system time of the child process, all threads: the fairer figure on a
shared, loaded machine; it cannot show a multi-device speed-up). Accuracy: median /
max rotation error (degrees) and the largest ``|T - T_loop|`` entry.

Run: ``python bench/batch_bench.py`` (or ``--quick``). Writes ``bench/results/batch_bench.json``
(``--quick``: ``batch_bench_quick.json``).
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
    from splatreg.pipelines.register import default_residuals
    from splatreg.quality import resolve_quality

    return default_residuals(targets[0], resolve_quality("full"))


def _cpu() -> float:
    """User + system CPU seconds of this process, every thread included."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _timed(fn, repeats: int):
    """``(out, first wall s, median warm wall s, median warm CPU s)``."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    warm, cpu = [], []
    for _ in range(repeats):
        c0, t0 = _cpu(), time.perf_counter()
        out = fn()
        warm.append(time.perf_counter() - t0)
        cpu.append(_cpu() - c0)
    return out, first, statistics.median(warm), statistics.median(cpu)


def _rot_errors(Ts, pairs):
    from splatreg.synthetic import pose_error

    return [pose_error(np.asarray(T), p[2])["rot_deg"] for T, p in zip(Ts, pairs)]


def _loop_breakdown(out) -> dict:
    """Mean seconds per pair of a loop over ``register``, from its own timings."""
    tot = [r.info["timings"]["register_s"] for r in out]
    solve = [r.info["timings"].get("solve_s", 0.0) for r in out]
    prep = [r.info["timings"].get("prepare_s", 0.0) for r in out]
    return {"register_s": float(np.mean(tot)), "compiled_solve_s": float(np.mean(solve)),
            "prepare_objective_s": float(np.mean(prep)),
            "python_shell_s": float(np.mean(np.subtract(tot, np.add(solve, prep))))}


def child(args) -> dict:
    import jax

    import splatreg

    pairs = make_pairs(args.pairs, args.n)
    targets, sources = [p[0] for p in pairs], [p[1] for p in pairs]
    res = residual_list(args.residuals, targets)
    rows, ref = [], {}

    def record(method, Ts, first, warm, cpu, **extra):
        err = _rot_errors(Ts, pairs)
        row = {"method": method, "n_devices": len(jax.devices()), "first_s": first,
               "warm_s": warm, "warm_cpu_s": cpu, "compile_s": max(first - warm, 0.0),
               "pairs_per_s": len(pairs) / warm, "pairs_per_cpu_s": len(pairs) / cpu,
               "rot_err_median_deg": float(np.median(err)),
               "rot_err_max_deg": float(np.max(err))}
        if "loop" in ref:
            row["max_abs_dT_vs_loop"] = float(max(np.abs(np.asarray(a) - b).max()
                                                  for a, b in zip(Ts, ref["loop"])))
        row.update(extra)
        rows.append(row)

    if args.with_loop:
        out, first, warm, cpu = _timed(
            lambda: [splatreg.register(t, s, residuals=res) for t, s in zip(targets, sources)],
            args.repeats)
        ref["loop"] = [r.T for r in out]
        record("loop over register", ref["loop"], first, warm, cpu,
               per_pair=_loop_breakdown(out))
    else:
        ref["loop"] = [np.asarray(T) for T in args.loop_T] if args.loop_T else None
        if ref["loop"] is None:
            ref.pop("loop")
    for search in ("tiled", "index"):
        out, first, warm, cpu = _timed(
            lambda: splatreg.register_batch(targets, sources, residuals=res, search=search),
            args.repeats)
        name = "register_batch" if search == "tiled" else 'register_batch search="index"'
        record(name, [r.T for r in out], first, warm, cpu, path=out[0].info["timings"]["path"])
    if args.with_loop:
        import small_gicp

        def gicp():
            return [small_gicp.align(np.asarray(t.means, np.float64),
                                     np.asarray(s.means, np.float64),
                                     registration_type="ICP", downsampling_resolution=1e-4,
                                     max_correspondence_distance=1e3, max_iterations=100,
                                     num_threads=1).T_target_source
                    for t, s in zip(targets, sources)]

        out, first, warm, cpu = _timed(gicp, args.repeats)
        record("small_gicp ICP loop (peer)", out, first, warm, cpu)
    return {"rows": rows, "loop_T": [np.asarray(T).tolist() for T in ref.get("loop", [])]}


def run_child(n_dev: int, args, with_loop: bool, loop_T=None) -> dict:
    import tempfile

    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_dev}",
               JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                         env.get("PYTHONPATH", "")])
    cmd = [sys.executable, __file__, "--child", "--pairs", str(args.pairs), "--n", str(args.n),
           "--repeats", str(args.repeats), "--residuals", args.residuals]
    if with_loop:
        cmd.append("--with-loop")
    with tempfile.TemporaryDirectory() as tmp:
        if loop_T:
            path = Path(tmp) / "loop_T.json"
            path.write_text(json.dumps(loop_T))
            cmd += ["--loop-T", str(path)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"child ({n_dev} devices) failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _table(rows) -> str:
    lines = ["| method | host devices | warm s | pairs/s | x loop | CPU s | pairs/CPU-s | x loop "
             "(CPU) | compile s | rot err median / max deg | max abs dT vs loop |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        dT = r.get("max_abs_dT_vs_loop")
        lines.append(
            f"| {r['method']} | {r['n_devices']} | {r['warm_s']:.2f} | {r['pairs_per_s']:.2f} | "
            f"{r['x_vs_loop']:.2f} | {r['warm_cpu_s']:.2f} | {r['pairs_per_cpu_s']:.2f} | "
            f"{r['x_vs_loop_cpu']:.2f} | {r['compile_s']:.1f} | {r['rot_err_median_deg']:.3f} / "
            f"{r['rot_err_max_deg']:.3f} | {'-' if dT is None else f'{dT:.1e}'} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 pairs of 1000 Gaussians")
    ap.add_argument("--pairs", type=int, default=None)
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--residuals", choices=("icp", "default"), default="icp")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--with-loop", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--loop-T", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.pairs = args.pairs or (8 if args.quick else 64)
    args.n = args.n or (1000 if args.quick else 5000)
    if args.child:
        args.loop_T = json.loads(Path(args.loop_T).read_text()) if args.loop_T else None
        print(json.dumps(child(args)))
        return
    load0 = os.getloadavg()
    one = run_child(1, args, with_loop=True)
    two = run_child(2, args, with_loop=False, loop_T=one["loop_T"])
    rows = one["rows"] + two["rows"]
    loop = next(r for r in rows if r["method"] == "loop over register")
    for r in rows:
        r["x_vs_loop"] = r["pairs_per_s"] / loop["pairs_per_s"]
        r["x_vs_loop_cpu"] = r["pairs_per_cpu_s"] / loop["pairs_per_cpu_s"]
    print(f"\n{args.pairs} pairs x {args.n} Gaussians, residuals={args.residuals}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average before {load0[0]:.1f}, after {os.getloadavg()[0]:.1f}\n")
    print(_table(rows))
    pp = loop["per_pair"]
    print(f"\nloop, per pair: register {pp['register_s'] * 1e3:.1f} ms = compiled solve "
          f"{pp['compiled_solve_s'] * 1e3:.1f} + objective preparation "
          f"{pp['prepare_objective_s'] * 1e3:.1f} + Python shell {pp['python_shell_s'] * 1e3:.1f}")
    out = RESULTS.with_name("batch_bench_quick.json") if args.quick else RESULTS
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"pairs": args.pairs, "n": args.n, "residuals": args.residuals,
            "repeats": args.repeats, "cpu_count": os.cpu_count(), "quick": args.quick,
            "load_avg_before": load0, "load_avg_after": os.getloadavg(),
            "platform": platform.platform()}
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
