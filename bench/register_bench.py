"""Registration benchmark: ``splatreg.register`` next to Open3D ICP and small_gicp GICP.

Three parts, every peer in the same run, from the same starts:

1. **Speed targets** (``--n`` Gaussians, 20k; ``--quick`` 5k): the asymmetric object pair of
   ``bench/solve_bench.py`` (independent surface samplings, 0.1 % noise, 10 deg about a random
   axis plus ~2 % of the diagonal of translation), SE(3). ``register`` with
   ``[ICP(point_to_plane=True)]`` and with the default residuals; Open3D
   point-to-plane ICP with its normal estimation inside the timing (k = 30, the reference
   row, and k = 16, the neighbourhood of splatreg's full-quality normals) and, separately,
   with the (k = 30) normals precomputed; Open3D point-to-point ICP; small_gicp GICP. ``register``
   reports its first call in the process (compile + run) and the median of ``--repeats`` warm
   calls, split into ``prepare_s`` (index, normals, sampling: paid on every call) and
   ``solve_s`` (the compiled loop); peers the median of ``--repeats`` calls. The calls run in
   interleaved rounds (each method once per round) and ``vs_o3d_p2plane`` is the median over
   rounds of the time relative to Open3D point-to-plane with its normals inside.
2. **Known-transform grid** at each size of ``--sizes`` (5k, 20k, 50k; ``--quick`` 5k):
   rotations 5 / 30 / 90 / 120 deg about a seeded random axis, SE(3) cells (scale 1) and Sim(3)
   cells (scales 0.8 / 1.0 / 1.3), 0.2 % noise, independent resampling, ``--seeds`` seeds.
   Methods: ``register(init="global")`` and ``register(init=None)`` (the cell's transform, the
   default residuals; ``init=None`` re-centres both clouds, i.e. starts where the peers do),
   Open3D point-to-point / point-to-plane ICP and small_gicp GICP from the centroid-aligned
   identity (no correspondence-distance cap, 100 iterations). Success: rotation < 1 deg,
   translation < 0.5 % of the bbox diagonal, scale < 1 % (the issue's accuracy gate). Per
   (size, transform, method): the first call (``first_s``, compile included for ``register``)
   and the median warm time over the cells.
3. **Real scans with partial overlap** (the Stanford bunny, every 4th vertex, ground truth from
   ``bun.conf``): the eight pairs of ``BUNNY_PAIRS`` (overlaps 46-92 %), each from
   ``--real-seeds`` starts 5-15 deg / 5-10 mm off (the test gate's). ``register`` with the
   defaults (no distance passed) and with point-to-plane ICP capped at 1 cm; Open3D
   point-to-plane with the 1 cm cap and without one; small_gicp GICP with the cap. Success:
   < 1 deg and < 2 mm; "wrong, unflagged" counts failures reported as converged (the peers
   report nothing, so every peer failure counts). splatreg's time is its second call.

Peers use every core (Open3D's OpenMP default, small_gicp ``num_threads = cpu_count``); splatreg
runs on XLA's CPU thread pool. The machine's load is printed: on a shared machine compare
methods within one run, not across runs.

Run: ``python bench/register_bench.py`` (or ``--quick``). Writes
``bench/results/register_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

ROTATIONS = (5.0, 30.0, 90.0, 120.0)
SIM3_SCALES = (0.8, 1.0, 1.3)
SPEED_TRANSLATION = (0.03, -0.02, 0.015)  # as bench/solve_bench.py
# every bun.conf pair within a nominal 45 deg turn, and the ear / chin views overlapping them
BUNNY_PAIRS = tuple((a + ".ply", b + ".ply") for a, b in (
    ("bun000", "bun045"), ("bun045", "bun090"), ("bun270", "bun315"), ("bun315", "bun000"),
    ("bun180", "ear_back"), ("bun090", "ear_back"), ("bun315", "chin"), ("bun000", "chin")))
PEERS = ("open3d ICP p2p", "open3d ICP p2plane", "small_gicp GICP")


# --------------------------------------------------------------------------- runners


def _register(target, source, **kw):
    from splatreg import register

    t0 = time.perf_counter()
    res = register(target, source, **kw)
    return res, time.perf_counter() - t0


def _peer(name, tgt, src, T0, max_dist):
    if name == "open3d ICP p2p":
        return C.o3d_icp(tgt, src, T0, plane=False, max_dist=max_dist)
    if name == "open3d ICP p2plane":
        return C.o3d_icp(tgt, src, T0, plane=True, max_dist=max_dist)
    return C.small_gicp_align(tgt, src, T0, kind="GICP", max_dist=max_dist)


# --------------------------------------------------------------------------- 1. speed


def speed(n: int, repeats: int) -> list[dict]:
    from splatreg.residuals import ICP
    from splatreg.synthetic import make_pair

    target, source, T_gt = make_pair("asymmetric", n, rotation_deg=10.0,
                                     translation=SPEED_TRANSLATION, noise=0.001, seed=0)
    tgt, src = np.asarray(target.means), np.asarray(source.means)
    T0 = C.centroid_start(tgt, src)
    big = 1e3 * C.bbox_diag(tgt)
    prepared = C.o3d_cloud(tgt, normals=True)

    def ours(kw):
        def run():
            res, t = _register(target, source, **kw)
            return res.T, t, res
        return run

    def peer(fn):
        def run():
            T, t = fn()
            return T, t, None
        return run

    cases = [("splatreg register ICP p2plane", ours(dict(residuals=[ICP(point_to_plane=True)]))),
             ("splatreg register default (truncated ICP p2plane)", ours({})),
             ("open3d ICP p2plane (normals inside)", peer(lambda: C.o3d_icp(
                 tgt, src, T0, plane=True, max_dist=big))),
             ("open3d ICP p2plane (normals inside, k = 16)", peer(lambda: C.o3d_icp(
                 tgt, src, T0, plane=True, max_dist=big, normal_knn=16))),
             ("open3d ICP p2plane (normals precomputed)", peer(lambda: C.o3d_icp(
                 tgt, src, T0, plane=True, max_dist=big, target_cloud=prepared))),
             ("open3d ICP p2p", peer(lambda: C.o3d_icp(tgt, src, T0, plane=False, max_dist=big))),
             ("small_gicp GICP", peer(lambda: C.small_gicp_align(tgt, src, T0, max_dist=big)))]
    first = {name: fn()[1] for name, fn in cases}  # register: compile + run
    # interleaved rounds (every method once per round), so a load change on this shared machine
    # hits every method alike; ratios are medians of per-round ratios
    runs = {name: [] for name, _ in cases}
    for _ in range(repeats):
        for name, fn in cases:
            runs[name].append(fn())
    rows = []
    ref = runs["open3d ICP p2plane (normals inside)"]
    for name, _ in cases:
        rs = runs[name]
        row = {"method": name, "time_s": statistics.median(t for _, t, _ in rs),
               "vs_o3d_p2plane": statistics.median(t / r[1] for (_, t, _), r in zip(rs, ref))}
        res = rs[-1][2]
        if res is not None:
            tm = lambda k: statistics.median(r.info["timings"][k] for _, _, r in rs)  # noqa: E731
            row.update(first_s=first[name], compile_s=first[name] - row["time_s"],
                       prepare_s=tm("prepare_s"), solve_s=tm("solve_s"),
                       iters=f"{res.info.get('coarse_iters', 0)}+{res.info['n_iters']}")
        rows.append(dict(row, **C.errors(rs[-1][0], T_gt)))
    return rows


# --------------------------------------------------------------------------- 2. grid


def _cells(seeds: int):
    for seed in range(seeds):
        for rot in ROTATIONS:
            yield "se3", rot, 1.0, seed
            for s in SIM3_SCALES:
                yield "sim3", rot, s, seed


def _methods():
    return {"splatreg register init=global": dict(init="global"),
            "splatreg register init=None": dict(init=None)}


def grid(sizes, seeds: int) -> list[dict]:
    from splatreg.synthetic import make_pair

    rows, seen = [], set()
    for n in sizes:
        for transform, rot, scale, seed in _cells(seeds):
            target, source, T_gt = make_pair("asymmetric", n, rotation_deg=rot, scale=scale,
                                             transform="sim3", noise=0.002, seed=seed)
            tgt, src = np.asarray(target.means), np.asarray(source.means)
            diag = C.bbox_diag(tgt)
            base = dict(n=n, transform=transform, rotation_deg=rot, scale=scale, seed=seed)
            for name, kw in _methods().items():
                res, t = _register(target, source, transform=transform, **kw)
                first = None
                if (n, transform, name) not in seen:  # first call: compile + run; re-run warm
                    seen.add((n, transform, name))
                    first, (res, t) = t, _register(target, source, transform=transform, **kw)
                err = C.errors(res.T, T_gt)
                rows.append({**base, "method": name, "time_s": t, "first_s": first, **err,
                             "success": C.success(err, diag)})
            T0 = C.centroid_start(tgt, src)
            for name in PEERS:
                T, t = _peer(name, tgt, src, T0, 1e3 * diag)
                err = C.errors(T, T_gt)
                rows.append({**base, "method": name, "time_s": t, "first_s": None, **err,
                             "success": C.success(err, diag)})
            marks = [f"{r['method'].replace('splatreg register ', '')}="
                     f"{'ok' if r['success'] else 'FAIL'}" for r in rows[-(len(PEERS) + 2):]]
            print(f"  n={n} {transform} rot={rot:g} scale={scale:g} seed={seed}: "
                  + ", ".join(marks), flush=True)
    return rows


def grid_summary(rows) -> list[dict]:
    out = []
    order = list(_methods()) + list(PEERS)
    keys = sorted({(r["n"], r["transform"], r["method"]) for r in rows},
                  key=lambda k: (k[0], k[1], order.index(k[2])))
    for n, transform, method in keys:
        sel = [r for r in rows if (r["n"], r["transform"], r["method"]) == (n, transform, method)]
        line = {"n": n, "transform": transform, "method": method}
        for rot in ROTATIONS:
            cell = [r for r in sel if r["rotation_deg"] == rot]
            line[f"{rot:g}°"] = f"{sum(r['success'] for r in cell)}/{len(cell)}"
        ok = [r for r in sel if r["success"]]
        med = lambda k, rs: statistics.median(r[k] for r in rs) if rs else "-"  # noqa: E731
        line["rot err ° (ok)"] = med("rot_err_deg", ok)
        line["trans err (ok)"] = med("trans_err", ok)
        line["scale err (ok)"] = med("scale_err", ok)
        line["warm s"] = med("time_s", sel)
        firsts = [r for r in sel if r["first_s"] is not None]
        line["first s"] = firsts[0]["first_s"] if firsts else "-"
        line["compile s"] = firsts[0]["first_s"] - firsts[0]["time_s"] if firsts else "-"
        out.append(line)
    return out


# --------------------------------------------------------------------------- 3. real scans


def _real_methods():
    from splatreg.residuals import ICP

    return {"splatreg register default": {},
            "splatreg register ICP p2plane, 1 cm cap": dict(
                residuals=[ICP(point_to_plane=True, max_correspondence_distance=0.01)])}


_REAL_PEERS = {"open3d ICP p2plane, 1 cm cap": ("open3d ICP p2plane", 0.01),
               "open3d ICP p2plane, no cap": ("open3d ICP p2plane", 1e3),
               "small_gicp GICP, 1 cm cap": ("small_gicp GICP", 0.01)}


def real_scans(pairs, seeds: int) -> list[dict]:
    """Every pair of ``pairs`` from ``seeds`` starts: error, success (< 1 deg, < 2 mm), whether
    a splatreg result said converged, and the warm time (splatreg: the second call)."""
    from splatreg.synthetic import perturb_pose

    rows = []
    for k, (a, b) in enumerate(pairs):
        if not (C.BUNNY / a).exists():
            print(f"  skipping the real scans ({C.BUNNY / a} missing)")
            return rows
        target, source, T_gt = C.bunny_pair(a, b)
        tgt, src = np.asarray(target.means), np.asarray(source.means)
        for seed in range(seeds):
            T0 = perturb_pose(T_gt, seed=10 * k + seed)  # as the test gate's starts
            base = {"pair": f"{a[:-4]}/{b[:-4]}", "seed": seed,
                    "start_deg": C.errors(T0, T_gt)["rot_err_deg"]}
            for name, kw in _real_methods().items():
                _, first = _register(target, source, init=T0, **kw)
                res, t = _register(target, source, init=T0, **kw)
                err = C.errors(res.T, T_gt)
                rows.append({**base, "method": name, "time_s": t, "first_s": first, **err,
                             "converged": res.converged,
                             "overlap": res.info.get("overlap_estimate"),
                             "success": C.success(err, 0, trans_abs=2e-3)})
            for name, (peer, cap) in _REAL_PEERS.items():
                T, t = _peer(peer, tgt, src, T0, cap)
                err = C.errors(T, T_gt)
                rows.append({**base, "method": name, "time_s": t, **err, "converged": True,
                             "success": C.success(err, 0, trans_abs=2e-3)})
        print(f"  {a[:-4]}/{b[:-4]}: " + ", ".join(
            f"{r['method']}={'ok' if r['success'] else 'FAIL'}" for r in rows[-5:]), flush=True)
    return rows


def real_summary(rows) -> list[dict]:
    out = []
    for method in dict.fromkeys(r["method"] for r in rows):
        sel = [r for r in rows if r["method"] == method]
        out.append({
            "method": method, "within 1°/2 mm": f"{sum(r['success'] for r in sel)}/{len(sel)}",
            "wrong, unflagged": sum(not r["success"] and r["converged"] for r in sel),
            "flagged": sum(not r["converged"] for r in sel),
            "median rot err °": statistics.median(r["rot_err_deg"] for r in sel),
            "median trans err mm": 1e3 * statistics.median(r["trans_err"] for r in sel),
            "worst rot err °": max(r["rot_err_deg"] for r in sel),
            "median warm s": statistics.median(r["time_s"] for r in sel)})
    return out


# --------------------------------------------------------------------------- main


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="5k speed pair, 5k grid, 1 seed, 2 real-scan pairs, 2 repeats")
    ap.add_argument("--n", type=int, default=None, help="speed-target size (20000)")
    ap.add_argument("--sizes", type=int, nargs="*", default=None)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--skip", nargs="*", default=(), choices=("speed", "grid", "real"))
    ap.add_argument("--real-seeds", type=int, default=3, help="starts per real-scan pair")
    ap.add_argument("--out", default=None, help="JSON path (bench/results/register_bench.json)")
    ap.add_argument("--update", action="store_true",
                    help="keep the parts of an existing JSON at the output path that are skipped")
    a = ap.parse_args(argv)
    n = a.n or (5000 if a.quick else 20000)
    sizes = a.sizes or ([5000] if a.quick else [5000, 20000, 50000])
    repeats = a.repeats or (2 if a.quick else 3)
    path = Path(a.out) if a.out else (
        Path(__file__).resolve().parent / "results" / "register_bench.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    out = json.loads(path.read_text()) if a.update and path.exists() else {}
    out.update({"args": vars(a) | {"n": n, "sizes": sizes, "repeats": repeats}, **C.machine()})
    print(f"{out['machine']}, {out['cpus']} cpus, load {out['load']:.1f}")

    def save(part):  # after every part, so a long run leaves what it measured
        out[f"{part}_run"] = {"load_end": C.machine()["load"], "time": time.ctime(),
                              "args": out["args"]}
        path.write_text(json.dumps(out, indent=1, default=float))

    if "speed" not in a.skip:
        out["speed"] = speed(n, repeats)
        save("speed")
        print(f"\n## Speed targets: n = {n}, 10 deg start, SE(3), median of {repeats} "
              "interleaved rounds\n")
        print(C.markdown(out["speed"], ["method", "first_s", "compile_s", "time_s",
                                        "vs_o3d_p2plane", "prepare_s", "solve_s", "iters",
                                        "rot_err_deg", "trans_err"]))
    if "grid" not in a.skip:
        print("\nknown-transform grid:")
        kept = [r for r in out.get("grid", []) if r["n"] not in sizes]  # --update: other sizes
        out["grid"] = kept + grid(sizes, a.seeds)
        out["grid_summary"] = grid_summary(out["grid"])
        save("grid")
    if out.get("grid"):  # rows kept by --update are summarised again
        out["grid_summary"] = grid_summary(out["grid"])
        print(f"\n## Known-transform grid: successes per rotation, {a.seeds} seed(s) "
              "(Sim(3): 3 scales per rotation)\n")
        print(C.markdown(out["grid_summary"], list(out["grid_summary"][0])))
    if "real" not in a.skip:
        print("\nreal scans:")
        out["real"] = real_scans(BUNNY_PAIRS[:2] if a.quick else BUNNY_PAIRS, a.real_seeds)
        out["real_summary"] = real_summary(out["real"])
        print(f"\n## Real scans (Stanford bunny, {len(BUNNY_PAIRS)} partial-overlap pairs x "
              f"{a.real_seeds} starts 5-15 deg / 5-10 mm off)\n")
        print(C.markdown(out["real_summary"], list(out["real_summary"][0])))
        save("real")
    path.write_text(json.dumps(out, indent=1, default=float))
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
