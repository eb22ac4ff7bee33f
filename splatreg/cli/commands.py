"""``splatreg align``, ``splatreg merge`` and the registration half of ``splatreg demo``.

Progress goes to stderr (one line per stage, with elapsed seconds) so ``--json`` output on
stdout stays machine-readable.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["add_align", "add_merge", "cmd_align", "cmd_merge", "register_demo", "Progress"]


class Progress:
    """Minimal stage reporter on stderr: ``with prog.stage("loading")`` prints
    ``loading ... done (0.40 s)``.

    A stage's line stays open while it runs. Anything else printed first ends it: a
    :meth:`note` goes on a line of its own (the stage then reports ``<msg> done (...)`` on a
    new line), and a stage that raises ends its line with `` failed`` before the exception
    propagates, so the CLI's ``splatreg: error: ...`` is always a line of its own.
    """

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self._open = False  # a stage line is waiting for its ending

    def stage(self, msg: str):
        return _Stage(self, msg)

    def note(self, msg: str):
        if not self.quiet:
            self._end_line("")
            print(msg, file=self.stream, flush=True)

    def _end_line(self, text: str) -> bool:
        """End an open stage line with ``text``; whether one was open."""
        was_open, self._open = self._open, False
        if was_open:
            print(text, file=self.stream, flush=True)
        return was_open


class _Stage:
    def __init__(self, p: Progress, msg: str):
        self.p, self.msg = p, msg

    def __enter__(self):
        self.t0 = time.perf_counter()
        if not self.p.quiet:
            self.p._end_line("")
            print(f"{self.msg} ...", end="", file=self.p.stream, flush=True)
            self.p._open = True
        return self

    def __exit__(self, exc_type, *_):
        if self.p.quiet:
            return
        if exc_type is not None:
            self.p._end_line(" failed")
            return
        done = f"done ({time.perf_counter() - self.t0:.2f} s)"
        if not self.p._end_line(f" {done}"):
            print(f"{self.msg} {done}", file=self.p.stream, flush=True)


def _init_arg(text: str):
    """``--init``: a mode name or a path to a 4x4 text / .npy matrix."""
    if text in ("none", "identity"):
        return None
    if text in ("fast", "global", "features", "robust", "learned"):
        return text
    path = Path(text)
    if not path.exists():
        raise ValueError(f"--init: {text!r} is neither an init mode nor an existing matrix file")
    T = np.load(path) if path.suffix == ".npy" else np.loadtxt(path)
    if T.shape != (4, 4):
        raise ValueError(f"--init: {path} holds shape {T.shape}, expected (4, 4)")
    return T


def _result_dict(res) -> dict:
    info = res.info
    keep = ("cost", "n_iters", "rmse", "overlap", "stop_reason", "converged", "init", "quality",
            "ambiguous", "confidence")
    return {"T": np.asarray(res.T).tolist(), "scale": float(res.scale),
            "converged": bool(res.converged),
            "info": {k: _plain(info[k]) for k in keep if k in info},
            "timings": {k: float(v) for k, v in info.get("timings", {}).items()}}


def _plain(v):
    if isinstance(v, (np.generic, np.ndarray)):
        return np.asarray(v).tolist()
    return v if isinstance(v, (str, int, float, bool, type(None), list, dict)) else str(v)


def add_align(sub) -> None:
    p = sub.add_parser("align", help="register source.ply onto target.ply",
                       description="Register SOURCE onto TARGET and write the aligned source.")
    p.add_argument("target")
    p.add_argument("source")
    p.add_argument("-o", "--output", required=True, help="aligned source PLY to write")
    p.add_argument("--transform", default="se3", choices=("se3", "sim3"))
    p.add_argument("--init", default="global", type=_init_arg,
                   help="fast|global|features|robust|learned|identity or a 4x4 matrix file "
                        "(default: global)")
    p.add_argument("--quality", default="full", help="full|balanced|low|auto or a 0..1 float")
    p.add_argument("--max-iters", type=int, default=None)
    p.add_argument("--preview", metavar="PNG", default=None,
                   help="also write a before/after picture of the pair to this PNG")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_align)


def _quality_arg(text: str):
    try:
        return float(text)
    except ValueError:
        return text


def cmd_align(args) -> int:
    from splatreg.pipelines.register import register
    from splatreg.io import load_ply, save_ply
    from splatreg.geometry.transform import apply_transform

    _check_preview_path(args.preview)
    prog = Progress(quiet=False)
    with prog.stage(f"loading {args.target} and {args.source}"):
        target, source = load_ply(args.target), load_ply(args.source)
    with prog.stage(f"registering ({args.transform}, init={_init_name(args.init)})"):
        res = register(target, source, init=args.init, transform=args.transform,
                       quality=_quality_arg(args.quality), max_iters=args.max_iters)
    with prog.stage(f"writing {args.output}"):
        save_ply(apply_transform(source, res.T), args.output)
    if args.preview:
        from splatreg.pipelines.preview import save_before_after

        with prog.stage(f"writing preview {args.preview}"):
            save_before_after(target, source, res.T, args.preview)
    out = _result_dict(res)
    print(json.dumps(out, indent=2) if args.json else _format_result(out))
    return 0


def _check_preview_path(path) -> None:
    """``--preview``: fail before the (long) registration when the PNG cannot be written."""
    if path is not None and not Path(path).resolve().parent.is_dir():
        raise ValueError(f"--preview: folder of {path!r} does not exist")


def _init_name(init) -> str:
    return "matrix" if isinstance(init, np.ndarray) else str(init)


def _format_result(r: dict) -> str:
    rows = "\n".join("  [" + "  ".join(f"{x:+.6f}" for x in row) + "]" for row in r["T"])
    i = r["info"]
    rmse = i.get("rmse")
    return "\n".join([
        "T (source -> target):", rows,
        f"scale {r['scale']:.6g}   converged {r['converged']}   iterations {i.get('n_iters')}   "
        f"rmse {rmse if rmse is None else f'{rmse:.4g}'}   stop {i.get('stop_reason')}",
    ])


def add_merge(sub) -> None:
    p = sub.add_parser("merge", help="register several PLYs onto one and fuse them",
                       description="Register every splat onto the reference, fuse and dedupe.")
    p.add_argument("inputs", nargs="+", help="two or more 3DGS PLY files")
    p.add_argument("-o", "--output", required=True, help="fused PLY to write")
    p.add_argument("--ref", type=int, default=0, help="index of the reference splat")
    p.add_argument("--dedupe", default="voxel", choices=("voxel", "knn", "none"))
    p.add_argument("--transform", default="sim3", choices=("se3", "sim3"))
    p.add_argument("--init", default="global", type=_init_arg)
    p.add_argument("--quality", default="full")
    p.add_argument("--preview", metavar="PNG", default=None,
                   help="also write a before/after picture (reference + the others) to this PNG")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_merge)


def cmd_merge(args) -> int:
    from splatreg.pipelines.register import merge
    from splatreg.io import load_ply, save_ply

    if len(args.inputs) < 2:
        raise ValueError("merge: give at least two input PLY files")
    _check_preview_path(args.preview)
    prog = Progress()
    with prog.stage(f"loading {len(args.inputs)} splats"):
        gs = [load_ply(p) for p in args.inputs]
    results, transforms = {}, {}

    def report(i, n, res):
        results[args.inputs[i]] = _result_dict(res)
        transforms[i] = np.asarray(res.T)
        prog.note(f"  registered {args.inputs[i]} ({len(results)}/{n - 1}): "
                  f"rmse {res.info.get('rmse')}, scale {res.scale:.4g}")

    with prog.stage("registering and fusing"):
        fused = merge(gs, ref=args.ref, transform=args.transform, init=args.init,
                      dedupe=args.dedupe != "none",
                      dedupe_method="voxel" if args.dedupe == "none" else args.dedupe,
                      quality=_quality_arg(args.quality), progress=report)
    with prog.stage(f"writing {args.output}"):
        save_ply(fused, args.output)
    if args.preview:
        from splatreg.pipelines.preview import save_before_after

        others = sorted(transforms)
        with prog.stage(f"writing preview {args.preview}"):
            save_before_after(gs[args.ref], [gs[i] for i in others],
                              [transforms[i] for i in others], args.preview)
    summary = {"n_in": [len(g) for g in gs], "n_out": len(fused), "registrations": results}
    print(json.dumps(summary, indent=2) if args.json else
          f"fused {sum(summary['n_in']):,} Gaussians -> {summary['n_out']:,} ({args.output})")
    return 0


def register_demo(report: dict, out: Path, *, transform: str, quiet: bool = False) -> dict:
    """Register and merge the demo pair written by ``run_demo``; adds errors vs ground truth."""
    from splatreg.pipelines.register import merge, register
    from splatreg.io import load_ply, save_ply
    from splatreg.synthetic import pose_error
    from splatreg.geometry.transform import apply_transform

    prog = Progress(quiet=quiet)
    target, source = load_ply(report["files"]["target"]), load_ply(report["files"]["source"])
    with prog.stage(f"registering source onto target ({transform}, init=global)"):
        res = register(target, source, init="global", transform=transform)
    err = pose_error(np.asarray(res.T), np.asarray(report["T_gt"]))
    with prog.stage("merging (register + bake + voxel dedupe)"):
        fused = merge([target, source], transform=transform)
    paths = {"aligned": out / "aligned.ply", "fused": out / "fused.ply"}
    save_ply(apply_transform(source, res.T), paths["aligned"])
    save_ply(fused, paths["fused"])
    report["files"].update({k: str(v) for k, v in paths.items()})
    report["registration"] = dict(_result_dict(res), error=err)
    report["n_fused"] = len(fused)
    return report


def format_registration(r: dict) -> str:
    reg = r["registration"]
    e = reg["error"]
    t = reg["timings"].get("register_s", float("nan"))
    return "\n".join([
        f"registered  rotation error {e['rot_deg']:.4f} deg, translation error {e['trans']:.3g}, "
        f"scale error {e['scale_err']:.2g}   ({reg['info'].get('n_iters')} LM iterations, {t:.2f} s)",
        f"merged      {r['n_target'] + r['n_source']:,} -> {r['n_fused']:,} Gaussians -> "
        f"{r['files']['fused']}",
        f"aligned     {r['files']['aligned']}",
    ])
