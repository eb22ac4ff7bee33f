"""The ``splatreg`` command line (also ``python -m splatreg``).

Subcommands:

* ``splatreg info x.ply [--json]`` -- count, bounds, centroid, SH degree, opacity and scale
  statistics and the extra vertex properties of a 3DGS PLY.
* ``splatreg demo [--out DIR] [--n N] [--seed S] ...`` -- generate a synthetic registration
  pair with a known transform (:func:`splatreg.synthetic.make_pair`), write ``target.ply``,
  ``source.ply`` and ``ground_truth.json`` into ``DIR`` and report it.
* ``splatreg warmup [--sizes N ...]`` -- build the programs ``demo`` / ``align`` compile by
  default into the persistent compilation cache (:mod:`splatreg.cli.warmup`).

Each subcommand is a pair of functions: ``_add_<name>(subparsers)`` declares its arguments and
sets ``func=cmd_<name>``; ``cmd_<name>(args) -> int`` runs it. New subcommands (``align``,
``merge``, ...) append their ``_add_<name>`` to :data:`COMMANDS`.

Bad input (a missing or malformed file, an invalid option value) prints exactly one line,
``splatreg: error: <message>``, on stderr and exits with status 2, without a traceback. Heavy
modules (JAX, the I/O layer) are imported inside the commands, so ``--help`` stays instant.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import NoReturn

from splatreg import __version__, compile_cache

__all__ = ["build_parser", "main", "run", "splat_info", "format_info", "run_demo", "format_demo",
           "COMMANDS", "FAST_EXIT_ENV"]

#: exceptions that mean "bad input": reported on one line, exit status 2
EXPECTED_ERRORS = (FileNotFoundError, ValueError, ImportError, OSError)
EXIT_BAD_INPUT = 2
#: ``0`` makes :func:`run` exit through the interpreter's normal shutdown
FAST_EXIT_ENV = "SPLATREG_FAST_EXIT"


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one ``splatreg: error: ...`` line."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"splatreg: error: {message} (see '{self.prog} --help')\n")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}")
    return v


# --------------------------------------------------------------------------- info


def _stats(a) -> dict:
    """min / median / mean / max over the finite entries (``None`` when there are none)."""
    import numpy as np

    a = np.asarray(a, np.float64).ravel()
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"min": None, "median": None, "mean": None, "max": None}
    return {"min": float(a.min()), "median": float(np.median(a)), "mean": float(a.mean()),
            "max": float(a.max())}


def splat_info(g) -> dict:
    """A JSON-ready summary of a :class:`~splatreg.core.types.Gaussians` (host-side numpy).

    Keys: ``count``, ``bounds`` (``min``/``max``/``extent``/``diagonal``), ``centroid``,
    ``colors`` (``"none"``/``"rgb"``/``"sh"``), ``sh_degree``, ``opacity`` (``raw`` logits and
    ``sigmoid`` statistics), ``scale`` (linear: statistics of every axis value, the median of each
    Gaussian's largest axis and of its largest/smallest ratio), ``log_scales``, ``nonfinite_rows``
    and ``extra_properties`` (non-reserved ``extras`` keys, i.e. extra PLY vertex properties).
    """
    import numpy as np

    means = np.asarray(g.means, np.float64)
    finite = np.isfinite(means).all(1)
    m = means[finite]
    lo = m.min(0) if len(m) else np.full(3, np.nan)
    hi = m.max(0) if len(m) else np.full(3, np.nan)
    raw = np.asarray(g.opacities, np.float64).ravel()
    sc = np.asarray(g.scales, np.float64)
    lin = np.exp(sc) if g.log_scales else sc
    with np.errstate(divide="ignore", invalid="ignore"):
        aniso = lin.max(1) / lin.min(1)
    bad = ~(finite & np.isfinite(raw) & np.isfinite(sc).all(1))
    kind = "none" if g.colors is None else ("rgb" if np.ndim(g.colors) == 2 else "sh")
    return {
        "count": len(g),
        "bounds": {"min": _floats(lo), "max": _floats(hi), "extent": _floats(hi - lo),
                   "diagonal": _float(np.linalg.norm(hi - lo))},
        "centroid": _floats(m.mean(0) if len(m) else np.full(3, np.nan)),
        "colors": kind,
        "sh_degree": g.sh_degree,
        "opacity": {"raw": _stats(raw), "sigmoid": _stats(1.0 / (1.0 + np.exp(-raw)))},
        "scale": {"linear": _stats(lin), "max_axis_median": _stats(lin.max(1))["median"],
                  "anisotropy_median": _stats(aniso)["median"]},
        "log_scales": bool(g.log_scales),
        "nonfinite_rows": int(bad.sum()),
        "extra_properties": sorted(k for k in (g.extras or {}) if not k.startswith("_")),
    }


def _float(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _floats(v) -> list:
    return [_float(x) for x in v]


def _fmt(x, digits=4) -> str:
    return "n/a" if x is None else f"{x:.{digits}g}"


def _vec(v) -> str:
    return "[" + ", ".join(_fmt(x) for x in v) + "]"


def _stat_line(s) -> str:
    return f"min {_fmt(s['min'])}  median {_fmt(s['median'])}  mean {_fmt(s['mean'])}  " \
           f"max {_fmt(s['max'])}"


def format_info(info: dict) -> str:
    """The human-readable form of :func:`splat_info` (plus ``path`` / ``file_bytes``)."""
    b, op, sc = info["bounds"], info["opacity"], info["scale"]
    deg = info["sh_degree"]
    colors = {"none": "none", "rgb": "RGB (N, 3), SH degree 0"}.get(info["colors"]) \
        or f"SH degree {deg} (N, {(deg + 1) ** 2}, 3)"
    lines = []
    if "path" in info:
        lines.append(f"file        {info['path']} ({info['file_bytes'] / 2**20:.2f} MiB)")
    lines += [
        f"gaussians   {info['count']:,}" + (f"  ({info['nonfinite_rows']} with NaN/Inf)"
                                            if info["nonfinite_rows"] else ""),
        f"bounds      min {_vec(b['min'])}  max {_vec(b['max'])}",
        f"extent      {_vec(b['extent'])}  diagonal {_fmt(b['diagonal'])}",
        f"centroid    {_vec(info['centroid'])}",
        f"colours     {colors}",
        f"opacity     raw      {_stat_line(op['raw'])}",
        f"            sigmoid  {_stat_line(op['sigmoid'])}",
        f"scale       linear   {_stat_line(sc['linear'])}",
        f"            largest axis median {_fmt(sc['max_axis_median'])}  "
        f"anisotropy median {_fmt(sc['anisotropy_median'])}",
        f"extras      {', '.join(info['extra_properties']) or 'none'}",
    ]
    return "\n".join(lines)


def _add_info(sub) -> None:
    p = sub.add_parser("info", help="summarise a 3DGS .ply",
                       description="Count, bounds, SH degree, opacity and scale statistics of a "
                                   "3D Gaussian Splatting PLY.")
    p.add_argument("path", help="a 3DGS .ply file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=cmd_info)


def cmd_info(args) -> int:
    from splatreg.io import load_ply

    g = load_ply(args.path)
    info = {"path": str(args.path), "file_bytes": Path(args.path).stat().st_size,
            **splat_info(g)}
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


# --------------------------------------------------------------------------- demo


def run_demo(out, *, n=20000, seed=0, shape="asymmetric", rotation_deg=30.0, transform="se3",
             scale=1.0, noise=0.0, outliers=0.0, crop=0.0) -> dict:
    """Generate a synthetic pair, write ``target.ply`` / ``source.ply`` / ``ground_truth.json``
    into ``out`` and return the report (counts, ``T_gt``, rotation angle, translation, scale).

    ``T_gt`` maps source points into the target frame (what ``register(target, source).T``
    should return); a registration step slots in after the pair is written.
    """
    import numpy as np

    from splatreg.io import save_ply
    from splatreg.synthetic import make_pair, pose_error

    out = Path(out)
    target, source, T_gt = make_pair(shape, n, rotation_deg=rotation_deg, transform=transform,
                                     scale=scale, noise=noise, outliers=outliers, crop=crop,
                                     seed=seed)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"target": out / "target.ply", "source": out / "source.ply"}
    save_ply(target, paths["target"])
    save_ply(source, paths["source"])
    gt = pose_error(np.eye(4), T_gt)
    report = {
        "shape": shape, "seed": seed, "transform": transform,
        "n_target": len(target), "n_source": len(source),
        "noise": noise, "outliers": outliers, "crop": crop,
        "T_gt": np.asarray(T_gt).tolist(), "rotation_deg": gt["rot_deg"],
        "translation": np.asarray(T_gt)[:3, 3].tolist(), "scale": float(np.cbrt(
            np.linalg.det(np.asarray(T_gt)[:3, :3]))),
        "files": {k: str(v) for k, v in paths.items()},
    }
    gt_path = out / "ground_truth.json"
    gt_path.write_text(json.dumps(report, indent=2) + "\n")
    report["files"]["ground_truth"] = str(gt_path)
    return report


def format_demo(r: dict) -> str:
    rows = "\n".join("  [" + "  ".join(f"{x:+.6f}" for x in row) + "]" for row in r["T_gt"])
    return "\n".join([
        f"synthetic pair: shape {r['shape']!r}, seed {r['seed']}, {r['transform']}",
        f"target      {r['n_target']:,} Gaussians -> {r['files']['target']}",
        f"source      {r['n_source']:,} Gaussians -> {r['files']['source']}  "
        f"(noise {r['noise']}, outliers {r['outliers']}, crop {r['crop']})",
        "T_gt (source -> target frame):", rows,
        f"rotation    {r['rotation_deg']:.4f} deg   translation {_vec(r['translation'])}   "
        f"scale {r['scale']:.6g}",
        f"truth       {r['files']['ground_truth']}",
    ])


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="generate a synthetic pair with known ground truth",
                       description="Generate a synthetic registration pair with a known "
                                   "transform and write it out.")
    p.add_argument("--out", default="splatreg-demo", help="output folder (default: %(default)s)")
    p.add_argument("--n", type=_positive_int, default=20000, help="target Gaussians")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shape", default="asymmetric", choices=("asymmetric", "symmetric", "room"))
    p.add_argument("--rotation-deg", type=float, default=30.0,
                   help="rotation angle about a seeded random axis (degrees)")
    p.add_argument("--transform", default="se3", choices=("se3", "sim3"))
    p.add_argument("--scale", type=float, default=1.0, help="similarity scale (needs sim3)")
    p.add_argument("--noise", type=_fraction, default=0.0,
                   help="position noise, fraction of the bbox diagonal")
    p.add_argument("--outliers", type=_fraction, default=0.0, help="outlier fraction of source")
    p.add_argument("--crop", type=_fraction, default=0.0, help="fraction of source cut away")
    p.add_argument("--no-register", action="store_true",
                   help="only write the pair (skip the registration and merge)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args) -> int:
    report = run_demo(args.out, n=args.n, seed=args.seed, shape=args.shape,
                      rotation_deg=args.rotation_deg, transform=args.transform, scale=args.scale,
                      noise=args.noise, outliers=args.outliers, crop=args.crop)
    text = format_demo(report)
    if not args.no_register:
        from splatreg.cli.commands import format_registration, register_demo

        report = register_demo(report, Path(args.out), transform=args.transform, quiet=args.json)
        text += "\n" + format_registration(report)
    print(json.dumps(report, indent=2) if args.json else text)
    return 0


# --------------------------------------------------------------------------- entry point

#: subcommand registrars, in ``--help`` order
def _add_align(sub) -> None:
    from splatreg.cli.commands import add_align

    add_align(sub)


def _add_merge(sub) -> None:
    from splatreg.cli.commands import add_merge

    add_merge(sub)


def _add_warmup(sub) -> None:
    from splatreg.cli.warmup import add_warmup

    add_warmup(sub)


COMMANDS = [_add_info, _add_demo, _add_align, _add_merge, _add_warmup]


def build_parser() -> argparse.ArgumentParser:
    """The ``splatreg`` parser with one subparser per entry of :data:`COMMANDS`."""
    parser = _Parser(prog="splatreg", description="Register 3D Gaussian splats (JAX).")
    parser.add_argument("--version", action="version", version=f"splatreg {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    return parser


def _one_line(e: BaseException) -> str:
    msg = " ".join(str(e).split())
    return msg or type(e).__name__


def main(argv=None) -> int:
    """Run the CLI on ``argv`` (default ``sys.argv[1:]``) and return the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help / --version (0) and usage errors (2)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_BAD_INPUT)
    try:
        compile_cache.enable_default()  # JAX's persistent compilation cache (no jax import)
        return int(args.func(args) or 0)
    except EXPECTED_ERRORS as e:
        print(f"splatreg: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("splatreg: interrupted", file=sys.stderr)
        return 130


def run(argv=None) -> NoReturn:
    """The process entry point (the ``splatreg`` script and ``python -m splatreg``): run
    :func:`main`, flush the standard streams and the logging handlers, and end the process at
    once with its status (``os._exit``).

    Every command has finished its work and closed its files by then. Skipped is only the
    interpreter's shutdown, which collects and frees JAX's objects and compiled executables
    (about 0.3 s per run on a 2-core machine) and runs ``atexit`` hooks. ``SPLATREG_FAST_EXIT=0``
    keeps the normal shutdown (for a coverage or profiling hook that writes at exit).
    """
    import logging
    import os

    code = main(argv)
    if os.environ.get(FAST_EXIT_ENV, "1").strip() == "0":
        raise SystemExit(code)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed or broken pipe: nothing more can be written
        pass
    logging.shutdown()
    os._exit(code)
