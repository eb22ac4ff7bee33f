"""PLY I/O benchmark: splatreg.io.load_ply / save_ply next to plyfile's own raw read / write.

A synthetic SH-degree-3 splat (62 float32 properties, the INRIA layout) is written with plyfile
into a temporary folder. Each case then runs ``--repeats`` times, each time in a fresh
subprocess, and the table shows the median wall time and the median peak-memory increase:

* ``plyfile read``: ``PlyData.read`` + materialising every vertex column (``np.array(v[name])``).
* ``load_ply``: ``splatreg.io.load_ply`` until the arrays are ready (``block_until_ready``).
* ``plyfile write (columns)``: from those materialised columns, fill the structured array and
  ``PlyData.write`` it (the mirror image of the read case).
* ``plyfile write (struct)``: ``PlyData.write`` of the structured array as read (no assembly).
* ``save_ply``: ``splatreg.io.save_ply`` of the loaded splat (validation, exact-round-trip row
  checks, atomic rename included).

Peak memory is the rise of the process's peak RSS (``VmHWM``, reset through
``/proc/self/clear_refs`` after setup) over its RSS just before the timed call. Setup (imports,
JAX start-up, the input for the write cases, an ``os.sync()`` so earlier cases' writeback does not
land in this one) is not timed. Outputs overwrite a file that already
exists, so every write case pays the same truncate / replace cost.

Run: ``python bench/io_bench.py`` (1M Gaussians) or ``--quick`` (100k); ``--n`` sets the size,
``--dir /dev/shm`` puts the files on tmpfs (takes disk writeback out of the write timings).
Writes ``bench/results/io_bench.json`` (``--json`` picks another path).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CASES = ["plyfile_read", "load_ply", "plyfile_write_columns", "plyfile_write_struct", "save_ply"]
LABELS = {
    "plyfile_read": "plyfile read (+columns)",
    "load_ply": "splatreg load_ply",
    "plyfile_write_columns": "plyfile write (columns)",
    "plyfile_write_struct": "plyfile write (struct)",
    "save_ply": "splatreg save_ply",
}
PEER = {"load_ply": "plyfile_read", "save_ply": "plyfile_write_columns"}


def property_names(k: int = 16) -> list[str]:
    rest = [f"f_rest_{i}" for i in range(3 * (k - 1))]
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + rest
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def make_splat_file(path: Path, n: int, seed: int = 0) -> None:
    from plyfile import PlyData, PlyElement

    names = property_names()
    arr = np.empty(n, dtype=[(name, "<f4") for name in names])
    flat = arr.view("<f4").reshape(n, len(names))
    rng = np.random.default_rng(seed)
    for start in range(0, n, 1 << 18):
        rows = slice(start, min(n, start + (1 << 18)))
        flat[rows] = rng.normal(size=(rows.stop - rows.start, len(names))).astype("<f4")
    flat[:, 3:6] = 0.0  # INRIA writes zero normals
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))


# --------------------------------------------------------------------------- worker side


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


def worker(case: str, src: str, dst: str) -> dict:
    import gc

    import jax
    from plyfile import PlyData, PlyElement

    from splatreg.io import load_ply, save_ply

    jax.block_until_ready(jax.numpy.ones(8) + 1)  # JAX start-up is not part of any case
    prep = None
    if case == "plyfile_write_columns":
        v = PlyData.read(src)["vertex"]
        prep = {name: np.array(v[name]) for name in v.data.dtype.names}
        del v
    elif case == "plyfile_write_struct":
        prep = PlyData.read(src)
    elif case == "save_ply":
        prep = load_ply(src)
        jax.block_until_ready(prep.colors)
    gc.collect()
    os.sync()  # flush earlier cases' dirty pages so their writeback does not land in this timing
    base = _rss_kib()
    exact_peak = _reset_hwm()
    t0 = time.perf_counter()
    if case == "plyfile_read":
        v = PlyData.read(src)["vertex"]
        cols = {name: np.array(v[name]) for name in v.data.dtype.names}
    elif case == "load_ply":
        g = load_ply(src)
        jax.block_until_ready([g.means, g.quats, g.scales, g.opacities, g.colors])
    elif case == "plyfile_write_columns":
        arr = np.empty(len(prep["x"]), dtype=[(name, c.dtype) for name, c in prep.items()])
        for name, c in prep.items():
            arr[name] = c
        PlyData([PlyElement.describe(arr, "vertex")]).write(dst)
    elif case == "plyfile_write_struct":
        prep.write(dst)
    elif case == "save_ply":
        save_ply(prep, dst)
    else:
        raise ValueError(f"unknown case {case!r}")
    elapsed = time.perf_counter() - t0
    peak = _hwm_kib()
    return {"case": case, "time_s": elapsed, "peak_rss_delta_mib": max(0, peak - base) / 1024,
            "peak_exact": exact_peak}


# --------------------------------------------------------------------------- driver


def run_case(case: str, src: Path, dst: Path) -> dict:
    cmd = [sys.executable, __file__, "--worker", case, "--src", str(src), "--dst", str(dst)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="number of Gaussians")
    ap.add_argument("--quick", action="store_true", help="100k Gaussians")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dir", default=None,
                    help="folder for the files (default: the system temp dir; /dev/shm = tmpfs)")
    ap.add_argument("--json", default=None, help="output JSON path")
    ap.add_argument("--worker", choices=CASES, help=argparse.SUPPRESS)
    ap.add_argument("--src", help=argparse.SUPPRESS)
    ap.add_argument("--dst", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.src, args.dst)))
        return
    n = 100_000 if args.quick else args.n
    with tempfile.TemporaryDirectory(prefix="splatreg_io_bench_", dir=args.dir) as tmp:
        src, dst = Path(tmp) / "splat_sh3.ply", Path(tmp) / "out.ply"
        make_splat_file(src, n)
        dst.write_bytes(b"")
        size_mib = src.stat().st_size / 2**20
        runs = {case: [] for case in CASES}
        for _ in range(args.repeats):  # interleaved, so machine noise hits every case alike
            for case in CASES:
                runs[case].append(run_case(case, src, dst))
        check = _roundtrip_check(src, dst)
    rows = _summarise(runs)
    where = args.dir or tempfile.gettempdir()
    _print_table(rows, n, size_mib, args.repeats, check, where)
    out = Path(__file__).resolve().parent / "results" / "io_bench.json"
    out = Path(args.json) if args.json else out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "n": n, "file_mib": size_mib, "dir": where, "repeats": args.repeats,
        "rows": rows, "runs": runs,
        "save_reproduces_file": check, "machine": platform.platform(),
        "cpus": os.cpu_count(), "python": sys.version.split()[0],
        "memory": "peak RSS rise (VmHWM reset via /proc/self/clear_refs) per fresh subprocess",
    }, indent=2))
    print(f"\nwrote {out}")


def _roundtrip_check(src: Path, dst: Path) -> bool:
    """The last save_ply run wrote ``dst`` from ``load_ply(src)``: byte-identical file?"""
    return src.read_bytes() == dst.read_bytes()


def _summarise(runs: dict) -> list[dict]:
    med = {c: statistics.median(r["time_s"] for r in runs[c]) for c in runs}
    rows = []
    for case in CASES:
        peer = PEER.get(case)
        rows.append({
            "case": case, "label": LABELS[case], "time_s": med[case],
            "peak_rss_delta_mib": statistics.median(r["peak_rss_delta_mib"] for r in runs[case]),
            "vs_peer": None if peer is None else med[case] / med[peer], "peer": peer,
            "vs_struct_write": (med[case] / med["plyfile_write_struct"]
                                if case == "save_ply" else None),
        })
    return rows


def _print_table(rows: list[dict], n: int, size_mib: float, repeats: int, check: bool,
                 where: str) -> None:
    print(f"\nPLY I/O, {n:,} Gaussians, SH degree 3, {size_mib:.0f} MiB file in {where} "
          f"(median of {repeats} fresh processes)\n")
    print("| case | time (s) | peak RSS rise (MiB) | ratio |")
    print("|---|---:|---:|---|")
    for r in rows:
        ratio = "" if r["vs_peer"] is None else f"{r['vs_peer']:.2f}x {LABELS[r['peer']]}"
        if r["vs_struct_write"] is not None:
            ratio += f"; {r['vs_struct_write']:.2f}x plyfile write (struct)"
        print(f"| {r['label']} | {r['time_s']:.3f} | {r['peak_rss_delta_mib']:.0f} | {ratio} |")
    print(f"\nsave_ply(load_ply(file)) reproduces the file byte for byte: {check}")


if __name__ == "__main__":
    main()
