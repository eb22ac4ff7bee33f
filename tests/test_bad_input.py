"""Bad input gets a clear answer: option strings, point arrays, degenerate clouds, a missing
optional dependency, and the CLI's error line.

The registrations here share one configuration (plain point arrays: a 200-point target, sources
of at most 64 points, the default residuals), so they share one compiled solve.
"""
import inspect
import logging
import sys

import numpy as np
import pytest

import splatreg
from splatreg import synthetic
from splatreg.core.types import Frame, RegisterResult
from splatreg.core.validation import degenerate_reason, flag_degenerate, geometry_degeneracy

ITERS = 20


@pytest.fixture(scope="module")
def clouds():
    """``(target_points, splat_a, splat_b)``: a plain (200, 3) array and two small splats."""
    target = np.asarray(synthetic.asymmetric_object(200, seed=1).means)
    return target, synthetic.asymmetric_object(60, seed=1), synthetic.asymmetric_object(60, seed=2)


def _moved(p, deg=5.0, t=(0.02, -0.01, 0.03)):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    T = np.array([[c, -s, 0, t[0]], [s, c, 0, t[1]], [0, 0, 1, t[2]], [0, 0, 0, 1.0]])
    return (p @ T[:3, :3].T + T[:3, 3]).astype(p.dtype), T


# --------------------------------------------------------------------------- option strings

_K = np.array([[50.0, 0, 16], [0, 50, 16], [0, 0, 1]])


def _calls(g, g2):
    """Flat name -> a call with valid required arguments; keywords are added by the test."""
    from splatreg.residuals import ICP

    pts, T = (None if g is None else np.asarray(g.means)), np.eye(4)
    frame = Frame(rgb=np.zeros((32, 32, 3), np.float32), K=_K, mask=np.ones((32, 32), bool))
    return {
        "register": lambda f, **kw: f(g, g2, **kw),
        "merge": lambda f, **kw: f([g, g2], **kw),
        "Tracker": lambda f, **kw: f(g, [ICP()], **kw),
        "track": lambda f, **kw: f(g, g2, T, **kw),
        "bundle_register": lambda f, **kw: f([g, g2], **kw),
        "pairwise_consistency": lambda f, **kw: f([T, T], {(0, 1): T}, **kw),
        "estimate_object_pose": lambda f, **kw: f(g, g2, **kw),
        "ObjectPoseEstimator": lambda f, **kw: f(g, **kw),
        "feature_align": lambda f, **kw: f(g, g2, **kw),
        "robust_feature_align": lambda f, **kw: f(g, g2, **kw),
        "learned_feature_align": lambda f, **kw: f(g, g2, **kw),
        "global_align": lambda f, **kw: f(pts, pts, **kw),
        "kabsch_umeyama": lambda f, **kw: f(pts, pts, **kw),
        "estimate_anchor_normals": lambda f, **kw: f(pts, 8, **kw),
        "gaussian_sdf": lambda f, **kw: f(g, pts[:5], sigma=0.05, **kw),
        "gaussian_sdf_grad": lambda f, **kw: f(g, pts[:5], sigma=0.05, **kw),
        "knn_dedupe": lambda f, **kw: f(g, 0.01, **kw),
        "from_gsplat": lambda f, **kw: f(g.means, g.quats, g.scales, g.opacities, **kw),
        "coarse_localize_camera": lambda f, **kw: f(g, frame, **kw),
        "localize_camera": lambda f, **kw: f(g, frame, **({"init_T_WC": T} | kw)),
        "register_batch": lambda f, **kw: f([g], [g2], **kw),
        "resolve_quality": lambda f, **kw: f(**kw),
        "assert_residual_jacobian": lambda f, **kw: f(ICP(), T, g, g2, **kw),
        "ICP": lambda f, **kw: f(**kw),
        "SDF": lambda f, **kw: f(**kw),
        "Photometric": lambda f, **kw: f(**kw),
        "refine_photometric": lambda f, **kw: f(g, g2, T, **kw),
        "count_overlaps": lambda f, **kw: f(g.means, g.quats, g.scales, g.opacities, T, _K, 32,
                                            32, **kw),
    }


# option parameters whose default is not a string or a bool: (name, a valid choice)
_NON_STRING_DEFAULT = {
    "register": [("init", "global"), ("refine", "photometric")],
    "merge": [("refine", "photometric")],
    "localize_camera": [("init_T_WC", "coarse")],
}
# not option parameters: a label / name the caller picks
_NOT_OPTIONS = {("validate_gaussians", "name"), ("QualityConfig", "label")}
# data classes and their checks (no option parameters)
_NOT_WALKED = {"Prior", "Gaussians", "ObjectPose", "RegisterResult", "QualityConfig",
               "validate_gaussians"}


def _option_params():
    """``(name, parameter, a valid choice)`` for every option parameter of the flat surface:
    parameters whose default is a string or a bool, plus the table above."""
    out = []
    for name in sorted(splatreg._EXPORTS):
        obj = getattr(splatreg, name)
        if obj is None or name in _NOT_WALKED or not callable(obj):
            continue
        try:
            sig = inspect.signature(obj)
        except (TypeError, ValueError):
            continue
        for p in sig.parameters.values():
            if isinstance(p.default, (str, bool)) and (name, p.name) not in _NOT_OPTIONS:
                out.append((name, p.name, p.default))
        out += [(name, pn, v) for pn, v in _NON_STRING_DEFAULT.get(name, [])]
    return out


def test_every_option_parameter_is_walked():
    params = _option_params()
    names = {n for n, _, _ in params}
    assert names <= set(_calls(None, None)) | {"SpatialIndex", "build_index"}, names - set(
        _calls(None, None))
    assert ("merge", "dedupe", True) in params and ("bundle_register", "robust", "huber") in params
    assert len(params) > 40


def test_bogus_option_strings_raise_naming_the_parameter_and_choices(clouds):
    _, g, g2 = clouds
    calls = _calls(g, g2)
    failures = []
    for name, param, valid in _option_params():
        fn = getattr(splatreg, name)
        try:
            calls[name](fn, **{param: "bogus"})
        except ValueError as e:
            msg = str(e)
            if param not in msg or repr(valid) not in msg or "'bogus'" not in msg:
                failures.append(f"{name}({param}=): message {msg!r}")
        else:
            failures.append(f"{name}({param}='bogus') ran without an error")
    assert not failures, "\n".join(failures)


# --------------------------------------------------------------------------- open3d missing


def test_init_robust_without_open3d_falls_back_to_identity(monkeypatch, caplog, clouds):
    _, g, g2 = clouds
    monkeypatch.setitem(sys.modules, "open3d", None)  # `import open3d` now raises ImportError
    with pytest.raises(ImportError, match=r"splatreg\[open3d\]"):
        splatreg.robust_feature_align(g, g2)
    with caplog.at_level(logging.INFO, logger="splatreg"):
        res = splatreg.register(g, g2, init="robust")
    init_info = res.info["init_info"]
    assert init_info["fallback"] == "identity" and "open3d" in init_info["fallback_reason"].lower()
    assert init_info["ambiguous"] is True and res.converged is False and res.info["ambiguous"]
    assert any("falling back to the identity" in r.getMessage() for r in caplog.records)
    # the identity seed (centroids aligned) is polished by the LM like any seed, still flagged
    assert "n_iters" in res.info and np.isfinite(res.T).all()
    np.testing.assert_allclose(res.T[:3, :3] @ res.T[:3, :3].T, np.eye(3), atol=1e-9)


# --------------------------------------------------------------------------- degenerate input


@pytest.mark.parametrize("cloud, why", [
    (np.array([[0.1, 0.2, 0.3]]), "single point"),
    (np.repeat([[0.1, 0.2, 0.3]], 40, 0), "coincide"),
    (np.stack([np.linspace(-0.3, 0.3, 40)] * 3, 1) * [1.0, 0.5, 0.2], "collinear"),
])
def test_degenerate_source_is_never_a_confident_answer(clouds, cloud, why):
    target, _, _ = clouds
    res = splatreg.register(target, cloud.astype(np.float32), max_iters=ITERS)
    assert res.converged is False and res.info["converged"] is False
    assert why in res.info["degenerate"] and "source" in res.info["degenerate"]


def test_point_arrays_register_and_merge(clouds):
    target, _, _ = clouds
    src, T = _moved(target[::4][:60])  # a moved subset: the pose is known
    res = splatreg.register(target, src, max_iters=ITERS)  # plain (N, 3) arrays
    assert isinstance(res, RegisterResult) and "degenerate" not in res.info
    inv = np.linalg.inv(T)
    np.testing.assert_allclose(res.T, inv, atol=5e-3)
    fused = splatreg.merge([target, src], transform="se3", init=None, max_iters=ITERS)
    assert isinstance(fused, splatreg.Gaussians) and len(fused) <= len(target) + len(src)
    g = splatreg.core.validation.points_as_gaussians(target)
    s = np.asarray(g.scales)
    assert np.all(s == s[0, 0]) and s[0, 0] > 0  # isotropic, one radius from the spacing
    as32 = splatreg.core.validation.points_as_gaussians(target.astype(np.float64), dtype=np.float32)
    assert as32.means.dtype == np.float32 and as32.scales.dtype == np.float32
    with pytest.raises(ValueError, match=r"source: expected .*\(N, 3\) point array.*\(200, 2\)"):
        splatreg.register(target, target[:, :2], max_iters=ITERS)


def test_degenerate_reason_checks_geometry_and_the_normal_matrix():
    rng = np.random.default_rng(0)
    good = rng.normal(size=(50, 3))
    assert geometry_degeneracy(good, "x") is None
    plane = good * [1.0, 1.0, 0.0]  # planar points still fix a rigid pose
    assert geometry_degeneracy(plane, "x") is None
    line = np.outer(np.linspace(0, 1, 20), [1.0, 2.0, 3.0]) + 1e3  # far from the origin
    assert "collinear" in geometry_degeneracy(line, "x")
    assert "coincide" in geometry_degeneracy(np.full((5, 3), 7.0, np.float32), "x")
    g = splatreg.core.validation.points_as_gaussians(good)
    info = {"information": np.zeros((6, 6)), "covariance": None}
    assert "rank-deficient" in degenerate_reason(g, g, info)
    ok = RegisterResult(np.eye(4), 1.0, True, {"information": np.eye(6), "covariance": np.eye(6)})
    assert flag_degenerate(ok, g, g) is ok
    bad = flag_degenerate(RegisterResult(np.eye(4), 1.0, True, info), g, g)
    assert bad.converged is False and "rank-deficient" in bad.info["degenerate"]


# --------------------------------------------------------------------------- CLI


def test_cli_error_is_a_line_of_its_own(tmp_path, capsys):
    from splatreg.cli import main

    missing = tmp_path / "missing.ply"
    rc = main(["align", str(missing), str(missing), "-o", str(tmp_path / "out.ply")])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.splitlines()
    assert lines[-1].startswith("splatreg: error: ") and "missing.ply" in lines[-1]
    assert lines[-2].startswith("loading ") and lines[-2].endswith(" failed")
    assert all("splatreg: error" not in ln for ln in lines[:-1])


def test_progress_notes_and_failures_end_the_open_line():
    import io

    from splatreg.cli.commands import Progress

    buf = io.StringIO()
    prog = Progress(stream=buf)
    with prog.stage("registering"):
        prog.note("  registered b.ply (1/1)")
    with pytest.raises(ValueError):
        with prog.stage("writing out.ply"):
            raise ValueError("boom")
    lines = buf.getvalue().splitlines()
    assert lines[0] == "registering ..." and lines[1] == "  registered b.ply (1/1)"
    assert lines[2].startswith("registering done (") and lines[3] == "writing out.ply ... failed"
    assert buf.getvalue().endswith("\n")
