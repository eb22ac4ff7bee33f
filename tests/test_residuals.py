"""Residuals: Jacobians vs finite differences (float64), values, masks, rejection, config errors."""
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from splatreg import synthetic
from splatreg.core import lie
from splatreg.quality import QualityConfig
from splatreg.residuals import ICP, SDF, Cauchy, Huber, Prior, Residual, Truncated
from splatreg.residuals.base import (
    rows_jit, map_rows, plane_jacobian, point_jacobian, prepare_state, resolve_robust,
    sample_rows,
)
from splatreg.testing import assert_residual_jacobian

XI7 = np.array([0.01, -0.02, 0.015, 0.03, -0.02, 0.01, 0.02])
T_SIM = lie.sim3_exp(jnp.asarray(XI7))
T_SE = lie.se3_exp(jnp.asarray(XI7[:6]))
Q = QualityConfig()


@pytest.fixture(scope="module")
def pair():
    target = synthetic.asymmetric_object(600, seed=0, dtype=np.float64)
    source = synthetic.asymmetric_object(250, seed=1, dtype=np.float64)
    return target, source


class Corr(Residual):
    """Known correspondences ``T p_i - y_i`` (autodiff Jacobian)."""

    p: Any = None
    y: Any = None

    def residual(self, T, target, source):
        return lie.act(T, self.p) - self.y

    def dim(self):
        return 3


class CorrJ(Corr):
    """The same with an analytic Jacobian, optionally corrupted on the first ``bad`` rows."""

    bad: int = 0

    def jacobian(self, T, target, source):
        J = point_jacobian(T[:3, :3], jnp.asarray(self.p), 7)
        return J.at[: self.bad].multiply(-1.0)


def _rows(res, state, T=None):
    """Rows through the same compiled function the residual's own ``residual`` uses."""
    return rows_jit(res, jnp.eye(4) if T is None else T, state)


def _corr(n=100, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    return p, rng.normal(size=(n, 3))


# --------------------------------------------------------------------------- Jacobians


@pytest.mark.parametrize("res, transform", [
    pytest.param(ICP(), "sim3", marks=pytest.mark.slow),
    (ICP(point_to_plane=True), "se3"),
    (SDF(), "sim3"),
    pytest.param(SDF(trunc_sigmas=3.0), "se3", marks=pytest.mark.slow),
    (SDF(trunc_sigmas=3.0, knn=16, neighbours="graph"), "se3"),
])
def test_builtin_jacobians_match_finite_differences(pair, res, transform):
    target, source = pair
    T = T_SIM if transform == "sim3" else T_SE
    err = assert_residual_jacobian(res, T, target, source, transform=transform)
    assert err < 1e-4


def test_prior_and_autodiff_jacobians_match_finite_differences():
    T0 = lie.se3_exp(jnp.asarray([0.3, -0.2, 0.1, 0.4, -0.5, 0.6]))
    prior = Prior(T0=T0, sigmas=[0.5, 1.0, 2.0, 0.1, 0.2, 0.3, 0.05])
    assert assert_residual_jacobian(prior, T_SIM, None, None, transform="sim3") < 1e-6
    p, y = _corr()
    assert assert_residual_jacobian(Corr(p=p, y=y), T_SE, None, None, transform="se3") < 1e-6


def test_wrong_jacobian_is_caught_and_mismatch_fraction_honoured():
    p, y = _corr(100)
    assert assert_residual_jacobian(CorrJ(p=p, y=y), T_SIM, None, None, transform="sim3") < 1e-6
    with pytest.raises(AssertionError, match="Jacobian mismatch"):
        assert_residual_jacobian(CorrJ(p=p, y=y, bad=100), T_SIM, None, None)
    one_bad = CorrJ(p=p, y=y, bad=1)  # 1 % of rows wrong
    assert assert_residual_jacobian(one_bad, T_SE, None, None, max_mismatch=0.02) > 1e-2
    with pytest.raises(AssertionError):
        assert_residual_jacobian(one_bad, T_SE, None, None, max_mismatch=0.0)
    with pytest.raises(ValueError, match="max_mismatch"):
        assert_residual_jacobian(one_bad, T_SE, None, None, max_mismatch=1.5)


def test_closed_form_blocks_match_autodiff():
    p = jnp.asarray(np.random.default_rng(1).normal(size=(20, 3)))
    nrm = jnp.asarray(np.random.default_rng(2).normal(size=(20, 3)))
    # (the Sim(3) column is covered by the ICP / SDF finite-difference checks above)
    auto = jax.jit(jax.jacfwd(lambda d: lie.act(lie.retract(T_SE, d), p)))(jnp.zeros(6))
    np.testing.assert_allclose(point_jacobian(T_SE[:3, :3], p, 6), auto, atol=1e-12)
    plane = jnp.einsum("ni,nij->nj", nrm, auto)[:, None]
    np.testing.assert_allclose(plane_jacobian(T_SE[:3, :3], p, nrm, 6), plane, atol=1e-12)


# --------------------------------------------------------------------------- ICP behaviour


# ICP cases share the fixture's shapes (600 target, 250 source rows): one compiled program each


def test_icp_shapes_and_zero_at_the_exact_pose(pair):
    target, _ = pair
    tgt = np.asarray(target.means)
    src = np.asarray(lie.act(lie.inverse(T_SE), jnp.asarray(tgt[:250])))
    for ptp, dim in ((False, 3), (True, 1)):
        res = ICP(point_to_plane=ptp)
        r = res.residual(T_SE, tgt, src)
        assert r.shape == (250, dim) and res.dim() == dim
        assert float(jnp.max(jnp.abs(r))) < 1e-10
    assert res.jacobian(T_SE, tgt, src).shape == (250, 1, 6)


def test_icp_rejection_trim_floor_and_overlap(pair):
    target, _ = pair
    tgt = np.asarray(target.means)
    src = tgt[:250].copy()
    src[:50] += np.array([10.0, 0, 0])  # far from the target
    src[50:150] += np.array([0.0, 0.0, 0.01])  # slightly off: the worse half of the close ones
    res = ICP(max_correspondence_distance=0.5, trim=0.5)
    st = prepare_state(res, tgt, src, quality=Q, transform="se3")
    rows = _rows(res, st)
    keep = np.asarray(rows.mask)
    assert int(rows.n_floor) == 50 and float(rows.floor_value) == 0.5  # beyond the cap
    assert int(rows.stats["n_inliers"]) == 100 and keep.sum() == 100  # half of the other 200
    assert not keep[:150].any() and keep[150:].all()  # the farthest are what gets trimmed
    assert abs(float(rows.stats["overlap"]) - 0.8) < 1e-12
    assert float(rows.stats["rmse"]) < 1e-12  # the kept pairs are exact
    assert np.all(np.asarray(res.residual(jnp.eye(4), tgt, src))[:150] == 0)


def test_icp_padded_target_rows_never_win(pair):
    target, _ = pair
    tgt = np.asarray(target.means)
    src = tgt[:250] + 0.01
    padded = np.concatenate([tgt, src])  # padding exactly on the queries
    mask = np.r_[np.ones(len(tgt), bool), np.zeros(len(src), bool)]
    res = ICP()
    a = _rows(res, prepare_state(res, tgt, src, quality=Q, transform="se3"))
    b = _rows(res, prepare_state(res, padded, src, quality=Q, transform="se3", target_mask=mask))
    np.testing.assert_allclose(a.r, b.r, atol=1e-12)
    assert float(jnp.min(jnp.abs(b.r))) < 0.02 and float(jnp.max(jnp.abs(b.r))) > 0


def test_sample_rows_is_deterministic_and_skips_padding():
    pts = jnp.arange(300.0).reshape(100, 3)
    mask = jnp.arange(100) < 60
    a, ma = sample_rows(pts, mask, 40)
    b, mb = sample_rows(pts, mask, 40)
    np.testing.assert_array_equal(a, b)
    assert bool(jnp.all(ma)) and bool(jnp.all(a[:, 0] < 180))
    assert len(np.unique(np.asarray(a[:, 0]))) == 40
    full, mf = sample_rows(pts, mask, None)
    assert full.shape == (100, 3) and int(mf.sum()) == 60


def test_map_rows_blocks_are_lossless():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(103, 3)))
    fn = lambda a: (a * 2.0, jnp.sum(a, -1))  # noqa: E731
    one, blocks = fn(x), map_rows(fn, (x,), 16)
    for u, v in zip(one, blocks):
        np.testing.assert_allclose(u, v)


# --------------------------------------------------------------------------- SDF and Prior


def test_sdf_is_signed_distance_near_the_surface():
    shape = synthetic.get_shape("asymmetric")
    surf = synthetic.sample_surface(shape, 3000, seed=0)
    target = synthetic.splat_from_surface(surf, seed=0, dtype=np.float64)
    probe = synthetic.sample_surface(shape, 200, seed=5)
    h = 0.01
    res = SDF()
    out = res.residual(jnp.eye(4), target, probe.points + h * probe.normals)
    inn = res.residual(jnp.eye(4), target, probe.points - h * probe.normals)
    assert out.shape == (200, 1)
    assert abs(float(jnp.median(out)) - h) < 0.4 * h
    assert abs(float(jnp.median(inn)) + h) < 0.4 * h


def test_sdf_graph_neighbours_match_the_exact_top_k_on_the_surface():
    # on the surface a query's k nearest anchors are (nearly) its nearest anchor's k-NN list:
    # the graph field agrees with the exact index field there, and is still a signed distance
    shape = synthetic.get_shape("asymmetric")
    surf = synthetic.sample_surface(shape, 3000, seed=0)
    target = synthetic.splat_from_surface(surf, seed=0, dtype=np.float64)
    probe = synthetic.sample_surface(shape, 200, seed=5)
    exact = SDF(trunc_sigmas=3.0, knn=16)
    graph = SDF(trunc_sigmas=3.0, knn=16, neighbours="graph")
    on = probe.points + 1e-4 * probe.normals
    a, b = exact.residual(jnp.eye(4), target, on), graph.residual(jnp.eye(4), target, on)
    sigma = float(prepare_state(exact, target, on, quality=Q, transform="se3").sigma)
    assert float(jnp.median(jnp.abs(a - b))) < 0.02 * sigma  # rim anchors differ (~0.6 %)
    h = 0.01
    out = graph.residual(jnp.eye(4), target, probe.points + h * probe.normals)
    assert abs(float(jnp.median(out)) - h) < 0.4 * h


def test_prepared_target_work_is_shared_between_terms(pair):
    from splatreg.residuals.target import PreparedTarget
    from splatreg.solvers import prepare_objective
    from splatreg.solvers.base import target_needs

    target, source = pair
    res = [ICP(point_to_plane=True), SDF(trunc_sigmas=3.0, neighbours="graph")]
    obj, q = prepare_objective(res, target, source)
    assert obj.states[0].index is obj.states[1].index  # one index, built once
    assert obj.states[0].hop is obj.states[1].hop  # one hop graph
    assert obj.states[0].source_points is obj.states[1].source_points  # one sample
    assert [s.members for s in obj.searches] == [(0, 1)]  # one shared correspondence search
    # a target prepared ahead (a Tracker's, a prefetch's) is what every term reads
    prepared = splatreg_prepare(target, target_needs(res, q))
    assert isinstance(prepared, PreparedTarget)
    again, _ = prepare_objective(res, target, source, prepared_target=prepared)
    third, _ = prepare_objective(res, target, source, prepared_target=prepared)
    assert again.states[0].index is prepared.index is third.states[1].index
    assert third.states[1].graph is again.states[1].graph
    np.testing.assert_array_equal(np.asarray(obj.states[0].target_normals),
                                  np.asarray(third.states[0].target_normals))
    # one prepared for less than the residuals read is refused, naming what is missing
    with pytest.raises(ValueError, match="prepared_target"):
        prepare_objective(res, target, source,
                          prepared_target=splatreg_prepare(target, target_needs([ICP()], q)))


def test_a_user_term_sees_the_prepared_target_the_builtins_see(pair):
    from splatreg.solvers import prepare_objective

    seen = []

    class Spy(Residual):
        def residual(self, T, target, source):
            return jnp.zeros((1, 1))

        def dim(self):
            return 1

        def prepare(self, target, source, *, quality, transform, source_mask=None):
            seen.append(target)
            return super().prepare(target, source, quality=quality, transform=transform)

    target, source = pair
    obj, _ = prepare_objective([ICP(), Spy()], target, source)
    assert seen[0].index is obj.states[0].index and seen[0].target is target
    assert obj.states[1].target is target  # the default state hands residual() the target


def splatreg_prepare(target, needs):
    from splatreg.residuals.target import prepare_target

    return prepare_target(target, needs)


def test_prior_value_is_the_scaled_tangent():
    T0 = lie.se3_exp(jnp.asarray([0.3, -0.2, 0.1, 0.4, -0.5, 0.6]))
    sig = np.array([0.5, 1.0, 2.0, 0.1, 0.2, 0.3, 0.05])
    prior = Prior(T0=T0, sigmas=sig)
    assert prior.dim() == 7
    np.testing.assert_allclose(prior.residual(T0, None, None), 0, atol=1e-12)
    np.testing.assert_allclose(prior.residual(T0 @ lie.sim3_exp(jnp.asarray(XI7)), None, None),
                               XI7 / sig, atol=1e-10)
    st = prepare_state(prior, None, None, quality=Q, transform="se3")
    se = T0 @ lie.se3_exp(jnp.asarray(XI7[:6]))
    np.testing.assert_allclose(_rows(prior, st, se).r[0], np.r_[XI7[:6], 0] / sig, atol=1e-10)
    assert np.all(Prior(sigmas=[1, 2, 3, 4, 5, 6]).sigmas == [1, 2, 3, 4, 5, 6, 1])


# --------------------------------------------------------------------------- robust kernels


def test_robust_kernels_values_and_resolution():
    e = jnp.asarray([0.0, 0.5, 2.0, 10.0])
    h = Huber(1.0)
    np.testing.assert_allclose(h.rho(e, 1.0), [0, 0.125, 1.5, 9.5])
    np.testing.assert_allclose(h.irls_weight(e, 1.0), [1, 1, 0.5, 0.1])
    c = Cauchy(1.0)
    np.testing.assert_allclose(c.irls_weight(e, 1.0), 1 / (1 + e**2))
    np.testing.assert_allclose(c.rho(e, 1.0), 0.5 * np.log1p(np.asarray(e) ** 2))
    assert resolve_robust(None) is None and resolve_robust("none") is None
    assert isinstance(resolve_robust("Huber"), Huber) and resolve_robust("huber").scale is None
    assert resolve_robust(("cauchy", 0.3)).scale == 0.3
    assert resolve_robust(h) is h
    for bad in ("l1", ("huber",), 3):
        with pytest.raises(ValueError, match="robust"):
            resolve_robust(bad)
    with pytest.raises(ValueError, match="scale"):
        Huber(-1.0)


def test_truncated_kernel_cuts_by_the_gate_and_resolves():
    e = jnp.asarray([0.0, 0.5, 2.0, 10.0])
    gate = jnp.asarray([0.1, 3.0, 2.0, 0.2])  # correspondence distances (point-to-plane rows)
    t = Truncated(1.0)
    np.testing.assert_allclose(t.rho(e, 1.0), [0, 0.125, 0.5, 0.5])
    np.testing.assert_allclose(t.row_cost(e, gate, 1.0), [0, 0.5, 0.5, 50.0])
    np.testing.assert_allclose(t.row_weight(e, gate, 1.0), [1, 0, 0, 1])
    np.testing.assert_allclose(Huber(1.0).row_cost(e, gate, 1.0), Huber(1.0).rho(e, 1.0))
    assert isinstance(resolve_robust("truncated"), Truncated)
    assert resolve_robust("truncated").scale is None
    assert resolve_robust(("truncated", 2.0)).scale == 2.0
    with pytest.raises(ValueError, match="truncated"):
        resolve_robust("trimmed")


def _tricp_brute(d, lo):
    """The trimmed-ICP choice by enumeration: the k-th smallest distance minimising
    mean(d_(1..k)^2) / (k / n)^3 over k >= lo n."""
    d = np.sort(d)
    n = len(d)
    best = min((np.mean(d[:k] ** 2) / (k / n) ** 3, k) for k in range(1, n + 1) if k / n >= lo)
    return d[best[1] - 1], best[1] / n


def test_truncated_adaptive_scale_is_the_trimmed_icp_overlap(rng):
    inl = np.abs(rng.normal(0, 0.01, 600))
    far = rng.uniform(0.5, 2.0, 400)  # rows the other cloud never saw
    d = rng.permutation(np.concatenate([inl, far]))
    mask = np.ones(len(d), bool)
    mask[:50] = False  # masked rows are not counted
    s = float(Truncated().adaptive_scale(jnp.asarray(d), jnp.asarray(d), jnp.asarray(mask)))
    s_ref, kept = _tricp_brute(d[mask], 0.2)
    np.testing.assert_allclose(s, s_ref, rtol=1e-6)
    assert 0.01 < s < 0.5 and 0.45 < kept <= 0.64, (s, kept)  # ~1.6 sigma of the inliers
    one = np.abs(rng.normal(0, 1.0, 1000))  # one distribution: (nearly) all of it is kept
    s1 = float(Truncated().adaptive_scale(jnp.asarray(one), jnp.asarray(one), jnp.ones(1000, bool)))
    assert np.mean(one <= s1) > 0.8
    s2 = float(Truncated(min_overlap=0.9).adaptive_scale(jnp.asarray(d), jnp.asarray(d),
                                                          jnp.asarray(mask)))
    assert np.mean(d[mask] <= s2) >= 0.9


# --------------------------------------------------------------------------- config errors


@pytest.mark.parametrize("make, match", [
    (lambda: ICP(trim=0.0), "ICP.trim"),
    (lambda: ICP(trim=1.5), "ICP.trim"),
    (lambda: ICP(max_correspondence_distance=-1.0), "max_correspondence_distance"),
    (lambda: ICP(n_points=0), "ICP.n_points"),
    (lambda: ICP(knn=2), "ICP.knn"),
    (lambda: ICP(weight=-1.0), "weight"),
    (lambda: ICP(robust="l2"), "robust"),
    (lambda: SDF(sigma=0.0), "SDF.sigma"),
    (lambda: SDF(sigma="big"), "SDF.sigma"),
    (lambda: SDF(trunc_sigmas=-2), "trunc_sigmas"),
    (lambda: SDF(trunc_sigmas=3.0, neighbours="kd"), "SDF.neighbours"),
    (lambda: SDF(neighbours="graph"), "trunc_sigmas"),
    (lambda: Prior(sigmas=0.0), "sigmas"),
    (lambda: Prior(sigmas=[1.0, 2.0]), "sigmas"),
    (lambda: Prior(T0=np.eye(3)), "T0"),
    (lambda: Prior(T0=np.full((4, 4), np.nan)), "T0"),
])
def test_bad_configs_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_base_is_abstract_and_requirements_are_checked(pair):
    target, source = pair
    with pytest.raises(TypeError):
        Residual()
    assert SDF().requires() >= {"target_gaussians", "source_points"}
    assert "target_gaussians" not in SDF(sigma=0.1).requires()
    with pytest.raises(ValueError, match="sigma="):
        SDF().residual(jnp.eye(4), np.asarray(target.means), source)
    p, y = _corr(10)

    class WrongShape(Corr):
        def jacobian(self, T, target, source):
            return jnp.zeros((10, 3, 5))

    with pytest.raises(ValueError, match="jacobian"):
        WrongShape(p=p, y=y).linearize(T_SE, prepare_state(
            WrongShape(p=p, y=y), None, None, quality=Q, transform="se3"), "se3")


def test_an_explicit_residual_list_is_honoured_unchanged():
    """quality fills only the default set's n_points: an explicit ICP() / SDF() with
    n_points=None reads every source row, whatever the preset."""
    from splatreg.api import default_residuals
    from splatreg.quality import resolve_quality
    from splatreg.solvers import prepare_objective

    target = synthetic.asymmetric_object(600, seed=0, dtype=np.float32)
    source = synthetic.asymmetric_object(6000, seed=1, dtype=np.float32)
    q = resolve_quality("low", target_anchors=600, source_anchors=6000)
    assert q.n_points is not None and q.n_points < 6000
    obj, _ = prepare_objective([ICP(), SDF(trunc_sigmas=3.0)], target, source, quality=q)
    assert [int(st.source_points.shape[0]) for st in obj.states] == [6000, 6000]
    dflt, _ = prepare_objective(default_residuals(target, q), target, source, quality=q)
    assert [int(st.source_points.shape[0]) for st in dflt.states] == [q.n_points]
    capped, _ = prepare_objective([ICP(n_points=1000)], target, source, quality=q)
    assert int(capped.states[0].source_points.shape[0]) == 1000
