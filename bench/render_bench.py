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

Section ``photometric`` (``--sections``; also in the default run) adds, each case in a fresh
subprocess: the photometric refine on the symmetric bottle (rotated 20 deg about its symmetry
axis; the geometric ``register`` that precedes it is timed as the baseline, since no CPU
photometric peer exists), cold (incl. compile) and warm seconds, the rotation error before and
after, ``ru_maxrss`` growth; and ``localize_camera`` with its documented defaults on the room
scene (both ``grad_mode``s), the real fruit splat, and the asymmetric object from
``init_T_WC="coarse"`` (sweep time and seed error too): cold / warm seconds, median rotation
and relative translation error, ``ru_maxrss`` growth.

Usage: ``python bench/render_bench.py [--quick] [--reps 3] [--sections render,photometric]``;
writes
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
from functools import partial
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


# --------------------------------------------------------------------------- photometric refine
# and camera localization (each case in a fresh subprocess, like the grid cells)

PHOTO_CASES = {  # name: (N, refine_kwargs)
    "photometric_test_size": (2000, dict(width=32, height=32, n_views=4, max_iters=12)),
    "photometric_defaults": (8000, {}),
}
LOC_CASES = {  # name: (scene, N, image width, grad_mode)
    "room_rev": ("room", 20000, 64, "rev"),
    "room_fwd": ("room", 20000, 64, "fwd"),
    "fruit_rev": ("fruit", None, 64, "rev"),
    "coarse_asymmetric": ("coarse", 20000, 64, "rev"),
}
QUICK_PHOTO = ("photometric_test_size",)
QUICK_LOC = {"room_rev": ("room", 4000, 32, "rev"), "coarse_asymmetric": ("coarse", 4000, 32, "rev")}


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_photometric(name):
    """Symmetric bottle rotated 20 deg about its axis: geometric ``register`` (the baseline: no
    CPU photometric peer exists), then ``refine="photometric"`` twice (cold incl. compile,
    warm); errors against the truth and peak-RSS growth of this process."""
    import numpy as np

    import splatreg
    from splatreg.synthetic import make_pair, pose_error

    n, kw = PHOTO_CASES[name]
    target, source, T_gt = make_pair("symmetric", n, rotation_deg=np.array([0.0, 0.0, 20.0]),
                                     translation=np.array([0.1, 0.05, 0.0]), seed=0)
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    geo = splatreg.register(target, source)
    geo_s = time.perf_counter() - t0
    rss_geo = _rss_mb()
    runs = []
    for _ in range(2):
        t0 = time.perf_counter()
        T, info = splatreg.refine_photometric(target, source, geo.T, **{"max_iters": 30, **kw})
        runs.append(time.perf_counter() - t0)
    e_geo, e = pose_error(geo.T, T_gt), pose_error(T, T_gt)
    return {"case": name, "n": n, "settings": {k: info[k] for k in (
        "width", "height", "n_views", "max_iters", "dssim_weight", "jac_mode")},
        "geo_s": geo_s, "geo_rot_deg": e_geo["rot_deg"], "geo_trans": e_geo["trans"],
        "refine_cold_s": runs[0], "refine_warm_s": runs[1],
        "refine_compile_s": runs[0] - runs[1], "rot_deg": e["rot_deg"], "trans": e["trans"],
        "rss_geo_mb": rss_geo - rss0, "rss_refine_mb": _rss_mb() - rss_geo,
        "capacity": info["capacity"]}


def _loc_scene(scene, n, width):
    import jax.numpy as jnp
    import numpy as np

    import splatreg
    from splatreg.render.cameras import look_at, orbit_pose, pinhole_intrinsics
    from splatreg.core.types import Frame
    from splatreg.synthetic import asymmetric_object, room_scene

    if scene == "room":
        g = room_scene(n, seed=0, sh_degree=3)
        T = look_at([0.3, -1.8, 1.5], [0.6, 1.2, 0.7])
    else:
        if scene == "fruit":
            g = splatreg.load_ply(Path(__file__).resolve().parents[2] / "shared" / "data" / "3dgs"
                                  / "supersplat_fruit_drops_minimal" / "fruit_drops_minimal.ply")
        else:
            g = asymmetric_object(n, seed=0, sh_degree=3)
        m = np.asarray(g.means, np.float64)
        c = m.mean(0)
        r = np.percentile(np.linalg.norm(m - c, axis=1), 95)
        up = (0, -1, 0) if scene == "fruit" else (0, 0, 1)
        T = orbit_pose(c, 2.75 * r, np.deg2rad(150.0), np.deg2rad(25.0), up)
    K = pinhole_intrinsics(width, width * 3 // 4, 60.0)
    out = splatreg.render_gaussians(g, jnp.asarray(T, jnp.float32), jnp.asarray(K, jnp.float32),
                                    width, width * 3 // 4)
    return g, T, Frame(rgb=np.asarray(out["rgb"]), K=K)


def run_camera_loc(name, quick=False):
    """``localize_camera`` with its documented defaults (150 Adam steps, lr 0.01) from 3 starts
    perturbed by 5 deg and 5 % of the distance (coarse case: one ``init_T_WC="coarse"`` run and
    the sweep alone); first run incl. compile, then warm runs."""
    import numpy as np

    import splatreg
    from splatreg.synthetic import pose_error
    from splatreg.synthetic.primitives import rotation_matrix

    scene, n, width, mode = (QUICK_LOC if quick else LOC_CASES)[name]
    g, T_true, frame = _loc_scene(scene, n, width)
    rss0 = _rss_mb()
    rng = np.random.default_rng(0)
    d = np.linalg.norm(T_true[:3, 3] - np.asarray(g.means, np.float64).mean(0))
    times, errs, extra = [], [], {}
    if scene == "coarse":
        t0 = time.perf_counter()
        seed = splatreg.coarse_localize_camera(g, frame)
        extra = {"sweep_s": time.perf_counter() - t0,
                 "seed_rot_deg": pose_error(seed, T_true)["rot_deg"]}
        starts = ["coarse", "coarse"]
    else:
        starts = []
        for _ in range(4):
            ax, tv = rng.normal(size=3), rng.normal(size=3)
            P = np.eye(4)
            P[:3, :3] = rotation_matrix(ax / np.linalg.norm(ax), 5.0)
            P[:3, 3] = 0.05 * d * tv / np.linalg.norm(tv)
            starts.append(T_true @ P)
    for T0 in starts:
        t0 = time.perf_counter()
        res = splatreg.localize_camera(g, frame, T0, grad_mode=mode)
        times.append(time.perf_counter() - t0)
        errs.append(pose_error(res.T, T_true))
    warm = times[1:]
    return {"case": name, "n": len(g), "image": f"{width}x{width * 3 // 4}", "grad_mode": mode,
            "cold_s": times[0], "warm_s": statistics.median(warm),
            "compile_s": times[0] - statistics.median(warm),
            "median_rot_deg": statistics.median(e["rot_deg"] for e in errs),
            "median_trans_rel": statistics.median(e["trans"] for e in errs) / d,
            "rss_mb": _rss_mb() - rss0, **extra}


def _photo_table(rows):
    lines = ["| case | N | render | geometric s | geometric rot err | refine cold / warm s | "
             "refine rot err | RSS growth geo / refine MiB |", "|" + "---|" * 8]
    for r in rows:
        st = r["settings"]
        lines.append(
            f"| {r['case']} | {r['n']:,} | {st['n_views']} x {st['width']}² ({st['max_iters']} it,"
            f" D-SSIM {st['dssim_weight']:g})"
            f" | {r['geo_s']:.1f} | {r['geo_rot_deg']:.2f}° | {r['refine_cold_s']:.1f} / "
            f"{r['refine_warm_s']:.1f} | {r['rot_deg']:.3f}° | {r['rss_geo_mb']:.0f} / "
            f"{r['rss_refine_mb']:.0f} |")
    return "\n".join(lines)


def _loc_table(rows):
    lines = ["| case | N | image | grad | cold s | warm s | median rot err | median trans / d | "
             "RSS growth MiB | sweep s (seed err) |", "|" + "---|" * 10]
    for r in rows:
        sweep = (f"{r['sweep_s']:.1f} ({r['seed_rot_deg']:.1f}°)" if "sweep_s" in r else "-")
        lines.append(
            f"| {r['case']} | {r['n']:,} | {r['image']} | {r['grad_mode']} | {r['cold_s']:.1f} | "
            f"{r['warm_s']:.1f} | {r['median_rot_deg']:.4f}° | {r['median_trans_rel']:.2e} | "
            f"{r['rss_mb']:.0f} | {sweep} |")
    return "\n".join(lines)


def _run_case(kind, name, quick):
    cmd = [sys.executable, __file__, "--case", kind, name] + (["--quick"] if quick else [])
    p = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    if p.returncode != 0:
        raise SystemExit(f"case {kind}/{name} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def run_sections(quick):
    """Photometric-refine and camera-localization rows (tables printed, dict returned)."""
    photo = [_run_case("photometric", k, quick) for k in (QUICK_PHOTO if quick else PHOTO_CASES)]
    print("\nphotometric refine (symmetric bottle, 20 deg about its axis):")
    print(_photo_table(photo))
    loc = [_run_case("camera_loc", k, quick) for k in (QUICK_LOC if quick else LOC_CASES)]
    print("\ncamera localization (5 deg / 5 % starts; coarse: init_T_WC='coarse'):")
    print(_loc_table(loc))
    return {"photometric": photo, "camera_loc": loc}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5k Gaussians at 64^2 and 128^2 only")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--cell", nargs=2, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--case", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--sections", default="render,photometric",
                    help="comma list of: render (the renderer grid), photometric (photometric "
                         "refine + camera localization rows); results of sections not run are "
                         "kept from the existing JSON")
    a = ap.parse_args(argv)
    if a.cell:
        print(json.dumps(run_cell(a.cell[0], a.cell[1], a.reps)))
        return
    if a.case:
        fn = run_photometric if a.case[0] == "photometric" else partial(run_camera_loc,
                                                                        quick=a.quick)
        print(json.dumps(fn(a.case[1])))
        return
    sections = set(a.sections.split(","))
    old = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    if "render" not in sections:
        extra = run_sections(a.quick) if "photometric" in sections else {}
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps({**old, **extra}, indent=2))
        print(f"\nwrote {RESULTS}")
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
    extra = run_sections(a.quick) if "photometric" in sections else {}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    meta = {"jax": jax.__version__, "cpu_count": os.cpu_count(), "dtype": "float32",
            "load_avg": os.getloadavg(), "quick": a.quick, "reps": a.reps}
    RESULTS.write_text(json.dumps({**old, "meta": meta, "rows": rows, **extra}, indent=2))
    print(f"\nwrote {RESULTS}")


if __name__ == "__main__":
    main()
