"""The solve layer: builtin LM (known optima, robust kernels, stop reasons, covariance, jit ==
eager, vmap == loop), the optimistix / jaxopt backends, and input errors."""
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from splatreg import synthetic
from splatreg.core import lie
from splatreg.residuals import ICP, Prior, Residual
from splatreg.residuals.base import point_jacobian
from splatreg.solvers import (
    CONVERGED_REASONS, STOP_REASONS, Solver, UnsupportedBackendError, lm_params,
    lm_solve, prepare_objective, run_lm, solve,
)

pose_error = synthetic.pose_error
XI = np.array([0.3, -0.2, 0.25, 0.35, -0.3, 0.4])


class Corr(Residual):
    """Known correspondences ``T p_i - y_i`` (autodiff Jacobian)."""

    p: Any = None
    y: Any = None

    def residual(self, T, target, source):
        return lie.act(T, self.p) - self.y

    def dim(self):
        return 3


class UphillJ(Corr):
    """A deliberately wrong (negated) analytic Jacobian: every LM step goes uphill."""

    def jacobian(self, T, target, source):
        return -point_jacobian(T[:3, :3], jnp.asarray(self.p), 7)


N = 100  # one Corr problem size throughout: tests share compiled programs


def _problem(n=N, xi=XI, scale=1.0, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    T = np.array(lie.se3_exp(jnp.asarray(xi)))
    T[:3, :3] *= scale
    return p, np.asarray(lie.act(jnp.asarray(T), jnp.asarray(p))), T


# --------------------------------------------------------------------------- known optima


@pytest.mark.parametrize("transform, scale", [("se3", 1.0), ("sim3", 1.3)])
def test_exact_correspondences_recover_the_transform(transform, scale):
    p, y, T_gt = _problem(scale=scale)
    T, info = run_lm([Corr(p=p, y=y)], None, None, transform=transform)
    err = pose_error(T, T_gt)
    assert err["rot_deg"] < 1e-7 and err["trans"] < 1e-9 and err["scale_err"] < 1e-9
    assert info["converged"] and info["stop_reason"] in CONVERGED_REASONS
    assert abs(info["scale"] - scale) < 1e-9
    hist = info["cost_history"]
    assert len(hist) == info["n_iters"] + 1 and np.all(np.diff(hist) <= 1e-12)
    assert info["cost"] < 1e-16 and info["backend"] == "builtin"
    for key in ("rmse", "overlap", "information", "covariance", "residuals", "timings",
                "quality", "n_accepted", "damping"):
        assert key in info
    assert info["information"].shape == ((7, 7) if transform == "sim3" else (6, 6))


@pytest.fixture(scope="module")
def icp_pair():
    """Target (1500 anchors), a source of 750 rows + 64 far padding rows, and the truth."""
    g = synthetic.asymmetric_object(1500, seed=0)
    T_gt = synthetic.make_transform_gt(synthetic.rotation_matrix([1, 2, 3], 10.0),
                                       [0.05, -0.02, 0.03])
    mask = np.r_[np.ones(750, bool), np.zeros(64, bool)]
    return np.asarray(g.means), T_gt, mask


def _source(points, T_gt):
    src = np.asarray(lie.act(jnp.asarray(np.linalg.inv(T_gt), jnp.float32), points))
    garbage = np.full((64, 3), 5.0, np.float32)  # far rows that would bias the fit if used
    return np.concatenate([src, garbage])


@pytest.mark.parametrize("ptp", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_icp_recovers_a_known_transform_and_ignores_padding(icp_pair, ptp):
    tgt, T_gt, mask = icp_pair
    src = _source(tgt[::2], T_gt)
    T, info = run_lm([ICP(point_to_plane=ptp)], tgt, src, source_mask=mask)
    err = pose_error(np.asarray(T, np.float64), T_gt)
    assert T.dtype == jnp.float32
    assert err["rot_deg"] < 1e-3 and err["trans"] < 1e-4, (err, info["stop_reason"])
    assert info["converged"] and info["rmse"] < 1e-4 and info["overlap"] == 1.0
    assert info["residuals"][0]["n_valid"] == 750
    assert info["covariance"] is not None


# --------------------------------------------------------------------------- robust kernels


def test_robust_kernels_reduce_outlier_influence():
    p, y, T_gt = _problem(seed=1)
    y = y.copy()
    y[:20] += np.random.default_rng(2).normal(scale=3.0, size=(20, 3))  # 20 % gross outliers
    errs = {}
    for robust in (None, "huber", "cauchy"):
        T, info = run_lm([Corr(p=p, y=y, robust=robust)], None, None)
        errs[robust] = pose_error(T, T_gt)["rot_deg"]
    assert errs[None] > 1.0
    assert errs["huber"] < 0.3 * errs[None]
    assert errs["cauchy"] < 0.05 * errs[None]


# --------------------------------------------------------------------------- compiled core


def _objective(seed=3):
    p, y, T_gt = _problem(seed=seed)
    obj, _ = prepare_objective([Corr(p=p, y=y)], None, None)
    return obj, T_gt


@pytest.mark.slow
def test_jit_equals_eager():
    obj, _ = _objective()
    params = lm_params(jnp.float64)
    jitted = eqx.filter_jit(lm_solve)(obj, jnp.eye(4), params, max_iters=20)
    with jax.disable_jit():
        eager = lm_solve(obj, jnp.eye(4), params, max_iters=20)
    np.testing.assert_allclose(jitted.T, eager.T, atol=1e-12)
    assert int(jitted.n_iters) == int(eager.n_iters) and int(jitted.reason) == int(eager.reason)


def test_vmap_equals_loop():
    obj, _ = _objective()
    p, y = obj.residuals[0].p, obj.residuals[0].y
    T0s = jnp.stack([lie.se3_exp(jnp.asarray(XI * k)) for k in (0.0, 0.5, 1.5)])
    params = lm_params(jnp.float64)
    batched = eqx.filter_vmap(lambda t: lm_solve(obj, t, params, max_iters=50))(T0s)
    for k in range(3):
        T, info = run_lm([Corr(p=p, y=y)], None, None, T0s[k])
        np.testing.assert_allclose(batched.T[k], T, atol=1e-10)
        assert int(batched.n_iters[k]) == info["n_iters"]
        assert STOP_REASONS[int(batched.reason[k])] == info["stop_reason"]


def test_stop_reasons():
    p, y, T_gt = _problem(seed=4)
    res = [Corr(p=p, y=y)]
    _, info = run_lm(res, None, None, max_iters=1)
    assert info["stop_reason"] == "max_iters" and info["n_iters"] == 1 and not info["converged"]
    assert len(info["cost_history"]) == 2
    T, info = run_lm(res, None, None, T_gt)  # already exact: zero gradient
    assert info["stop_reason"] == "converged_gradient" and info["n_iters"] == 0
    y_nan = y.copy()
    y_nan[0, 0] = np.nan
    T, info = run_lm([Corr(p=p, y=y_nan)], None, None)
    assert info["stop_reason"] == "nonfinite" and not info["converged"]
    np.testing.assert_array_equal(T, np.eye(4))
    T, info = run_lm([UphillJ(p=p, y=y)], None, None, xtol=0.0)
    assert info["stop_reason"] == "stalled" and info["n_accepted"] == 0
    assert set(STOP_REASONS) >= CONVERGED_REASONS


def test_covariance_none_when_singular_and_inverse_otherwise():
    xs = np.linspace(-1, 1, 30)
    plane = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    tgt = np.c_[plane, np.zeros(len(plane))]
    src = tgt[::3] + np.array([0.01, 0.02, 0.05])
    T, info = run_lm([ICP(point_to_plane=True)], tgt, src)
    assert info["covariance"] is None  # in-plane translation and yaw are unconstrained
    ev = np.linalg.eigvalsh(info["information"])
    assert np.sum(ev > 1e-6 * ev[-1]) == 3
    assert abs(float(T[2, 3]) + 0.05) < 1e-5  # the constrained offset is still solved
    p, y, _ = _problem(seed=5)
    _, info = run_lm([Corr(p=p, y=y)], None, None)
    cov, H = info["covariance"], info["information"]
    np.testing.assert_allclose(cov @ H, np.eye(6), atol=1e-8)
    np.testing.assert_allclose(cov, cov.T, atol=1e-12)


# --------------------------------------------------------------------------- terms and pieces


def test_prior_weights_breakdown_and_custom_solver():
    p, y, T_gt = _problem(seed=6)
    T_prior = lie.se3_exp(jnp.asarray(XI * 0.5))
    strong = [Corr(p=p, y=y), Prior(T0=T_prior, sigmas=1e-4)]
    T, info = run_lm(strong, None, None)
    assert pose_error(T, T_prior)["rot_deg"] < 0.05
    costs = [rec["cost"] for rec in info["residuals"]]
    assert [rec["type"] for rec in info["residuals"]] == ["Corr", "Prior"]
    assert abs(sum(costs) - info["cost"]) < 1e-9 * max(1.0, info["cost"])
    off = [Corr(p=p, y=y), Prior(T0=T_prior, sigmas=1e-4, weight=0.0)]
    T, info = run_lm(off, None, None)  # weights are traced: same program, prior switched off
    assert pose_error(T, T_gt)["rot_deg"] < 1e-7

    class Cholesky(Solver):
        def solve(self, problem):
            A = problem.H + jnp.diag(problem.damping * problem.D)
            return -jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A), problem.g)

    T1, _ = run_lm([Corr(p=p, y=y)], None, None, solver=Cholesky())
    T2, _ = run_lm([Corr(p=p, y=y)], None, None)  # the default DenseSolver
    np.testing.assert_allclose(T1, T2, atol=1e-10)


# --------------------------------------------------------------------------- backends


def test_backends_solve_the_same_tangent_problem():
    p, y, T_gt = _problem(seed=7)
    y = y + np.random.default_rng(8).normal(scale=0.05, size=y.shape)  # a non-zero optimum
    out = {}
    for be in ("builtin", "optimistix", "jaxopt"):
        T, info = solve([Corr(p=p, y=y)], None, None, backend=be)
        out[be] = np.asarray(T)
        assert info["backend"] == be and info["converged"], (be, info["stop_reason"])
        assert info["covariance"] is not None and len(info["cost_history"]) >= 2
    for be in ("optimistix", "jaxopt"):
        assert pose_error(out[be], out["builtin"])["rot_deg"] < 1e-6
        assert pose_error(out[be], out["builtin"])["trans"] < 1e-7
    assert info["cost"] > 1e-2 and pose_error(out["builtin"], T_gt)["rot_deg"] > 1e-3


@pytest.mark.slow
def test_backends_recover_the_builtin_icp_pose(icp_pair):
    tgt, T_gt, mask = icp_pair
    other = synthetic.asymmetric_object(750, seed=1)  # an independent sampling of the surface
    src = _source(np.asarray(other.means), T_gt)
    out = {}
    for be in ("builtin", "optimistix", "jaxopt"):
        T, info = solve([ICP()], tgt, src, backend=be, source_mask=mask, max_iters=100)
        out[be] = np.asarray(T, np.float64)
        assert info["backend"] == be and info["converged"], (be, info["stop_reason"])
        assert info["rmse"] is not None and info["information"].shape == (6, 6)
    for be in ("optimistix", "jaxopt"):
        assert pose_error(out[be], out["builtin"])["rot_deg"] < 0.05
        assert pose_error(out[be], out["builtin"])["trans"] < 1e-3
    assert pose_error(out["builtin"], T_gt)["rot_deg"] < 2.0


@pytest.mark.parametrize("name", ["pypose", "theseus", "PyPose"])
def test_torch_backends_point_to_the_jax_engines(name):
    with pytest.raises(UnsupportedBackendError, match="'builtin'.*'optimistix'.*'jaxopt'") as e:
        solve([ICP()], np.zeros((4, 3)), np.zeros((4, 3)), backend=name)
    assert isinstance(e.value, ImportError) and isinstance(e.value, ValueError)


def test_gtsam_and_unknown_backends():
    with pytest.raises(NotImplementedError, match="factor Jacobians"):
        solve([ICP()], None, None, backend="gtsam")
    with pytest.raises(ValueError, match="valid choices are 'builtin', 'optimistix', 'jaxopt'"):
        solve([ICP()], None, None, backend="ceres")
    with pytest.raises(ValueError, match="backend"):
        solve([ICP()], None, None, backend=3)


# --------------------------------------------------------------------------- input errors


def test_bad_inputs_raise_before_solving():
    pts = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    cases = [
        (dict(residuals=[]), "empty"),
        (dict(residuals=[ICP(), "icp"]), r"residuals\[1\]"),
        (dict(residuals=None), "residuals"),
        (dict(transform="se2"), "transform"),
        (dict(T0=np.eye(3)), "T0"),
        (dict(T0=np.full((4, 4), np.nan)), "T0"),
        (dict(max_iters=-1), "max_iters"),
        (dict(quality="bogus"), "quality"),
        (dict(quality="balanced"), r"resolve a policy first.*resolve_quality\(.balanced."),
        (dict(source_mask=np.ones(5, bool)), "source_mask"),
        (dict(target=np.zeros((0, 3), np.float32)), "target points"),
        (dict(source=np.zeros((20, 2), np.float32)), "source points"),
    ]
    for kw, match in cases:
        args = dict(residuals=[ICP()], target=pts, source=pts)
        args.update(kw)
        with pytest.raises(ValueError, match=match):
            run_lm(args.pop("residuals"), args.pop("target"), args.pop("source"), **args)


def test_a_solve_that_ends_above_its_start_is_flagged_not_converged():
    """``start_cost`` is the start pose's cost under the final robust scales; a final cost
    above it (an adaptive scale that drifted) makes the solve not converged. (A real solve's
    start_cost is checked through register in test_register.)"""
    from splatreg.solvers.lm import LMResult, lm_info, worse_than_start

    target, source, _ = synthetic.make_pair("asymmetric", 200, rotation_deg=8.0, seed=3)
    objective, _ = prepare_objective([ICP()], target, source)
    eye, z = np.eye(6), np.zeros(1)
    res = LMResult(T=np.eye(4), cost=np.float32(2.0), cost_history=np.full(3, 2.0), n_iters=2,
                   n_accepted=2, reason=STOP_REASONS.index("converged_cost"), converged=True,
                   damping=1e-4, step_norm=1e-7, information=eye, covariance=eye,
                   covariance_ok=True, terms=np.float32([2.0]), n_valid=np.int32([200]),
                   stats=({"rmse": z[0], "overlap": 1.0, "n_inliers": 200.0},),
                   start_cost=np.float32(50.0))
    kw = dict(quality_label="full", timings={}, backend="builtin")
    info = lm_info(res, objective, **kw)
    assert info["start_cost"] == 50.0 and info["converged"] and not info["worse_than_start"]
    info = lm_info(res._replace(start_cost=np.float32(1.0)), objective, **kw)
    assert info["worse_than_start"] and not info["converged"]
    info = lm_info(res, objective, extra={"coarse_worse_than_start": True}, **kw)
    assert info["worse_than_start"] and not info["converged"]
    assert worse_than_start(1.02, 1.0) and not worse_than_start(1.005, 1.0)
    assert not worse_than_start(1.0, float("nan"))


def test_first_trip_and_start_cost_match_separate_evaluations():
    """The loop's first trip is the start pose's evaluation (``cost_history[0]``), and
    ``start_cost`` (re-assembled from the start's matches, no second search) equals an exact
    evaluation at the start under the final pose's robust scales; ``max_iters=0`` stops there."""
    from splatreg.residuals import Truncated
    from splatreg.solvers.base import evaluate

    target, source, T_gt = synthetic.make_pair("asymmetric", 2000, rotation_deg=6.0, seed=5)
    objective, _ = prepare_objective([ICP(point_to_plane=True, robust=Truncated())], target,
                                     source)
    T0 = jnp.eye(4, dtype=jnp.float32)
    run = eqx.filter_jit(lm_solve)
    res = run(objective, T0, None, max_iters=30)
    ev = eqx.filter_jit(evaluate)
    final = ev(objective, res.T)
    np.testing.assert_allclose(float(res.cost_history[0]), float(ev(objective, T0).cost),
                               rtol=1e-6)
    np.testing.assert_allclose(float(res.start_cost),
                               float(ev(objective, T0, final.scales).cost_ref), rtol=1e-6)
    assert float(res.start_cost) > 2 * float(res.cost)  # the solve moved from a worse start
    zero = run(objective, T0, None, max_iters=0)
    assert int(zero.n_iters) == 0 and STOP_REASONS[int(zero.reason)] == "max_iters"
    np.testing.assert_array_equal(np.asarray(zero.T), np.asarray(T0))
    assert float(zero.cost) == float(zero.cost_history[0]) == float(res.cost_history[0])


class _NoBound(ICP):
    """The default set's ICP without a search bound: every evaluation searches exactly."""

    def search_bound(self, state, scale, stats):
        return None


class _HalfBound(ICP):
    """A bound below the robust scale: no bounded evaluation certifies, so each one is
    searched again without the bound."""

    def search_bound(self, state, scale, stats):
        return 0.5 * scale


@pytest.fixture(scope="module")
def cropped_pair():
    """A partial overlap: the target loses the side of its points beyond x = 0.2 of its
    extent, so about a third of the source rows have no counterpart."""
    target, source, T_gt = synthetic.make_pair("asymmetric", 2000, rotation_deg=6.0,
                                               noise=0.001, seed=5)
    tp = np.asarray(target.means)
    lo, hi = tp[:, 0].min(), tp[:, 0].max()
    return tp[tp[:, 0] < lo + 0.6 * (hi - lo)], np.asarray(source.means), T_gt


def _truncated_objective(pair, cls=ICP):
    from splatreg.residuals import Truncated

    target, source, T_gt = pair
    objective, _ = prepare_objective([cls(point_to_plane=True, robust=Truncated())], target,
                                     source)
    return objective, jnp.asarray(T_gt, jnp.float32)


def test_a_bounded_evaluation_is_certified_and_exact(cropped_pair):
    """With the truncated ICP's search bound, rows certified beyond it keep a lower bound of
    their distance instead of being searched, and the assembled evaluation (weights, costs,
    the adaptive scale) equals the exact one; a bound below the scale is not certified."""
    from splatreg.residuals.base import SearchBound
    from splatreg.solvers.base import assemble, evaluate, search_bounds, shared_matches

    objective, T0 = _truncated_objective(cropped_pair)
    ev = eqx.filter_jit(evaluate)
    n = objective.states[0].source_points.shape[0]  # one signature: one compiled evaluation
    ev0 = ev(objective, T0, jnp.ones(1, jnp.float32), (jnp.full((n,), -1, jnp.int32),))
    T1 = lie.retract(T0, jnp.asarray([2e-3, -1e-3, 1e-3, 2e-3, 0.0, -1e-3], jnp.float32))

    @eqx.filter_jit
    def bounded(objective, factor):
        bounds = search_bounds(objective, ev0, T0, jnp.asarray(False))
        bounds = tuple(b._replace(distance=b.distance * factor) for b in bounds)
        m = shared_matches(objective, T1, ev0.warm, 1, bounds=bounds)
        return assemble(objective, T1, ev0.scales, m, bounds)

    got, exact = bounded(objective, 1.0), ev(objective, T1, ev0.scales, ev0.warm)
    assert bool(got.certified)
    for name in ("H", "g", "cost", "cost_ref", "scales"):
        np.testing.assert_allclose(np.asarray(getattr(got, name)),
                                   np.asarray(getattr(exact, name)), rtol=1e-6, err_msg=name)
    skipped = np.asarray(got.found[0]) < np.asarray(exact.found[0]) * (1 - 1e-6)
    assert skipped.mean() > 0.1  # the crop's rows off the target were not searched
    bound = float(search_bounds(objective, ev0, T0, False)[0].distance)
    assert bound >= 2 * float(ev0.scales[0])
    low = 0.5 * float(ev0.scales[0]) / bound
    assert not bool(bounded(objective, low).certified)
    assert isinstance(search_bounds(objective, ev0, T0, False)[0], SearchBound)


@pytest.mark.parametrize("cls", [_HalfBound, pytest.param(_NoBound, marks=pytest.mark.slow)])
def test_a_bounded_lm_solve_equals_the_exact_one(cropped_pair, cls):
    """The truncated ICP's bounded searches change the cost of a solve, not its answer: the
    pose, cost, iteration count and diagnostics equal those of a bound that never certifies
    (``_HalfBound``: every trial searched again without it, so every evaluation is exact) and
    of exact searches throughout (``_NoBound``, in the slow run: one more compile)."""
    run = eqx.filter_jit(lm_solve)
    objective, T_gt = _truncated_objective(cropped_pair)
    T0 = jnp.eye(4, dtype=jnp.float32)
    want = run(objective, T0, None, max_iters=30)
    got = run(_truncated_objective(cropped_pair, cls)[0], T0, None, max_iters=30)
    assert int(want.n_iters) > 5 and bool(want.converged)
    assert pose_error(np.asarray(want.T), np.asarray(T_gt))["rot_deg"] < 0.5
    np.testing.assert_array_equal(np.asarray(got.T), np.asarray(want.T))
    assert int(got.n_iters) == int(want.n_iters)
    for name in ("cost", "start_cost", "cost_history"):
        np.testing.assert_array_equal(np.asarray(getattr(got, name)),
                                      np.asarray(getattr(want, name)), err_msg=name)
    for key, v in want.stats[0].items():  # rmse / overlap read every distance: exact too
        assert float(got.stats[0][key]) == float(v), key


def test_after_a_rejection_the_damping_is_one_the_step_feels():
    """A rejected step raises the damping to at least a tenth of the smallest eigenvalue ``mu``
    of the Marquardt-scaled ``D^-1/2 H D^-1/2``: along that eigenvector the step then shrinks
    by ``mu / (mu + mu / 10)``, where a damping far below ``mu`` gives the same step again."""
    from splatreg.solvers.lm_trip import _damping_diag, _felt_damping

    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    A = Q @ np.diag([3e-3, 0.05, 0.4, 1.0, 2.0, 2.5]) @ Q.T
    s = np.diag(np.exp(rng.normal(size=6)))  # the problem's own units
    H = jnp.asarray(s @ A @ s / np.sqrt(np.outer(np.diag(A), np.diag(A))), jnp.float64)
    D = np.asarray(_damping_diag(H))
    Dh = np.sqrt(D)
    mu, V = np.linalg.eigh(np.asarray(H) / np.outer(Dh, Dh))
    g = Dh * V[:, 0]  # the gradient along the scaled problem's weakest direction

    def step(lam):
        return np.linalg.solve(np.asarray(H) + lam * np.diag(D), -g)

    lam = float(_felt_damping(H))
    np.testing.assert_allclose(lam, 0.1 * mu[0], rtol=1e-10)
    np.testing.assert_allclose(step(lam), step(0.0) / 1.1, rtol=1e-8)
    np.testing.assert_allclose(step(1e-6), step(0.0), rtol=1e-3)  # the old floor: no change
