"""CLI benchmark: ``splatreg align`` on the demo pair in a fresh process, next to an Open3D script.

The pair is ``splatreg demo --out DIR --no-register`` (20k Gaussians per cloud, the
asymmetric object turned 30 deg, ground truth in ``ground_truth.json``). Every case is a fresh
process, and the cases run in interleaved rounds (each once per round) so load changes on a
shared machine hit all alike:

* ``splatreg align, empty cache``: ``python -m splatreg align`` with ``SPLATREG_CACHE_DIR`` set
  to a new empty folder (compiles every program and writes the cache);
* ``splatreg align, warm cache``: the same command on a folder ``splatreg warmup`` filled once
  before the rounds (its time is reported apart);
* ``Open3D script``: ``python bench/cli_bench.py --o3d-align T S OUT``: read both PLYs
  (``read_point_cloud``), voxel-downsample, normals, FPFH, RANSAC on feature matches,
  point-to-plane ICP on the full clouds, write the transformed source points (Open3D writes
  positions only; ``align`` writes every 3DGS attribute).

Each process runs in an empty temporary working folder, checked to be still empty afterwards.
Wall times are medians over ``--repeats`` rounds; ``x Open3D`` is the median of the per-round
ratios. Accuracy: rotation / translation error of each result against the ground truth.

Then one instrumented fresh process per cache state (``--profile-align``: ``splatreg.cli.main``
with ``jax.monitoring`` listeners) splits the run into import, tracing, lowering to StableHLO
and XLA compile-or-load seconds per program, and counts the programs the persistent cache
served. In the warm state every program that compiles longer than the cache's threshold must
come from the cache (``warm_cache_check``).

Run: ``python bench/cli_bench.py [--repeats 3]``. Writes ``bench/results/cli_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _common as C  # noqa: E402

OUT = HERE / "results" / "cli_bench.json"
CASES = ("Open3D script", "splatreg align, empty cache", "splatreg align, warm cache")
#: JAX / splatreg cache settings a caller may have exported; the bench sets its own
_CACHE_ENV = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
              "JAX_COMPILATION_CACHE_MAX_SIZE", "SPLATREG_CACHE_MIN_COMPILE_SECS",
              "SPLATREG_CACHE_DIR")


# --------------------------------------------------------------------------- the Open3D peer


def o3d_align(target: str, source: str, output: str, voxel_frac: float = 0.02) -> dict:
    """The peer script's job: FPFH + RANSAC on voxel-downsampled clouds, then point-to-plane
    ICP on the full clouds (correspondences within 1.5 voxels), write the moved source."""
    import numpy as np
    import open3d as o3d

    reg, geo = o3d.pipelines.registration, o3d.geometry
    tgt, src = o3d.io.read_point_cloud(target), o3d.io.read_point_cloud(source)
    pts = np.asarray(tgt.points)
    voxel = voxel_frac * float(np.linalg.norm(pts.max(0) - pts.min(0)))

    def describe(cloud):
        down = cloud.voxel_down_sample(voxel)
        down.estimate_normals(geo.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        fpfh = reg.compute_fpfh_feature(down, geo.KDTreeSearchParamHybrid(radius=5 * voxel,
                                                                          max_nn=100))
        return down, fpfh

    (dt, ft), (ds, fs) = describe(tgt), describe(src)
    ransac = reg.registration_ransac_based_on_feature_matching(
        ds, dt, fs, ft, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    tgt.estimate_normals(geo.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    icp = reg.registration_icp(src, tgt, 1.5 * voxel, ransac.transformation,
                               reg.TransformationEstimationPointToPlane())
    o3d.io.write_point_cloud(output, src.transform(icp.transformation))
    return {"T": np.asarray(icp.transformation).tolist()}


# --------------------------------------------------------------------------- instrumented run


class _CacheLog(logging.Handler):
    """Collects JAX's debug lines on persistent-cache hits, writes and skipped writes."""

    LOGGERS = ("jax._src.compiler", "jax._src.compilation_cache")

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.hits, self.writes, self.small = [], [], []

    def emit(self, record):
        msg, args = str(record.msg), record.args or ()
        if msg.startswith("Persistent compilation cache hit"):
            self.hits.append(args[0])
        elif msg.startswith("Writing ") and "persistent compilation cache" in msg:
            self.writes.append(args[0])
        elif msg.startswith("Not writing") and "to compile" in msg:
            self.small.append((args[0], float(args[-1])))

    def __enter__(self):
        for name in self.LOGGERS:
            logging.getLogger(name).setLevel(logging.DEBUG)
            logging.getLogger(name).addHandler(self)
        return self

    def __exit__(self, *exc):
        for name in self.LOGGERS:
            logging.getLogger(name).removeHandler(self)


def profile_align(argv) -> dict:
    """Run ``splatreg`` ``argv`` in this process, recording per program the seconds of tracing,
    lowering and compiling (or loading from the persistent cache), and which programs the
    cache served, received or skipped (compiled below its threshold)."""
    t0 = time.perf_counter()
    from jax import monitoring

    events = []
    monitoring.register_event_duration_secs_listener(
        lambda e, d, **kw: events.append((e, kw.get("fun_name"), d)))
    from splatreg.cli import main

    t1 = time.perf_counter()
    with _CacheLog() as log:
        rc = main(argv)
    t2 = time.perf_counter()
    return {"rc": rc, "import_s": t1 - t0, "main_s": t2 - t1, **C.phase_seconds(events),
            "cache_hits": len(log.hits), "cache_writes": len(log.writes),
            "not_cached": sorted(log.small, key=lambda x: -x[1])}


# --------------------------------------------------------------------------- fresh processes


def _env(cache_dir) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _CACHE_ENV}
    env["SPLATREG_CACHE_DIR"] = str(cache_dir)
    return env


def _fresh(cmd, env=None) -> tuple[float, str, bool]:
    """Run ``cmd`` in a new process in an empty working folder: ``(seconds, stdout, folder
    still empty)``; raises with its stderr when it fails."""
    with tempfile.TemporaryDirectory(prefix="cli-bench-cwd-") as cwd:
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        clean = not any(Path(cwd).iterdir())
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({r.returncode}):\n{r.stderr}")
    return dt, r.stdout, clean


def _align_cmd(pair: Path, out: Path) -> list:
    return [sys.executable, "-m", "splatreg", "align", str(pair / "target.ply"),
            str(pair / "source.ply"), "-o", str(out), "--json"]


def _run_case(case, pair, work, warm_dir, round_i) -> dict:
    if case == "Open3D script":
        cmd = [sys.executable, str(Path(__file__).resolve()), "--o3d-align",
               str(pair / "target.ply"), str(pair / "source.ply"), str(work / "o3d.ply")]
        dt, out, clean = _fresh(cmd)
    else:
        cache = warm_dir if "warm" in case else work / f"empty-cache-{round_i}"
        dt, out, clean = _fresh(_align_cmd(pair, work / "aligned.ply"), _env(cache))
    return {"seconds": dt, "T": json.loads(out)["T"], "cwd_clean": clean}


def _profile(pair, work, cache_dir) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--profile-align",
           str(work / "profile.json"), "--", *_align_cmd(pair, work / "aligned.ply")[3:]]
    _fresh(cmd, _env(cache_dir))
    return json.loads((work / "profile.json").read_text())


def _warm_check(profile: dict, threshold: float) -> dict:
    """After ``splatreg warmup`` an ``align`` must write nothing new: every program over the
    threshold is loaded; the rest are compiled (listed with their seconds)."""
    small = profile["not_cached"]
    return {"programs": profile["programs"], "loaded": profile["cache_hits"],
            "written": profile["cache_writes"], "compiled_below_threshold": len(small),
            "compiled_below_threshold_s": sum(s for _, s in small), "threshold_s": threshold,
            "ok": profile["cache_writes"] == 0 and all(s < threshold for _, s in small)}


# --------------------------------------------------------------------------- report


def _summary(rows: dict, truth) -> list:
    sys.path.insert(0, str(HERE))
    import _common as C

    o3d = rows["Open3D script"]
    out = []
    for case in CASES:
        rs = rows[case]
        times = [r["seconds"] for r in rs]
        ratio = statistics.median(r["seconds"] / p["seconds"] for r, p in zip(rs, o3d))
        err = C.errors(rs[-1]["T"], truth)
        out.append({"case": case, "median_s": statistics.median(times), "min_s": min(times),
                    "max_s": max(times), "x_open3d": ratio,
                    "rot_err_deg": err["rot_err_deg"], "trans_err": err["trans_err"],
                    "cwd_clean": all(r["cwd_clean"] for r in rs)})
    return out


def _print_tables(result: dict) -> None:
    sys.path.insert(0, str(HERE))
    import _common as C

    print(C.markdown(result["summary"], ["case", "median_s", "min_s", "max_s", "x_open3d",
                                         "rot_err_deg", "trans_err", "cwd_clean"]))
    rows = []
    for state in ("empty", "warm"):
        p = result["profile"][state]
        rows.append({"cache": state, "import_s": p["import_s"], "align_s": p["main_s"],
                     "trace_s": p["trace_s"], "lower_s": p["lower_s"],
                     "compile_or_load_s": p["compile_s"], "programs": p["programs"],
                     "cache_hits": p["cache_hits"], "cache_writes": p["cache_writes"]})
    print()  # the phases overlap where the target is prepared in a thread beside the source
    print(C.markdown(rows, ["cache", "import_s", "align_s", "trace_s", "lower_s",
                            "compile_or_load_s", "programs", "cache_hits", "cache_writes"]))
    print()
    prog = []
    for state in ("empty", "warm"):
        for name, v in list(result["profile"][state]["per_program"].items())[:4]:
            prog.append({"cache": state, "program": name, **v})
    print(C.markdown(prog, ["cache", "program", "n", "trace_s", "lower_s", "compile_s"]))
    print()
    print("warm-cache check:", json.dumps(result["warm_cache_check"]))


def run(repeats: int, n: int) -> dict:
    sys.path.insert(0, str(HERE))
    import _common as C
    from splatreg.compile_cache import DEFAULT_MIN_COMPILE_SECS

    with tempfile.TemporaryDirectory(prefix="cli-bench-") as tmp:
        work = Path(tmp)
        pair = work / "pair"
        _fresh([sys.executable, "-m", "splatreg", "demo", "--out", str(pair), "--n", str(n),
                "--no-register"])
        truth = json.loads((pair / "ground_truth.json").read_text())["T_gt"]
        warm_dir = work / "warm-cache"
        print(f"warmup into {warm_dir} ...", file=sys.stderr, flush=True)
        warmup_s, _, _ = _fresh([sys.executable, "-m", "splatreg", "warmup", "--sizes",
                                 str(n)], _env(warm_dir))
        rows = {c: [] for c in CASES}
        for i in range(repeats):
            for case in CASES:
                rows[case].append(_run_case(case, pair, work, warm_dir, i))
                print(f"round {i + 1}/{repeats}  {case}: {rows[case][-1]['seconds']:.2f} s",
                      file=sys.stderr, flush=True)
        profile = {"empty": _profile(pair, work, work / "profile-empty-cache"),
                   "warm": _profile(pair, work, warm_dir)}
    return {"args": {"repeats": repeats, "n": n}, **C.machine(), "time": time.ctime(),
            "warmup_s": warmup_s, "summary": _summary(rows, truth), "rounds": rows,
            "profile": profile,
            "warm_cache_check": _warm_check(profile["warm"], DEFAULT_MIN_COMPILE_SECS)}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--o3d-align"]:
        print(json.dumps(o3d_align(*argv[1:4])))
        return 0
    if argv[:1] == ["--profile-align"]:
        result = profile_align(argv[3:] if argv[2:3] == ["--"] else argv[2:])
        Path(argv[1]).write_text(json.dumps(result, indent=1))
        return result["rc"]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n", type=int, default=20000, help="Gaussians per demo cloud")
    ap.add_argument("--out", default=str(OUT), help="JSON path (%(default)s)")
    a = ap.parse_args(argv)
    result = run(a.repeats, a.n)
    path = Path(a.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float))
    _print_tables(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
