"""register_batch / lm_solve_batch: vmap == loop, known transforms, 2-device sharding, errors."""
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
from splatreg import synthetic as syn
from splatreg.batch import lm_solve_batch, register_batch, stack_objectives, unstack
from splatreg.quality import QualityConfig
from splatreg.residuals import ICP
from splatreg.solvers.base import prepare_objective
from splatreg.solvers.lm import lm_params, lm_solve

N = 300
REPO = Path(__file__).resolve().parents[1]


def _pairs(b=3, n=N, rot=10.0, transform="se3", scale=1.0):
    out = [syn.make_pair("asymmetric", n + 5 * i, rotation_deg=rot, transform=transform,
                         scale=scale, noise=0.0005, resample=False, seed=i)
           for i in range(b)]
    return [p[0] for p in out], [p[1] for p in out], [p[2] for p in out]


@pytest.fixture(scope="module")
def pairs():
    return _pairs()


def test_batch_recovers_known_transforms_and_matches_loop(pairs):
    targets, sources, gts = pairs
    res = [ICP()]
    batch = register_batch(targets, sources, residuals=res, max_iters=30)
    assert len(batch) == len(targets)
    for r, t, s, T_gt in zip(batch, targets, sources, gts):
        e = syn.pose_error(r.T, T_gt)
        assert e["rot_deg"] < 0.5 and e["scale_err"] < 1e-9, e
        loop = splatreg.register(t, s, residuals=res, max_iters=30)
        np.testing.assert_allclose(r.T, loop.T, atol=2e-4)  # shared vs per-pair conditioning
        assert r.info["timings"]["batch_size"] == len(targets)
        assert set(r.info) >= {"cost", "n_iters", "rmse", "converged", "stop_reason", "quality"}


@pytest.mark.slow
def test_lm_solve_batch_equals_per_pair_lm_solve(pairs):
    """The functional core: vmap over stacked objectives == each objective solved alone."""
    targets, sources, _ = pairs
    q = QualityConfig()
    objs = []
    for t, s in zip(targets, sources):  # equal shapes: crop to a common size
        objs.append(prepare_objective([ICP()], t.means[:N], s.means[:N], quality=q)[0])
    T0s = jnp.stack([jnp.eye(4, dtype=objs[0].length_scale.dtype)] * len(objs))
    params = lm_params(T0s.dtype)
    out = jax.jit(lambda o, T: lm_solve_batch(o, T, params, max_iters=20))(
        stack_objectives(objs), T0s)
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
    with pytest.raises(ValueError, match="max_iters"):
        register_batch(targets, sources, residuals=[ICP()], max_iters=-1)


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
    import json, sys
    import jax, numpy as np
    from splatreg import synthetic as syn
    from splatreg.batch import register_batch, shard_batch
    from splatreg.residuals import ICP
    devs = jax.devices()
    pairs = [syn.make_pair("asymmetric", 300 + 5 * i, rotation_deg=10.0, noise=0.0005,
                           resample=False, seed=i)
             for i in range(3)]
    t, s = [p[0] for p in pairs], [p[1] for p in pairs]
    two = register_batch(t, s, residuals=[ICP()], max_iters=30, devices=devs)
    one = register_batch(t, s, residuals=[ICP()], max_iters=30, devices=devs[:1])
    x = shard_batch(np.zeros((4, 3)), devs)
    print(json.dumps({
        "n_devices": len(devs),
        "reported": two[0].info["timings"]["n_devices"],
        "placed_on": len(x.sharding.device_set),
        "max_diff": max(float(np.abs(a.T - b.T).max()) for a, b in zip(two, one)),
        "rot_err": max(syn.pose_error(a.T, p[2])["rot_deg"] for a, p in zip(two, pairs)),
    }))
""")


def test_sharding_two_host_devices_matches_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _SHARD_SCRIPT], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["n_devices"] == 2 and r["reported"] == 2 and r["placed_on"] == 2, r
    assert r["max_diff"] < 1e-5, r
    assert r["rot_err"] < 0.5, r


def test_functional_and_top_level_exports():
    import splatreg.functional as F

    assert F.register_batch is lm_solve_batch
    assert F.register.__module__ == "splatreg.diffreg"
    assert splatreg._EXPORTS["register_batch"] == "splatreg.batch"
    assert callable(splatreg.register_batch)
