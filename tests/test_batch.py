"""register_batch / register_batch_fn / lm_solve_batch and the kd-tile nearest neighbour:
exact vs brute force, batch == loop over register, jit / vmap / map agreement, 2-device
sharding (subprocess), errors, and the README's JAX snippets."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import splatreg
import splatreg.functional as F
from splatreg.search import tiles as tn
from splatreg import synthetic as syn
from splatreg.pipelines.batch import (
    lm_solve_batch, register_batch, register_batch_fn, stack_objectives, unstack,
)
from splatreg.quality import QualityConfig
from splatreg.residuals import ICP
from splatreg.solvers.base import prepare_objective
from splatreg.solvers.lm import lm_params, lm_solve

N = 300
REPO = Path(__file__).resolve().parents[1]


def _pairs(b=3, n=N, rot=10.0, transform="se3", scale=1.0, dtype=np.float32):
    out = [syn.make_pair("asymmetric", n + 5 * i, rotation_deg=rot, transform=transform,
                         scale=scale, noise=0.0005, resample=False, seed=i, dtype=dtype)
           for i in range(b)]
    return [p[0] for p in out], [p[1] for p in out], [p[2] for p in out]


@pytest.fixture(scope="module")
def pairs():
    return _pairs()


# --------------------------------------------------------------------------- kd-tile search


def _brute(anchors, mask, q):
    d = np.sqrt(((q[:, None, :].astype(np.float64) - anchors[None].astype(np.float64)) ** 2)
                .sum(-1))
    d[:, ~mask] = np.inf
    return d.min(1), d.argmin(1)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_tiled_nearest_equals_brute_force(dtype):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(700, 3)).astype(dtype)
    a[:350] *= [1.0, 1.0, 0.01]  # a flat patch plus a blob: uneven tiles
    mask = rng.random(700) > 0.2
    q = np.concatenate([a[rng.integers(0, 700, 300)] + 0.05 * rng.normal(size=(300, 3)),
                        rng.normal(size=(40, 3)) * 8.0,  # far queries: certificate fails
                        a[:5]]).astype(dtype)  # exact hits (distance 0)
    tiles = jax.jit(tn.build_tiles)(jnp.asarray(a), jnp.asarray(mask))
    idx, dist = jax.jit(tn.tiled_nearest)(tiles, jnp.asarray(q))
    d_ref, _ = _brute(a, mask, q)
    assert idx.dtype == jnp.int32 and dist.dtype == dtype
    assert np.asarray(mask)[np.asarray(idx)].all()  # never a masked anchor
    np.testing.assert_allclose(np.asarray(dist), d_ref, rtol=1e-6 if dtype == np.float32 else 1e-12)
    # the returned anchor really is at the returned distance
    d_idx = np.linalg.norm(q.astype(np.float64) - a[np.asarray(idx)].astype(np.float64), axis=1)
    np.testing.assert_allclose(d_idx, d_ref, rtol=1e-6 if dtype == np.float32 else 1e-12)


def test_tiled_nearest_small_clouds_vmap_and_degenerate():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 20, 3))  # fewer rows than one tile, float64
    q = rng.normal(size=(3, 50, 3))
    tiles = jax.vmap(tn.build_tiles)(jnp.asarray(a))
    idx, dist = jax.vmap(tn.tiled_nearest)(tiles, jnp.asarray(q))
    for i in range(3):
        np.testing.assert_allclose(dist[i], _brute(a[i], np.ones(20, bool), q[i])[0], rtol=1e-12)
    same = np.zeros((64, 3))  # every anchor at one point, one valid
    m = np.zeros(64, bool)
    m[7] = True
    i1, d1 = tn.tiled_nearest(tn.build_tiles(jnp.asarray(same), jnp.asarray(m)),
                              jnp.ones((5, 3)))
    assert (np.asarray(i1) == 7).all() and np.allclose(d1, np.sqrt(3.0))


def test_kd_order_is_a_permutation_with_masked_rows_last():
    rng = np.random.default_rng(2)
    p = jnp.asarray(rng.normal(size=(100, 3)))
    valid = jnp.asarray(rng.random(100) > 0.3)
    depth, size = tn.tile_layout(100, 8)
    perm = np.asarray(tn.kd_order(p, valid, depth, size))
    assert sorted(perm.tolist()) == list(range((1 << depth) * size))
    n_valid = int(valid.sum())
    assert np.asarray(valid)[perm[:n_valid]].all()


# --------------------------------------------------------------------------- register_batch


def test_batch_matches_loop_over_register(pairs):
    """search="index" runs register's exact program per pair; "tiled" the same solve with the
    kd-tile search (same correspondences, rows summed in another order)."""
    targets, sources, gts = pairs
    res = [ICP()]
    exact = register_batch(targets, sources, residuals=res, max_iters=30, search="index")
    tiled = register_batch(targets, sources, residuals=res, max_iters=30)
    assert len(exact) == len(tiled) == len(targets)
    for e, t_, tg, sc, T_gt in zip(exact, tiled, targets, sources, gts):
        loop = splatreg.register(tg, sc, residuals=res, max_iters=30)
        np.testing.assert_allclose(e.T, loop.T, atol=1e-12)
        assert e.info["n_iters"] == loop.info["n_iters"]
        np.testing.assert_allclose(t_.T, loop.T, atol=1e-5)
        assert abs(t_.info["rmse"] - loop.info["rmse"]) < 1e-5 * loop.info["rmse"]
        assert syn.pose_error(t_.T, T_gt)["rot_deg"] < 0.5
        assert t_.info["residuals"][0]["type"] == "ICP"
        assert t_.info["timings"]["batch_size"] == len(targets)
        assert t_.info["timings"]["path"] == "traced"
        assert set(t_.info) >= {"cost", "n_iters", "rmse", "converged", "stop_reason", "quality"}


@pytest.mark.slow  # a second batch program; the default batch path is gated against the loop
def test_batch_host_prepared_path_and_per_pair_prior(pairs):
    """Point-to-plane normals are estimated on the host: objectives are prepared pair by pair,
    then solved by the mapped LM (TiledICP keeps the normals). A Prior's reference pose is
    conjugated into each pair's own frames (an array field: mapped per pair, not shared)."""
    from splatreg.residuals.prior import Prior

    targets, sources, gts = pairs
    res = [ICP(point_to_plane=True), Prior(T0=gts[0], sigmas=0.05, weight=0.5)]
    out = register_batch(targets[:2], sources[:2], residuals=res, max_iters=10)
    for i, (r, t, s) in enumerate(zip(out, targets, sources)):
        loop = splatreg.register(t, s, residuals=res, max_iters=10)
        assert r.info["timings"]["path"] == "host-prepared"
        assert [x["type"] for x in r.info["residuals"]] == ["ICP", "Prior"]
        if i == 0:  # converged (its own prior): equal up to the row summation order
            np.testing.assert_allclose(r.T, loop.T, atol=1e-6)
        else:
            # pulled off its optimum by pair 0's prior, pair 1 is still descending a flat valley
            # at iteration 10, where the summation order (kd tiles vs spatial order) alone moves
            # the iterate by a few 1e-4 (measured 4.3e-4)
            np.testing.assert_allclose(r.T, loop.T, atol=1e-3)
            assert r.info["cost"] == pytest.approx(loop.info["cost"], rel=1e-3)


@pytest.mark.slow
def test_batch_default_residuals_match_register():
    targets, sources, _ = _pairs(b=2, n=150)
    out = register_batch(targets, sources, max_iters=10)
    for r, t, s in zip(out, targets, sources):
        loop = splatreg.register(t, s, max_iters=10)
        assert [x["type"] for x in r.info["residuals"]] == ["ICP"]
        np.testing.assert_allclose(r.T, loop.T, atol=1e-5)


def _per_pair_solves(tp, sp):
    import equinox as eqx

    q = QualityConfig()

    @eqx.filter_jit
    def single(t, s):
        o = prepare_objective([ICP()], t, s, quality=q)[0]
        return lm_solve(o, jnp.eye(4, dtype=t.dtype), lm_params(t.dtype), max_iters=20)

    return [single(tp[i], sp[i]) for i in range(tp.shape[0])]


def _stacked(pairs):
    targets, sources, _ = pairs
    return (jnp.stack([t.means[:N] for t in targets]), jnp.stack([s.means[:N] for s in sources]))


def test_register_batch_fn_inside_jit_equals_per_pair_solve(pairs):
    tp, sp = _stacked(pairs)
    tiled = jax.jit(lambda a, b: F.register_batch(a, b, max_iters=20))(tp, sp)
    for i, ref in enumerate(_per_pair_solves(tp, sp)):
        np.testing.assert_allclose(tiled.T[i], ref.T, atol=1e-5)


@pytest.mark.slow  # a third program; the default (tiled) search is checked above
def test_register_batch_fn_index_search_is_the_per_pair_solve_exactly(pairs):
    tp, sp = _stacked(pairs)
    out = jax.jit(lambda a, b: F.register_batch(a, b, max_iters=20, search="index"))(tp, sp)
    for i, ref in enumerate(_per_pair_solves(tp, sp)):
        np.testing.assert_allclose(out.T[i], ref.T, atol=1e-12)
        assert int(out.n_iters[i]) == int(ref.n_iters)


@pytest.mark.slow
def test_register_batch_fn_vectorize_equals_map(pairs):
    targets, sources, _ = pairs
    tp = jnp.stack([t.means[:N] for t in targets])
    sp = jnp.stack([s.means[:N] for s in sources])
    mapped = jax.jit(lambda a, b: F.register_batch(a, b, max_iters=20))(tp, sp)
    vec = jax.jit(lambda a, b: F.register_batch(a, b, max_iters=20, vectorize=True))(tp, sp)
    np.testing.assert_allclose(vec.T, mapped.T, atol=1e-6)
    np.testing.assert_array_equal(vec.n_iters, mapped.n_iters)


@pytest.mark.slow
def test_lm_solve_batch_map_and_vmap_equal_per_pair_lm_solve(pairs):
    targets, sources, _ = pairs
    q = QualityConfig()
    objs = [prepare_objective([ICP()], t.means[:N], s.means[:N], quality=q)[0]
            for t, s in zip(targets, sources)]
    T0s = jnp.stack([jnp.eye(4, dtype=objs[0].length_scale.dtype)] * len(objs))
    params = lm_params(T0s.dtype)
    stacked = stack_objectives(objs)
    for vec in (False, True):
        out = jax.jit(lambda o, T: lm_solve_batch(o, T, params, max_iters=20, vectorize=vec))(
            stacked, T0s)
        for i, o in enumerate(objs):
            single = lm_solve(o, T0s[i], params, max_iters=20)
            np.testing.assert_allclose(unstack(out, i).T, single.T, atol=1e-5)
            assert int(unstack(out, i).n_iters) == int(single.n_iters)


@pytest.mark.slow
def test_batch_sim3_with_matrix_init():
    targets, sources, gts = _pairs(b=2, transform="sim3", scale=1.2, rot=5.0)
    init = np.stack([np.eye(4)] * 2)
    out = register_batch(targets, sources, residuals=[ICP()], init=init, transform="sim3",
                         max_iters=40)
    for r, T_gt in zip(out, gts):
        assert abs(r.scale - 1.2) < 5e-3
        assert syn.pose_error(r.T, T_gt)["rot_deg"] < 0.5


def test_batch_errors(pairs):
    targets, sources, _ = pairs
    with pytest.raises(ValueError, match="empty"):
        register_batch([], [])
    with pytest.raises(ValueError, match="lengths differ"):
        register_batch(targets, sources[:2])
    with pytest.raises(ValueError, match=r"sources\[1\]"):
        register_batch(targets, [sources[0], np.zeros((5, 3)), sources[2]])
    with pytest.raises(ValueError, match="init"):
        register_batch(targets, sources, init=np.stack([np.eye(4)] * 2))
    with pytest.raises(ValueError, match="init"):
        register_batch(targets, sources, init="fast")
    with pytest.raises(ValueError, match="backend"):
        register_batch(targets, sources, backend="jaxopt")
    with pytest.raises(ValueError, match="transform"):
        register_batch(targets, sources, transform="affine")
    with pytest.raises(ValueError, match="devices"):
        register_batch(targets, sources, devices=[])
    with pytest.raises(ValueError, match="devices"):
        register_batch(targets, sources, devices=["cpu"])
    with pytest.raises(ValueError, match="search"):
        register_batch(targets, sources, search="kdtree")
    with pytest.raises(ValueError, match="max_iters"):
        register_batch(targets, sources, residuals=[ICP()], max_iters=-1)
    tp = jnp.zeros((3, 64, 3))
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1] * 1), ("pairs",))
    with pytest.raises(ValueError, match="search"):
        register_batch_fn(tp, tp, search="kdtree")
    two_axes = jax.sharding.Mesh(np.asarray(jax.devices()[:1]).reshape(1, 1), ("a", "b"))
    with pytest.raises(ValueError, match="one-axis"):
        register_batch_fn(tp, tp, mesh=two_axes)
    assert mesh.devices.size == 1


def test_stack_pairs_pads_to_batch_buckets_and_unifies_scale_convention():
    from splatreg.core import conditioning as cond
    from splatreg.pipelines.batch import _stack_pairs

    t, s, _ = syn.make_pair("asymmetric", 100, seed=0)
    big, _, _ = syn.make_pair("asymmetric", 150, seed=1)
    flip = t.replace(scales=np.exp(np.asarray(t.scales)), log_scales=False) if t.log_scales \
        else t.replace(scales=np.log(np.asarray(t.scales)), log_scales=True)
    cps = [cond.condition_pair(a, s) for a in (t, flip, big)]
    tg, sg, tm, sm = _stack_pairs(cps, extra=1)
    assert tg.means.shape == (4, cond.bucket_size(150), 3) and tm.shape == tg.means.shape[:2]
    assert tm.sum(1).tolist() == [100, 100, 150, 100]  # the extra pair repeats pair 0
    assert tg.log_scales is False  # mixed conventions: linear scales for every pair
    np.testing.assert_allclose(tg.scales[0], tg.scales[1], rtol=1e-5)


def test_stack_objectives_rejects_mismatch(pairs):
    targets, sources, _ = pairs
    q = QualityConfig()
    a = prepare_objective([ICP()], targets[0].means[:N], sources[0].means[:N], quality=q)[0]
    b = prepare_objective([ICP(trim=0.9)], targets[1].means[:N], sources[1].means[:N], quality=q)[0]
    c = prepare_objective([ICP()], targets[1].means[:N - 1], sources[1].means[:N], quality=q)[0]
    with pytest.raises(ValueError, match="static configuration"):
        stack_objectives([a, b])
    with pytest.raises(ValueError, match="shape"):
        stack_objectives([a, c])


_SHARD_SCRIPT = textwrap.dedent("""
    import json
    import jax, jax.numpy as jnp, numpy as np
    import splatreg.functional as F
    from splatreg import synthetic as syn
    from splatreg.pipelines.batch import register_batch, shard_batch
    from splatreg.residuals import ICP
    devs = jax.devices()
    pairs = [syn.make_pair("asymmetric", 200 + 5 * i, rotation_deg=10.0, noise=0.0005,
                           resample=False, seed=i)
             for i in range(3)]
    t, s = [p[0] for p in pairs], [p[1] for p in pairs]
    two = register_batch(t, s, residuals=[ICP()], max_iters=30, devices=devs)  # 3 pairs: padded
    one = register_batch(t, s, residuals=[ICP()], max_iters=30, devices=devs[:1])
    x = shard_batch(np.zeros((4, 3)), devs)
    tp = jnp.stack([p[0].means[:200] for p in pairs] + [pairs[0][0].means[:200]])
    sp = jnp.stack([p[1].means[:200] for p in pairs] + [pairs[0][1].means[:200]])
    mesh = jax.sharding.Mesh(np.asarray(devs), ("pairs",))
    fn = jax.jit(lambda a, b: F.register_batch(a, b, max_iters=30, mesh=mesh).T)
    Ts = fn(tp, sp)
    ref = jax.jit(lambda a, b: F.register_batch(a, b, max_iters=30).T)(tp, sp)
    print(json.dumps({
        "n_devices": len(devs),
        "reported": two[0].info["timings"]["n_devices"],
        "placed_on": len(x.sharding.device_set),
        "fn_devices": len(Ts.sharding.device_set),
        "max_diff": max(float(np.abs(a.T - b.T).max()) for a, b in zip(two, one)),
        "fn_diff": float(np.abs(np.asarray(Ts) - np.asarray(ref)).max()),
        "rot_err": max(syn.pose_error(a.T, p[2])["rot_deg"] for a, p in zip(two, pairs)),
    }))
""")


@pytest.mark.slow  # a subprocess with two host devices compiling its own programs
def test_sharding_two_host_devices_matches_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", _SHARD_SCRIPT], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["n_devices"] == 2 and r["reported"] == 2 and r["placed_on"] == 2, r
    assert r["fn_devices"] == 2, r
    assert r["max_diff"] < 1e-6 and r["fn_diff"] < 1e-6, r
    assert r["rot_err"] < 0.5, r


def test_functional_and_top_level_exports():
    assert F.register_batch is register_batch_fn
    assert F.lm_solve_batch is lm_solve_batch
    assert F.register.__module__ == "splatreg.pipelines.diffreg"
    assert splatreg._EXPORTS["register_batch"] == "splatreg.pipelines.batch"
    shell = splatreg.register_batch
    assert getattr(shell, "__wrapped__", shell) is register_batch  # torch_compat wraps it


# --------------------------------------------------------------------------- README snippets
# The "For JAX users" README section shows these blocks verbatim (single-host ones run here).

README_FUNCTIONAL = '''\
import jax, jax.numpy as jnp, numpy as np
import splatreg.functional as F
from splatreg import synthetic as syn

target, source, T_gt = syn.make_pair("asymmetric", 500, rotation_deg=10.0, dtype=np.float64)
tp, sp = jnp.asarray(target.means), jnp.asarray(source.means)
T = jax.jit(F.register)(tp, sp)  # (4, 4) pose taking source points into the target frame

def loss(sp):  # differentiable through the optimum (implicit function theorem)
    return jnp.sum(F.register(tp, sp)[:3, 3] ** 2)

g = jax.grad(loss)(sp)  # (N, 3)
'''

README_BATCH = '''\
pairs = [syn.make_pair("asymmetric", 500, rotation_deg=10.0, seed=i) for i in range(4)]
tps = jnp.stack([jnp.asarray(t.means) for t, _, _ in pairs])  # (B, N, 3)
sps = jnp.stack([jnp.asarray(s.means) for _, s, _ in pairs])
out = jax.jit(F.register_batch)(tps, sps)  # stacked LMResult: out.T (B, 4, 4), out.n_iters (B,)
Ts = jax.jit(jax.vmap(F.register))(tps, sps)  # or vmap the single-pair solve
'''

README_SHARDING = '''\
import splatreg

targets, sources = [t for t, _, _ in pairs], [s for _, s, _ in pairs]
results = splatreg.register_batch(targets, sources, residuals=[splatreg.ICP()],
                                  devices=jax.devices())  # default: every local device
mesh = jax.sharding.Mesh(jax.devices(), ("pairs",))  # the same split inside your own jit
out = jax.jit(lambda t, s: F.register_batch(t, s, mesh=mesh))(tps, sps)
'''

README_MULTIHOST = '''\
import jax, numpy as np, splatreg
from jax.experimental import multihost_utils

jax.distributed.initialize()  # on every host (cluster env auto-detected, or pass its arguments)
per = len(targets) // jax.process_count()  # equal shares
lo = jax.process_index() * per
results = splatreg.register_batch(targets[lo:lo + per], sources[lo:lo + per])  # local devices
Ts = multihost_utils.process_allgather(np.stack([r.T for r in results]), tiled=True)  # (B, 4, 4)
'''


@pytest.mark.slow  # ~50 s of compiles (jit, grad, vmap, mesh): run with -m slow
def test_readme_single_host_snippets_run():
    ns: dict = {}
    exec(README_FUNCTIONAL, ns)
    assert syn.pose_error(np.asarray(ns["T"]), ns["T_gt"])["rot_deg"] < 3.0
    assert ns["g"].shape == ns["sp"].shape and np.isfinite(np.asarray(ns["g"])).all()
    exec(README_BATCH, ns)
    assert ns["out"].T.shape == (4, 4, 4)
    np.testing.assert_allclose(np.asarray(ns["out"].T), np.asarray(ns["Ts"]), atol=1e-4)
    exec(README_SHARDING, ns)
    for r, T, p in zip(ns["results"], np.asarray(ns["out"].T), ns["pairs"]):
        assert syn.pose_error(r.T, p[2])["rot_deg"] < 3.0
        assert syn.pose_error(T, p[2])["rot_deg"] < 3.0


_MULTIHOST_DRIVER = textwrap.dedent('''
    import sys, jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    head, tail = sys.argv[2].split("jax.distributed.initialize()")
    exec(head)
    jax.distributed.initialize("127.0.0.1:" + sys.argv[3], 2, int(sys.argv[1]))
    from splatreg import synthetic as syn
    pairs = [syn.make_pair("asymmetric", 300, rotation_deg=10.0, seed=i) for i in range(4)]
    targets, sources = [p[0] for p in pairs], [p[1] for p in pairs]
    exec(tail.split("\\n", 1)[1])
    err = max(syn.pose_error(T, p[2])["rot_deg"] for T, p in zip(Ts, pairs))
    print(Ts.shape[0], err)
''')


@pytest.mark.slow
def test_readme_multihost_snippet_two_processes():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    procs = [subprocess.Popen([sys.executable, "-c", _MULTIHOST_DRIVER, str(i), README_MULTIHOST,
                               port], cwd=REPO, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
        n, err = o.strip().splitlines()[-1].split()
        assert int(n) == 4 and float(err) < 3.0
