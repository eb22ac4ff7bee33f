"""Renderer benchmark: forward and forward+backward time and peak memory of splatreg.render.

Grid: image 64^2 / 128^2 / 256^2 x splat 5k / 20k / 100k Gaussians (``splatreg.synthetic.
asymmetric_object``, a camera looking at its centre from 2.5 bounding radii, 50 deg field of
view), float32, default renderer settings (tile 8, chunk 128) with the overlap capacity sized
once by ``count_overlaps`` (as a jitted caller would). Each grid cell runs in a fresh
subprocess so compile caches and peak RSS do not leak between cells.

* ``compile_*``: trace + lower + XLA compile of the jitted call (seconds), separate from
* ``fwd`` / ``fwd_bwd``: warm wall time and process CPU time (median of ``--reps``,
  ``block_until_ready``; CPU time is the steadier figure on a shared machine); the
  backward is ``jax.grad`` of a photometric L2 loss with respect to the 6-dof pose tangent AND
  every splat array (means, quats, scales, opacities, colours).
* ``xla_*_mb``: XLA's buffer assignment for the compiled program (``memory_analysis()``: temp +
  output bytes), i.e. the peak of the program's own buffers; ``rss_mb``: ``ru_maxrss`` growth of
  the subprocess over the whole cell (includes the compiler's memory), both in MiB.
* ``overlaps (dropped)``: (Gaussian, tile) overlaps, and those beyond the capacity (0 means the
  render is exact up to ``t_min``); ``max per tile``: the longest tile list.

No peer is timed: no CPU Gaussian rasteriser is installed (gsplat needs CUDA).

Usage: ``python bench/render_bench.py [--quick] [--reps 3]``; writes
``bench/results/render_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "render_bench.json"
FULL = [(n, r) for n in (5_000, 20_000, 100_000) for r in (64, 128, 256)]
QUICK = [(5_000, 64), (5_000, 128)]


def _camera(g, res):
    import numpy as np

    m = np.asarray(g.means, np.float64)
    c = m.mean(0)
    radius = float(np.linalg.norm(m - c, axis=1).max())
    eye = c + 2.5 * radius * np.array([0.8, -0.5, 0.33]) / np.linalg.norm([0.8, -0.5, 0.33])
    f = c - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, np.cross(f, r), f, eye
    foc = res / (2 * np.tan(np.deg2rad(25.0)))
    K = np.array([[foc, 0, res / 2], [0, foc, res / 2], [0, 0, 1]])
    return T.astype(np.float32), K.astype(np.float32)


def _cpu_s():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _timed(fn, args, reps):
    """Compile once (timed), then warm runs: median wall and median process CPU seconds."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).trace(*args).lower().compile()
    compile_s = time.perf_counter() - t0
    out = compiled(*args)
    jax.block_until_ready(out)
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), _cpu_s()
        jax.block_until_ready(compiled(*args))
        wall.append(time.perf_counter() - t0)
        cpu.append(_cpu_s() - c0)
    mem = compiled.memory_analysis()
    mb = (mem.temp_size_in_bytes + mem.output_size_in_bytes) / 2**20 if mem else float("nan")
    return compile_s, statistics.median(wall), statistics.median(cpu), mb, out


def run_cell(n, res, reps):
    """One grid cell, in this process; returns a result row."""
    import jax
    import jax.numpy as jnp

    from splatreg.core.lie import retract
    from splatreg.render import capacity_bucket, count_overlaps, render
    from splatreg.synthetic import asymmetric_object

    g = asymmetric_object(n, seed=0)
    T, K = _camera(g, res)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    arrays = (g.means, g.quats, g.scales, g.opacities, g.colors)
    # what a jitted caller does: size the static overlap capacity once, eagerly
    cap = capacity_bucket(count_overlaps(*arrays[:4], T, K, res, res))

    def fwd(means, quats, scales, opac, colors, T_):
        return render(means, quats, scales, opac, colors, T_, K, res, res, capacity=cap,
                      return_info=True)

    c_f, t_f, cpu_f, mb_f, out = _timed(fwd, arrays + (jnp.asarray(T),), reps)
    target = jax.lax.stop_gradient(out["rgb"][::-1])

    def loss(delta, means, quats, scales, opac, colors):
        o = render(means, quats, scales, opac, colors, retract(jnp.asarray(T), delta), K, res, res,
                   capacity=cap)
        return jnp.mean((o["rgb"] - target) ** 2)

    grad = jax.grad(loss, argnums=(0, 1, 2, 3, 4, 5))
    c_b, t_b, cpu_b, mb_b, _ = _timed(grad, (jnp.zeros(6, jnp.float32),) + arrays, reps)
    rss = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
    info = out["info"]
    return {
        "n": n, "res": res, "compile_fwd_s": c_f, "fwd_s": t_f, "fwd_cpu_s": cpu_f,
        "compile_fwd_bwd_s": c_b, "fwd_bwd_s": t_b, "fwd_bwd_cpu_s": cpu_b,
        "xla_fwd_mb": mb_f, "xla_fwd_bwd_mb": mb_b, "rss_mb": rss,
        "n_overlaps": int(info["n_overlaps"]), "n_dropped": int(info["n_dropped"]),
        "max_tile_count": int(info["tile_counts"].max()),
        "coverage": float((out["alpha"] > 0.5).mean()),
    }


def _table(rows):
    head = ("| N | image | fwd ms (cpu ms) | fwd+bwd ms (cpu ms) | compile fwd / fwd+bwd s | "
            "XLA peak fwd / fwd+bwd MiB | RSS growth MiB | overlaps (dropped) | max per tile |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        lines.append(
            f"| {r['n']:,} | {r['res']}² | {1e3 * r['fwd_s']:.0f} ({1e3 * r['fwd_cpu_s']:.0f}) | "
            f"{1e3 * r['fwd_bwd_s']:.0f} ({1e3 * r['fwd_bwd_cpu_s']:.0f}) | "
            f"{r['compile_fwd_s']:.1f} / {r['compile_fwd_bwd_s']:.1f} | "
            f"{r['xla_fwd_mb']:.0f} / {r['xla_fwd_bwd_mb']:.0f} | {r['rss_mb']:.0f} | "
            f"{r['n_overlaps']:,} ({r['n_dropped']}) | {r['max_tile_count']:,} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5k Gaussians at 64^2 and 128^2 only")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--cell", nargs=2, type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.cell:
        print(json.dumps(run_cell(a.cell[0], a.cell[1], a.reps)))
        return
    rows = []
    for n, res in QUICK if a.quick else FULL:
        cmd = [sys.executable, __file__, "--cell", str(n), str(res), "--reps", str(a.reps)]
        p = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
        if p.returncode != 0:
            raise SystemExit(f"cell N={n} res={res} failed:\n{p.stderr[-3000:]}")
        rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
        print(f"N={n:>7,} {res:>3}^2  fwd {1e3 * rows[-1]['fwd_s']:8.1f} ms   "
              f"fwd+bwd {1e3 * rows[-1]['fwd_bwd_s']:8.1f} ms", flush=True)
    import jax

    print()
    print(_table(rows))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    meta = {"jax": jax.__version__, "cpu_count": os.cpu_count(), "dtype": "float32",
            "load_avg": os.getloadavg(), "quick": a.quick, "reps": a.reps}
    RESULTS.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"\nwrote {RESULTS}")


if __name__ == "__main__":
    main()
