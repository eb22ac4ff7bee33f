"""Compile bench: tracing, lowering and XLA compile seconds of the main programs, per program.

Every case runs in a fresh process with the persistent compilation cache off
(``SPLATREG_CACHE_DIR=off``, no ``JAX_COMPILATION_CACHE_DIR``), so each number is what a first
call pays. ``jax.monitoring`` duration listeners attribute the seconds to programs
(:func:`_common.phase_seconds`). The cases:

* ``default 3k`` / ``default 20k``: ``register(target, source)`` (ICP + SDF) on the synthetic
  asymmetric pair, 10 deg start;
* ``p2plane 3k`` and ``p2plane capped 3k``: ``residuals=[ICP(point_to_plane=True)]``, the second
  with ``max_correspondence_distance`` (the capped exact search);
* ``fast 20k``: ``register(init="fast")`` (FPFH + RANSAC seed, then the LM), 30 deg start;
* ``sequence``: point-to-plane on eight pairs of different sizes (15k-44k rows, like a set of
  range scans) in one process: how many solve programs a sequence compiles, and their total.

``first_s`` is the first call's wall time, ``warm_s`` the same call again. ``--tree DIR``
measures another checkout (``PYTHONPATH=DIR``) in the same way, for before / after tables.

Run: ``python bench/compile_bench.py [--tree DIR] [--cases ...] [--out PATH]``. Writes
``bench/results/compile_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _common as C  # noqa: E402

CASES = ("default 3k", "p2plane 3k", "p2plane capped 3k", "default 20k", "fast 20k", "sequence")
SEQUENCE = (15000, 19000, 23000, 27000, 31000, 35000, 40000, 44000)
SOLVE = "_run_compiled"  # the LM program's name in the events


def _register_once(case: str):
    """Build the case's pairs and return a thunk running its ``register`` calls."""
    import splatreg
    import splatreg.synthetic as syn
    from splatreg.residuals import ICP

    def pair(n, deg=10.0, seed=4):
        return syn.make_pair("asymmetric", n, rotation_deg=deg, noise=0.001, seed=seed)[:2]

    if case == "sequence":
        pairs = [pair(n, seed=i) for i, n in enumerate(SEQUENCE)]
        return lambda: [splatreg.register(t, s, residuals=[ICP(point_to_plane=True)])
                        for t, s in pairs]
    n = 3000 if case.endswith("3k") else 20000
    t, s = pair(n, deg=30.0 if case.startswith("fast") else 10.0)
    kw = {"default": {}, "fast": {"init": "fast"},
          "p2plane": {"residuals": [ICP(point_to_plane=True)]},
          "p2plane capped": {"residuals": [ICP(point_to_plane=True,
                                                max_correspondence_distance=0.02)]}}
    opts = kw[case.rsplit(" ", 1)[0]]
    return lambda: [splatreg.register(t, s, **opts)]


def child(case: str) -> dict:
    """One case in this (fresh) process: phase seconds per program of the first call."""
    from jax import monitoring

    events = []
    monitoring.register_event_duration_secs_listener(
        lambda e, d, **kw: events.append((e, kw.get("fun_name"), d)))
    run = _register_once(case)
    events.clear()  # the pair's own construction is not the registration's
    t0 = time.perf_counter()
    run()
    t1 = time.perf_counter()
    run()
    t2 = time.perf_counter()
    out = C.phase_seconds(events)
    solve = {k: v for k, v in out["per_program"].items() if k == SOLVE}
    out["per_program"] = dict(list(out["per_program"].items())[:8])
    return {"first_s": t1 - t0, "warm_s": t2 - t1,
            "solve_programs": solve.get(SOLVE, {}).get("n", 0),
            "solve_compile_s": solve.get(SOLVE, {}).get("compile_s", 0.0), **out}


def _run_case(case: str, tree: Path | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["SPLATREG_CACHE_DIR"] = "off"
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", case]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{case}: child failed\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _table(rows: dict) -> str:
    cols = ["case", "first_s", "warm_s", "trace_s", "lower_s", "compile_s", "programs",
            "solve_programs", "solve_compile_s"]
    return C.markdown([{"case": k, **v} for k, v in rows.items()], cols)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--tree", type=Path, default=None,
                    help="measure the splatreg checkout at this path instead (PYTHONPATH)")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "compile_bench.json")
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(a.child)))
        return 0
    out = {**C.machine(), "tree": str(a.tree or HERE.parent), "cases": {}}
    print(f"{out['machine']}, {out['cpus']} cpus, load {out['load']:.1f}, tree {out['tree']}")
    for case in a.cases:
        out["cases"][case] = _run_case(case, a.tree)
        r = out["cases"][case]
        print(f"{case:18s} first {r['first_s']:6.1f} s  trace {r['trace_s']:5.1f}  "
              f"lower {r['lower_s']:5.1f}  compile {r['compile_s']:5.1f}  "
              f"solve programs {r['solve_programs']}", flush=True)
    print(_table(out["cases"]))
    C.write_json(a.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
