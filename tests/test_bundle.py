"""splatreg.solvers.pose_graph (the compiled joint solve) and splatreg.pipelines.bundle (bundle_register,
pairwise_consistency): Jacobians vs finite differences, exact recovery, the robust gate, the
ring gate through register, return conventions, errors, and the Stanford bunny gate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation

from conftest import BUNNY, bunny_scan, bunny_vertices, require_data
from splatreg.solvers import pose_graph as pg
from splatreg.pipelines.bundle import (BundleResult, auto_pairs, bundle_register, chain_poses,
                             pairwise_consistency)
from splatreg.core import lie
from splatreg.core.types import Gaussians

# --------------------------------------------------------------------------- helpers


def _hat4(xi):
    """4x4 algebra element of an se(3) ``[v, w]`` / sim(3) ``[v, w, s]`` tangent."""
    M = np.zeros((4, 4))
    w = xi[3:6]
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    if len(xi) == 7:
        M[:3, :3] += xi[6] * np.eye(3)
    M[:3, 3] = xi[:3]
    return M


def _exp(xi):
    """Reference group exponential (matrix expm of the algebra element, NumPy / SciPy)."""
    return expm(_hat4(np.asarray(xi, np.float64)))


def _log(T, transform="se3"):
    """Reference logarithm of one or a stack of transforms (matrix logm, NumPy / SciPy)."""
    T = np.asarray(T, np.float64)
    if T.ndim == 3:
        return np.stack([_log(t, transform) for t in T])
    M = np.real(logm(T))
    A = M[:3, :3]
    w = 0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])
    out = [M[:3, 3], w] + ([np.array([np.trace(A) / 3])] if transform == "sim3" else [])
    return np.concatenate(out)


def _random_poses(rng, n, d=6, spread=1.0):
    P = [np.eye(4)]
    for _ in range(n - 1):
        xi = rng.normal(size=d) * spread
        if d == 7:
            xi[6] *= 0.3
        P.append(_exp(xi))
    return np.stack(P)


def _measure(P, edges, rng, noise, d=6):
    return np.stack([np.linalg.inv(P[i]) @ P[j] @ _exp(rng.normal(size=d) * noise)
                     for i, j in edges])


def _pose_dist(A, B, transform="se3"):
    """Max over poses of the tangent norm of ``A_k^-1 B_k``."""
    return float(np.linalg.norm(_log(np.linalg.inv(A) @ B, transform), axis=-1).max())


def _arrays(edges):
    return np.array([e[0] for e in edges]), np.array([e[1] for e in edges])


def _dummy_splats(n, m=20, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = rng.normal(size=(m, 3)).astype(np.float32)
        out.append(Gaussians(jnp.asarray(p), jnp.tile(jnp.asarray([1.0, 0, 0, 0], jnp.float32),
                                                      (m, 1)),
                             jnp.full((m, 3), 0.01, jnp.float32), jnp.zeros(m, jnp.float32)))
    return out


ALL_PAIRS6 = [(i, j) for i in range(6) for j in range(i + 1, 6)]
_RES = jax.jit(pg.edge_residuals, static_argnames=("transform",))


# --------------------------------------------------------------------------- kernel


@pytest.mark.slow  # the finite-difference test below covers the same Jacobian by default
def test_right_jacobian_inv_matches_autodiff_of_log():
    rng = np.random.default_rng(6)
    xi = rng.normal(size=(3, 6))
    xi[:, 3:6] *= (np.array([0.3, 1.0, 2.0]) / np.linalg.norm(xi[:, 3:6], axis=1))[:, None]

    @jax.jit
    @jax.vmap
    def both(x):
        E = lie.se3_exp(x)
        auto = jax.jacfwd(lambda y: lie.se3_log(E @ lie.se3_exp(y)))(jnp.zeros(6, x.dtype))
        return pg.right_jacobian_inv(lie.se3_log(E)), auto

    series, auto = both(jnp.asarray(xi))
    np.testing.assert_allclose(series, auto, atol=1e-10)


@pytest.mark.parametrize("transform,d", [("se3", 6),
                                         pytest.param("sim3", 7, marks=pytest.mark.slow)])
def test_edge_jacobians_match_finite_differences(transform, d):
    rng = np.random.default_rng(1)
    P = _random_poses(rng, 3, d, 0.7)
    edges = [(0, 1), (2, 1), (0, 2)]
    ei, ej = _arrays(edges)
    rel = jnp.asarray(_measure(P, edges, rng, 0.5, d))  # residual angles up to ~1 rad
    h = 1e-6
    # every pose perturbed along every tangent axis, both signs: (3 poses, d, 2) graphs at once
    D = np.zeros((3, d, 2, 3, d))
    for node in range(3):
        for c in range(d):
            D[node, c, 0, node, c], D[node, c, 1, node, c] = h, -h
    ex = lie.se3_exp if d == 6 else lie.sim3_exp

    @jax.jit
    def analytic_and_perturbed(P, dx):
        res = jax.vmap(lambda x: pg.edge_residuals(P @ ex(x), ei, ej, rel, transform))(dx)
        return pg.edge_jacobians(P, ei, ej, rel, transform), res

    (Ji, Jj), R = analytic_and_perturbed(jnp.asarray(P), jnp.asarray(D.reshape(-1, 3, d)))
    R = np.asarray(R).reshape(3, d, 2, 3, d)
    fd = (R[:, :, 0] - R[:, :, 1]) / (2 * h)  # (node, axis, edge, residual)
    for k, (i, j) in enumerate(edges):
        np.testing.assert_allclose(np.asarray(Ji[k]), fd[i, :, k].T, atol=2e-6)
        np.testing.assert_allclose(np.asarray(Jj[k]), fd[j, :, k].T, atol=2e-6)


def test_residual_convention_zero_on_consistent_graph_and_sign():
    rng = np.random.default_rng(2)
    P = _random_poses(rng, 4)
    edges = [(0, 1), (1, 2), (3, 2)]
    ei, ej = _arrays(edges)
    rel = _measure(P, edges, rng, 0.0)
    e = _RES(jnp.asarray(P), ei, ej, jnp.asarray(rel))
    np.testing.assert_allclose(e, 0.0, atol=1e-12)
    # moving T_j by Exp(d) changes e_ij by +d (to first order): e = Log(T_ij^-1 T_i^-1 T_j)
    d = np.array([1e-4, 0, 0, 0, 2e-4, 0])
    P2 = P.copy()
    P2[1] = P[1] @ _exp(d)
    e2 = np.asarray(_RES(jnp.asarray(P2), ei, ej, jnp.asarray(rel)))
    np.testing.assert_allclose(e2[0], d, atol=1e-7)


RING8 = auto_pairs(8) + [(k, (k + 3) % 8) for k in range(8)]  # 8 poses, 16 edges


@pytest.mark.parametrize("transform,d", [("se3", 6), ("sim3", 7)])
def test_solve_recovers_exact_poses_from_noiseless_edges(transform, d):
    rng = np.random.default_rng(3)
    P = _random_poses(rng, 8, d, 0.8)
    ei, ej = _arrays(RING8)
    rel = _measure(P, RING8, rng, 0.0, d)
    init = np.stack([P[0]] + [P[k] @ _exp(rng.normal(size=d) * 0.1) for k in range(1, 8)])
    sol = pg.solve_pose_graph(jnp.asarray(init), ei, ej, jnp.asarray(rel), transform=transform)
    assert bool(sol.converged) and int(sol.n_iters) < 30
    np.testing.assert_array_equal(np.asarray(sol.poses[0]), P[0])  # reference pinned exactly
    assert _pose_dist(np.asarray(sol.poses), P, transform) < 1e-9
    assert float(sol.cost) < 1e-18
    np.testing.assert_allclose(sol.residuals, 0.0, atol=1e-9)


def test_solve_float32_follows_dtype():
    rng = np.random.default_rng(4)
    P = _random_poses(rng, 8)
    ei, ej = _arrays(RING8)
    rel = _measure(P, RING8, rng, 0.01)
    sol32 = pg.solve_pose_graph(jnp.asarray(P, jnp.float32), ei, ej, jnp.asarray(rel, jnp.float32))
    sol64 = pg.solve_pose_graph(jnp.asarray(P), ei, ej, jnp.asarray(rel))
    assert sol32.poses.dtype == jnp.float32 and sol64.poses.dtype == jnp.float64
    assert bool(sol32.converged)  # the tolerance is floored at float32 rounding
    assert _pose_dist(np.asarray(sol32.poses, np.float64), np.asarray(sol64.poses)) < 1e-4
    # max_iters=0 only evaluates: residuals at the initial poses, no step
    ev = pg.solve_pose_graph(jnp.asarray(P), ei, ej, jnp.asarray(rel), max_iters=0)
    assert int(ev.n_iters) == 0 and np.array_equal(np.asarray(ev.poses), P)
    expected = _log(np.linalg.inv(rel) @ np.linalg.inv(P[ei]) @ P[ej])
    np.testing.assert_allclose(ev.residuals, expected, atol=1e-12)


def test_masked_edges_and_isolated_padding_poses_change_nothing():
    rng = np.random.default_rng(9)
    P = _random_poses(rng, 8)
    ei, ej = _arrays(RING8)
    rel = _measure(P, RING8, rng, 0.01)
    bad = rel.copy()
    bad[15] = _exp(np.ones(6))  # a gross value on a masked edge
    mask = np.ones(16, bool)
    mask[15] = False
    clean = pg.solve_pose_graph(jnp.asarray(P), ei, ej, jnp.asarray(rel), edge_mask=mask,
                                robust="none")
    masked = pg.solve_pose_graph(jnp.asarray(P), ei, ej, jnp.asarray(bad), edge_mask=mask,
                                 robust="none")
    unmasked = pg.solve_pose_graph(jnp.asarray(P), ei, ej, jnp.asarray(bad), robust="none")
    assert _pose_dist(np.asarray(masked.poses), np.asarray(clean.poses)) < 1e-12
    assert float(masked.weights[15]) == 0.0
    assert _pose_dist(np.asarray(unmasked.poses), np.asarray(clean.poses)) > 1e-3
    # an isolated pose (no unmasked edge) keeps its initial value: the shell's padding
    ej2 = ej.copy()
    ej2[15] = 7
    ei2 = ei.copy()
    ei2[15] = 7  # self-loop on pose 7, masked; pose 7 still has its ring edges, so mask them
    m2 = mask & (ei2 != 7) & (ej2 != 7)
    iso = pg.solve_pose_graph(jnp.asarray(P), ei2, ej2, jnp.asarray(rel), edge_mask=m2,
                              robust="none")
    np.testing.assert_allclose(np.asarray(iso.poses[7]), P[7], atol=1e-12)


@pytest.mark.slow  # a separate (vmapped) compile of the solve
def test_solve_vmap_equals_loop_and_runs_inside_jit():
    rng = np.random.default_rng(10)
    ei, ej = _arrays(RING8)
    Ps = [_random_poses(rng, 8) for _ in range(2)]
    rels = np.stack([_measure(P, RING8, rng, 0.01) for P in Ps])
    batched = jax.jit(jax.vmap(lambda P, R: pg.solve_pose_graph(P, ei, ej, R).poses))(
        jnp.asarray(np.stack(Ps)), jnp.asarray(rels))
    for b in range(2):
        single = pg.solve_pose_graph(jnp.asarray(Ps[b]), ei, ej, jnp.asarray(rels[b])).poses
        assert _pose_dist(np.asarray(batched[b]), np.asarray(single)) < 1e-10


def test_robust_weights_and_mad_scale():
    r = jnp.asarray([0.0, 0.5, 1.0, 2.0, 4.0])
    np.testing.assert_allclose(pg.robust_weights(r, 1.0, "huber"), [1, 1, 1, 0.5, 0.25])
    np.testing.assert_allclose(pg.robust_weights(r, 1.0, "cauchy"), 1 / (1 + r**2))
    np.testing.assert_allclose(pg.robust_weights(r, 1.0, "none"), 1.0)
    assert float(pg.mad_scale(r)) == pytest.approx(1.4826 * 1.0)
    assert float(pg.mad_scale(r, jnp.asarray([1, 1, 0, 0, 0], bool))) == pytest.approx(
        1.4826 * 0.25)
    with pytest.raises(ValueError, match="robust"):
        pg.robust_weights(r, 1.0, "tukey")


# --------------------------------------------------------------------------- gates


def _gross(rng):
    """A redundant all-pairs graph of 6 poses with one ~40 deg / 15 % wrong edge."""
    P = _random_poses(rng, 6, spread=0.5)
    clean = _measure(P, ALL_PAIRS6, rng, 0.002)
    bad = clean.copy()
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec(np.radians(40) * np.array([0.0, 0.6, 0.8])).as_matrix()
    G[:3, 3] = [0.15, 0.0, 0.0]
    k_bad = ALL_PAIRS6.index((1, 3))
    bad[k_bad] = bad[k_bad] @ G
    return P, clean, bad, k_bad


@pytest.mark.parametrize("robust", ["huber", "cauchy"])
def test_gross_wrong_edge_is_rejected_and_poses_recovered(robust):
    P, clean, bad, k_bad = _gross(np.random.default_rng(5))
    splats = _dummy_splats(6)
    pairs = lambda rel: {e: rel[k] for k, e in enumerate(ALL_PAIRS6)}  # noqa: E731
    ref_poses = bundle_register(splats, pairs=pairs(clean), robust=None)
    ls_poses = bundle_register(splats, pairs=pairs(bad), robust=None)
    poses, info = bundle_register(splats, pairs=pairs(bad), robust=robust, return_info=True)
    assert info.weights[k_bad] < 0.1 and info.rejected_edges == [ALL_PAIRS6[k_bad]]
    assert np.all(np.delete(info.weights, k_bad) >= 0.1)
    err_robust = _pose_dist(np.stack(poses), np.stack(ref_poses))
    err_ls = _pose_dist(np.stack(ls_poses), np.stack(ref_poses))
    assert err_robust * 10 <= err_ls, (err_robust, err_ls)


def _ring_captures(n_pts=1000, seed=0):
    """5 noisy, independently sampled captures of the asymmetric object around a ring."""
    from splatreg.synthetic import add_noise, asymmetric_object, transform_gaussians

    rng = np.random.default_rng(seed)
    P = [np.eye(4)]
    for k in range(1, 5):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("zx", [72 * k, 8 * np.sin(k)], degrees=True).as_matrix()
        T[:3, 3] = rng.normal(size=3) * 0.05
        P.append(T)
    P = np.stack(P)
    caps = [transform_gaussians(add_noise(asymmetric_object(n_pts, seed=10 + k), 0.004, seed=k),
                                np.linalg.inv(P[k])) for k in range(5)]
    init = np.stack([P[0]] + [P[k] @ _exp(np.r_[rng.normal(size=3) * 0.02,
                                                 rng.normal(size=3) * 0.05])
                              for k in range(1, 5)])
    return caps, P, init


def _icp_kwargs():
    from splatreg.residuals import ICP

    return dict(residuals=[ICP(point_to_plane=True, trim=0.4)])  # one LM compile for all tests


def test_ring_of_five_noisy_captures_joint_beats_chain():
    caps, P, init = _ring_captures()
    poses, info = bundle_register(caps, init=init, register_kwargs=_icp_kwargs(),
                                  return_info=True)
    assert info.edges == auto_pairs(5) and isinstance(info, BundleResult)
    assert info.max_inconsistency <= info.chain_max_inconsistency / 3, (
        info.max_inconsistency, info.chain_max_inconsistency)
    # the chain's own edges hold exactly; all its inconsistency sits on the loop closure
    assert info.chain_mean_inconsistency * 5 == pytest.approx(info.chain_max_inconsistency)
    assert pairwise_consistency(poses, info.rel) == pytest.approx(
        (info.max_inconsistency, info.mean_inconsistency))
    assert _pose_dist(np.stack(poses), P) < 0.05  # and the poses themselves are right


# --------------------------------------------------------------------------- shell


def test_pairwise_consistency_values():
    rng = np.random.default_rng(6)
    P = _random_poses(rng, 3)
    rel = {(0, 1): np.linalg.inv(P[0]) @ P[1], (1, 2): np.linalg.inv(P[1]) @ P[2]}
    assert pairwise_consistency(list(P), rel) == pytest.approx((0.0, 0.0), abs=1e-12)
    d = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    rel[(0, 2)] = np.linalg.inv(P[0]) @ P[2] @ _exp(d)
    mx, mean = pairwise_consistency(P, rel)
    assert mx == pytest.approx(0.3) and mean == pytest.approx(0.1)
    with pytest.raises(ValueError, match="transform"):
        pairwise_consistency(P, rel, transform="affine")
    with pytest.raises(ValueError, match="out of range"):
        pairwise_consistency(P, {(0, 5): np.eye(4)})
    with pytest.raises(ValueError, match="rel"):
        pairwise_consistency(P, {})


def test_chain_poses_is_sequential_composition():
    rng = np.random.default_rng(7)
    rel = np.stack([_exp(rng.normal(size=6)) for _ in range(4)])
    edges = auto_pairs(4)
    C = chain_poses(4, edges, rel)
    np.testing.assert_allclose(C[3], rel[0] @ rel[1] @ rel[2], atol=1e-12)
    C2 = chain_poses(4, edges, rel, ref=2)  # list order: back through (1, 2), on via (3, 0)
    np.testing.assert_allclose(C2[1], np.linalg.inv(rel[1]), atol=1e-12)
    np.testing.assert_allclose(C2[0], rel[2] @ rel[3], atol=1e-12)
    assert auto_pairs(2) == [(0, 1)] and auto_pairs(1) == []


def test_return_conventions_fuse_and_ref():
    rng = np.random.default_rng(8)
    splats = _dummy_splats(3)
    P = _random_poses(rng, 3)
    pairs = {e: np.linalg.inv(P[e[0]]) @ P[e[1]] for e in auto_pairs(3)}
    poses = bundle_register(splats, pairs=pairs)
    assert isinstance(poses, list) and len(poses) == 3 and poses[0].shape == (4, 4)
    assert _pose_dist(np.stack(poses), P) < 1e-9
    poses2, fused = bundle_register(splats, pairs=pairs, fuse=True, dedupe=False)
    assert isinstance(fused, Gaussians) and len(fused) == 60
    np.testing.assert_allclose(np.asarray(fused.means[20:40]),
                               np.asarray(splats[1].means) @ P[1][:3, :3].T + P[1][:3, 3],
                               atol=1e-5)
    _, deduped, info = bundle_register(splats, pairs=pairs, fuse=True, return_info=True)
    assert len(deduped) <= 60 and isinstance(info, BundleResult) and info.converged
    # ref = 1: the poses are re-expressed in splat 1's frame
    poses_r1 = bundle_register(splats, ref=1, pairs=pairs)
    np.testing.assert_allclose(poses_r1[1], np.eye(4), atol=1e-12)
    assert _pose_dist(np.stack(poses_r1), np.linalg.inv(P[1]) @ P) < 1e-9
    single = bundle_register(splats[:1], return_info=True)
    assert len(single[0]) == 1 and single[1].edges == []


def test_bad_inputs_raise_naming_the_problem():
    s = _dummy_splats(3)
    ok = {(0, 1): np.eye(4), (1, 2): np.eye(4)}
    cases = [
        (dict(splats=[]), "splats: empty"),
        (dict(splats=s[0]), "single Gaussians"),
        (dict(splats=s, ref=3), "ref"),
        (dict(splats=s, pairs=[(0, 0)]), "self-edge"),
        (dict(splats=s, pairs=[(0, 1), (0, 1), (1, 2)]), "duplicate"),
        (dict(splats=s, pairs=[(0, 7)]), "out of range"),
        (dict(splats=s, pairs=[(0, 1)]), "does not connect"),
        (dict(splats=s, pairs="chain"), "pairs"),
        (dict(splats=s, pairs=ok, transform="affine"), "transform"),
        (dict(splats=s, pairs=ok, robust="tukey"), "robust"),
        (dict(splats=s, pairs=ok, robust_scale=-1.0), "robust_scale"),
        (dict(splats=s, pairs=ok, robust_scale="mad"), "robust_scale"),
        (dict(splats=s, pairs=ok, reject_threshold=2.0), "reject_threshold"),
        (dict(splats=s, pairs=ok, max_iters=0), "max_iters"),
        (dict(splats=s, pairs=ok, damping=-1.0), "damping"),
        (dict(splats=s, pairs=ok, convergence_tol=float("nan")), "convergence_tol"),
        (dict(splats=s, pairs=ok, init=np.eye(3)), "init"),
        (dict(splats=s, pairs={(0, 1): np.eye(3), (1, 2): np.eye(4)}), r"pairs\[\(0, 1\)\]"),
        (dict(splats=s, register_kwargs={"init": None}), "register_kwargs"),
        (dict(splats=[s[0], "x"]), r"splats\[1\]"),
    ]
    for kw, msg in cases:
        with pytest.raises(ValueError, match=msg):
            bundle_register(**kw)


# --------------------------------------------------------------------------- bunny


def _read_bunny(name, n_pts):
    """Vertices of a Stanford range scan (ASCII PLY; range_grid ignored), voxel-thinned to
    2 mm and strided to exactly ``n_pts`` points, as tiny isotropic Gaussians."""
    p = bunny_vertices(name).astype(np.float64)
    _, first = np.unique(np.floor(p / 0.002).astype(np.int64), axis=0, return_index=True)
    p = p[np.sort(first)]
    p = p[np.linspace(0, len(p) - 1, n_pts).astype(int)].astype(np.float32)
    m = len(p)
    return Gaussians(jnp.asarray(p), jnp.tile(jnp.asarray([1.0, 0, 0, 0], jnp.float32), (m, 1)),
                     jnp.full((m, 3), 1e-3, jnp.float32), jnp.zeros(m, jnp.float32))


def _bun_conf():
    """``{name: T_i}`` scan -> world from bun.conf: ``p_world = R(q)^T p + t``, q = (x, y, z, w)."""
    out = {}
    for line in open(require_data(BUNNY / "bun.conf")):
        tok = line.split()
        if tok and tok[0] == "bmesh":
            v = [float(x) for x in tok[2:9]]
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(v[3:]).as_matrix().T
            T[:3, 3] = v[:3]
            out[tok[1][:-4]] = T
    return out


# indices into bun.conf order: bun000 bun045 bun090 bun180 bun270 top2 top3 bun315 chin ear_back
BUNNY_EDGES = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 7), (7, 0), (1, 6), (0, 6), (2, 6), (3, 9),
               (5, 9), (3, 5), (2, 9), (7, 8), (0, 8), (1, 7)]


def _perturbed(GT, seed=0, deg=5.0, trans=0.005):
    rng = np.random.default_rng(seed)
    out = [GT[0]]
    for T in GT[1:]:
        ax, d = rng.normal(size=3), rng.normal(size=3)
        Tp = T.copy()
        Tp[:3, :3] = Rotation.from_rotvec(np.radians(deg) * ax / np.linalg.norm(ax)).as_matrix() \
            @ T[:3, :3]
        Tp[:3, 3] += trans * d / np.linalg.norm(d)
        out.append(Tp)
    return np.stack(out)


def _errors(P, GT):
    from splatreg.synthetic import pose_error

    e = [pose_error(P[k], GT[k]) for k in range(1, len(GT))]
    return np.array([x["rot_deg"] for x in e]), np.array([x["trans"] for x in e])


def test_bunny_ten_scans_overlap_graph_with_default_edges_beats_its_chain():
    """pairs="overlap" with the default register (no distance passed) from starts 5 deg / 5 mm
    off: median pose error below 0.3 deg, better than the chain of the same edges, every
    edge's overlap and weight reported."""
    conf = _bun_conf()
    names = list(conf)
    GT = np.stack([conf[n] for n in names])
    splats = [bunny_scan(n) for n in names]
    poses, info = bundle_register(splats, pairs="overlap", init=_perturbed(GT), return_info=True)
    rot, tr = _errors(np.stack(poses), GT)
    crot, ctr = _errors(info.chain_poses, GT)
    assert np.median(rot) < 0.3 and np.median(tr) < 1e-3, (rot, tr)
    assert np.median(rot) < np.median(crot) and np.median(tr) < np.median(ctr), (rot, crot)
    assert len(info.edges) > len(names)  # more than a ring
    assert info.edge_overlap.shape == info.edge_weight.shape == (len(info.edges),)
    assert np.all((info.edge_overlap > 0.3) & (info.edge_overlap <= 1))
    np.testing.assert_allclose(info.edge_weight, info.edge_overlap)  # all converged


@pytest.mark.slow
def test_bunny_ten_scans_joint_within_half_degree_and_mm_and_beats_chain():
    conf = _bun_conf()
    names = list(conf)
    GT = np.stack([conf[n] for n in names])
    splats = [_read_bunny(n, 3000) for n in names]
    poses, info = bundle_register(splats, pairs=BUNNY_EDGES, init=_perturbed(GT),
                                  register_kwargs=_icp_kwargs(), return_info=True)
    rot, tr = _errors(np.stack(poses), GT)
    crot, ctr = _errors(info.chain_poses, GT)
    assert np.median(rot) < 0.5 and np.median(tr) < 1e-3, (rot, tr)
    assert np.median(rot) < np.median(crot) and np.median(tr) < np.median(ctr)
    assert info.max_inconsistency < info.chain_max_inconsistency
