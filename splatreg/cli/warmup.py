"""``splatreg warmup``: build the default ``demo`` / ``align`` programs into the persistent
compilation cache (:mod:`splatreg.compile_cache`).

For each ``--sizes`` entry and ``--transform`` it runs, through the command line's own parser
and commands (so the programs are exactly the ones those commands compile), in a temporary
folder: ``splatreg demo --n N --transform X`` (the pair written, read back, registered and
merged) and then ``splatreg align`` on that pair. Their output is discarded; warmup prints one
progress line per case on stderr and a summary (programs built, loaded from the cache, written
to it) on stdout. A later process that runs the same commands on clouds in the same size
buckets loads these programs instead of compiling them; the solve and sweep programs it also
loads already traced (:mod:`splatreg.program_store`), the small ones it still traces.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["add_warmup", "cmd_warmup", "warm_case", "CompileCounter"]

DEFAULT_SIZES = (20000,)


class CompileCounter:
    """Counts XLA programs while active (``with CompileCounter() as c``): ``programs`` (compiled
    or loaded), ``loaded`` (served by the persistent cache), ``written`` (new cache entries) and
    ``compile_s`` (seconds spent compiling or loading them)."""

    def __enter__(self):
        from jax import monitoring

        self.programs = self.loaded = self.written = 0
        self.compile_s = 0.0
        monitoring.register_event_duration_secs_listener(self._on_duration)
        monitoring.register_event_listener(self._on_event)
        return self

    def __exit__(self, *exc):
        from jax import monitoring

        monitoring.unregister_event_duration_listener(self._on_duration)
        monitoring.unregister_event_listener(self._on_event)

    def _on_duration(self, event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            self.programs += 1
            self.compile_s += duration

    def _on_event(self, event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            self.loaded += 1
        elif event == "/jax/compilation_cache/cache_misses":
            self.written += 1

    def summary(self) -> dict:
        return {"programs": self.programs, "loaded": self.loaded, "written": self.written,
                "not_cached": self.programs - self.loaded - self.written,
                "compile_s": round(self.compile_s, 3)}


def _run_quietly(argv) -> None:
    """Run one ``splatreg`` subcommand in this process with its stdout / stderr discarded."""
    from splatreg.cli import build_parser

    args = build_parser().parse_args(argv)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        args.func(args)


def warm_case(n: int, transform: str, folder) -> dict:
    """``splatreg demo`` then ``splatreg align`` on an ``n``-Gaussian pair in ``folder``; the
    :class:`CompileCounter` summary plus ``n``, ``transform`` and ``seconds``."""
    d = Path(folder)
    t0 = time.perf_counter()
    with CompileCounter() as count:
        _run_quietly(["demo", "--out", str(d), "--n", str(n), "--transform", transform,
                      "--json"])
        _run_quietly(["align", str(d / "target.ply"), str(d / "source.ply"),
                      "-o", str(d / "aligned.ply"), "--transform", transform, "--json"])
    return {"n": n, "transform": transform, "seconds": round(time.perf_counter() - t0, 2),
            **count.summary()}


def add_warmup(sub) -> None:
    p = sub.add_parser("warmup", help="pre-build the default programs into the compile cache",
                       description="Compile the programs `splatreg demo` and `splatreg align` "
                                   "build by default into the persistent compilation cache.")
    p.add_argument("--sizes", type=_size, nargs="+", default=list(DEFAULT_SIZES), metavar="N",
                   help="Gaussians per cloud of each warmed pair (default: %(default)s)")
    p.add_argument("--transform", nargs="+", default=["se3"], choices=("se3", "sim3"),
                   help="transform models to warm (default: se3)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_warmup)


def _size(text: str) -> int:
    from splatreg.cli.app import _positive_int

    return _positive_int(text)


def cmd_warmup(args) -> int:
    from splatreg.compile_cache import enable_compile_cache

    folder = enable_compile_cache()
    if folder is None:
        raise ValueError("the persistent compilation cache is off (SPLATREG_CACHE_DIR=off or "
                         "jax_enable_compilation_cache=False): nothing to warm up")
    _note(f"warmup: compilation cache {folder}")
    cases = []
    for transform in args.transform:
        for n in args.sizes:
            _note(f"warmup: demo + align, {n:,} Gaussians, {transform} ...", end="")
            with tempfile.TemporaryDirectory(prefix="splatreg-warmup-") as tmp:
                case = warm_case(n, transform, tmp)
            cases.append(case)
            _note(f" done ({case['seconds']:.1f} s, {case['programs']} programs: "
                  f"{case['written']} written, {case['loaded']} from the cache, "
                  f"{case['not_cached']} too small to cache)")
    report = {"cache_dir": str(folder), "cases": cases}
    print(json.dumps(report, indent=2) if args.json else _format(report))
    return 0


def _note(msg: str, end: str = "\n") -> None:
    print(msg, end=end, file=sys.stderr, flush=True)


def _format(report: dict) -> str:
    lines = [f"cache  {report['cache_dir']}"]
    for c in report["cases"]:
        lines.append(f"built  demo + align, {c['n']:,} Gaussians, {c['transform']}: "
                     f"{c['programs']} programs ({c['written']} new cache entries, "
                     f"{c['loaded']} already cached) in {c['seconds']:.1f} s")
    return "\n".join(lines)
