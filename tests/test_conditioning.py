"""One conditioning pass: every length, pose and covariance in ``info`` is in the caller's units."""
import numpy as np
import pytest

from splatreg.core import conditioning as cond
from splatreg import synthetic as syn
from splatreg.pipelines.register import register

N = 1500


def _scaled(g, k: float):
    s = np.asarray(g.scales)
    return g.replace(means=np.asarray(g.means) * k,
                     scales=s + np.log(k) if g.log_scales else s * k)


def _lengths(info, path=""):
    """``{path: value}`` of every length-valued entry of a (nested) info dict."""
    out = {}
    for k, v in info.items():
        if isinstance(v, dict):
            out.update(_lengths(v, f"{path}{k}."))
        elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            for i, e in enumerate(v):
                out.update(_lengths(e, f"{path}{k}[{i}]."))
        elif k in cond._LENGTH_KEYS and v is not None:
            out[path + k] = np.asarray(v, np.float64)
    return out


@pytest.fixture(scope="module")
def pair():
    target, source, _ = syn.make_pair("asymmetric", N, rotation_deg=30.0, seed=1,
                                      dtype=np.float64)
    return target, source


@pytest.mark.parametrize("init", ["global", "fast"])
def test_every_length_in_info_is_in_caller_units(pair, init):
    target, source = pair
    a = register(target, source, init=init)
    b = register(_scaled(target, 1000.0), _scaled(source, 1000.0), init=init)
    la, lb = _lengths(a.info), _lengths(b.info)
    assert la.keys() == lb.keys()
    want = {"rmse", "init_info.rmse", "residuals[0].rmse"} if init == "global" else \
        {"rmse", "init_info.feature.voxel", "residuals[0].rmse"}
    assert want <= la.keys(), sorted(la)
    for key in la:
        finite = np.isfinite(la[key])
        np.testing.assert_allclose(lb[key][finite], 1000.0 * la[key][finite], rtol=2e-3,
                                   err_msg=key)
    np.testing.assert_allclose(b.T[:3, 3], 1000.0 * a.T[:3, 3], rtol=1e-3, atol=1e-3)
    if init == "global":  # the hypotheses are poses in the caller's frames
        Ha, Hb = a.info["init_info"]["hypotheses"], b.info["init_info"]["hypotheses"]
        np.testing.assert_allclose(Hb[:, :3, :3], Ha[:, :3, :3], atol=1e-5)
        np.testing.assert_allclose(Hb[:, :3, 3], 1000.0 * Ha[:, :3, 3], rtol=1e-3, atol=1e-2)


def test_covariance_is_for_the_caller_tangent(pair):
    # a power-of-two factor leaves the normalised clouds (and so the solve) bit-identical: the
    # caller-frame covariance's translation block then scales by exactly k^2
    target, source = pair
    k = 1024.0
    a = register(target, source)
    b = register(_scaled(target, k), _scaled(source, k))
    S = np.diag([k, k, k, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(b.info["covariance"], S @ a.info["covariance"] @ S, rtol=1e-6,
                               atol=1e-12 * k * k)
    Si = np.linalg.inv(S)
    np.testing.assert_allclose(b.info["information"], Si @ a.info["information"] @ Si,
                               rtol=1e-6, atol=1e-9)


def test_tangent_map_matches_the_conjugated_perturbation():
    rng = np.random.default_rng(0)
    norm = cond.Normalizer(rng.normal(size=3), rng.normal(size=3) * 5, 8.0)
    from splatreg.core import lie
    import jax.numpy as jnp

    Tn = np.asarray(lie.sim3_exp(jnp.asarray(rng.normal(size=7) * 0.3)), np.float64)
    for dof, exp in ((6, lie.se3_exp), (7, lie.sim3_exp)):
        d = rng.normal(size=dof) * 1e-6
        left = norm.from_normalized(Tn @ np.asarray(exp(jnp.asarray(d)), np.float64))
        T = norm.from_normalized(Tn)
        right = T @ np.asarray(exp(jnp.asarray(norm.tangent_map(dof) @ d)), np.float64)
        np.testing.assert_allclose(left, right, atol=1e-10)


def test_pair_sizes_share_a_class_for_similar_sizes_only():
    assert cond.pair_sizes(40256, 30379) == (49152, 49152)  # within 2x: the larger's class
    assert cond.pair_sizes(15190, 20126) == (24576, 24576)
    assert cond.pair_sizes(10127, 13417) == (16384, 16384)  # both 8,192+
    assert cond.pair_sizes(8000, 9000) == (8192, 12288)  # one under 8,192: each its own
    assert cond.pair_sizes(40000, 9000) == (49152, 12288)  # over 2x apart: each its own
    assert cond.pair_sizes(3000, 2500) == (3072, 3072) and cond.pair_sizes(1000, 700) == (1024, 768)
    t, s, _ = syn.make_pair("asymmetric", 20000, seed=0)
    tn, tm, sn, sm = cond.pad_pair(t, s.subset(np.arange(17000)))
    assert tn.means.shape[0] == sn.means.shape[0] == cond.bucket_size(20000)
    assert int(np.sum(np.asarray(sm))) == 17000 and int(np.sum(np.asarray(tm))) == 20000
    pts = np.zeros((5, 3))
    assert cond.pad_pair(t, pts)[2] is pts and cond.pad_pair(t, pts)[3] is None
