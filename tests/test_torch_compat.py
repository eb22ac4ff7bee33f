"""The torch-compatible surface: conversions, zero-copy, dtype/device rules, a torch user's script."""
import inspect
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import splatreg  # noqa: E402
from splatreg.core.types import Gaussians, RegisterResult  # noqa: E402
from splatreg.core.torch_compat import (  # noqa: E402
    to_jax, to_torch, torch_compat, torch_compat_methods, uses_torch,
)

from conftest import SPLATS, require_data  # noqa: E402


def _splat_torch(n=6, dtype=torch.float32, seed=0, extras=False):
    gen = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, dtype=dtype, generator=gen)
    return Gaussians(
        torch.randn(n, 3, dtype=dtype, generator=gen), q / q.norm(dim=1, keepdim=True),
        torch.rand(n, 3, dtype=dtype, generator=gen) + 0.1, torch.randn(n, dtype=dtype, generator=gen),
        torch.rand(n, 4, 3, dtype=dtype, generator=gen), False,
        {"ids": torch.arange(n)} if extras else None,
    )


def _ptr(a) -> int:
    return a.unsafe_buffer_pointer()


# --------------------------------------------------------------------------- conversions


@pytest.mark.parametrize(
    "dtype", [torch.float32, torch.float64, torch.float16, torch.int32, torch.int64,
              torch.uint8, torch.bool],
)
def test_round_trip_preserves_values_and_dtype(dtype):
    t = (torch.arange(24).reshape(2, 3, 4) % 7).to(dtype)
    a = to_jax(t)
    assert isinstance(a, jax.Array) and a.shape == (2, 3, 4)
    assert str(a.dtype) == str(t.dtype).removeprefix("torch.")
    np.testing.assert_array_equal(np.asarray(a), t.numpy())
    assert to_torch(a).dtype == t.dtype  # no cast needed: the dtype itself survives
    back = to_torch(a, like=t)
    assert isinstance(back, torch.Tensor) and back.dtype == t.dtype and back.device == t.device
    assert torch.equal(back, t)


def test_dlpack_is_zero_copy_both_ways():
    t = torch.arange(12, dtype=torch.float32).reshape(4, 3)
    a = to_jax(t)
    assert _ptr(a) == t.data_ptr()
    t[0, 0] = 42.0  # the JAX array views the same memory
    assert float(np.asarray(a)[0, 0]) == 42.0
    b = jnp.arange(6, dtype=jnp.float32) * 2.0
    tb = to_torch(b)
    assert tb.data_ptr() == _ptr(b)
    np.testing.assert_array_equal(tb.numpy(), np.asarray(b))


def test_requires_grad_noncontiguous_and_offset_tensors_convert_by_value():
    base = torch.arange(30, dtype=torch.float64).reshape(5, 6)
    for t in (base.clone().requires_grad_(True), base.T, base[1:, 2:], base[:, ::2]):
        a = to_jax(t)
        np.testing.assert_array_equal(np.asarray(a), t.detach().numpy())


def test_dlpack_failure_falls_back_to_host_copy(monkeypatch):
    def refuse(_):
        raise RuntimeError("no dlpack here")

    monkeypatch.setattr(jax.dlpack, "from_dlpack", refuse)
    t = torch.linspace(0, 1, 7)
    a = to_jax(t)
    assert isinstance(a, jax.Array) and a.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(a), t.numpy())


def test_to_torch_recurses_and_follows_like():
    like = torch.zeros(1, dtype=torch.float64)
    res = RegisterResult(
        jnp.eye(4, dtype=jnp.float32), 1.0, True,
        {"cost": jnp.ones(3, jnp.float32), "n_iters": jnp.asarray(5, jnp.int32), "quality": "full",
         "rmse": 0.5, "hist": [np.arange(3.0)], "nested": {"mask": jnp.array([True, False])}},
    )
    out = to_torch(res, like=like)
    assert isinstance(out, RegisterResult)
    assert out.T.dtype == torch.float64 and out.info["cost"].dtype == torch.float64
    assert out.info["n_iters"].dtype == torch.int32  # integers keep their kind
    assert out.info["nested"]["mask"].dtype == torch.bool
    assert out.info["hist"][0].dtype == torch.float64 and isinstance(out.info["hist"], list)
    assert out.scale == 1.0 and type(out.scale) is float and out.converged is True
    assert out.info["quality"] == "full" and type(out.info["rmse"]) is float
    assert list(out.info) == list(res.info)  # key order kept
    with pytest.raises(ValueError, match="floating torch dtype"):
        to_torch(res, dtype=torch.int64)


def test_uses_torch_and_untouched_trees():
    g = _splat_torch()
    assert uses_torch(g) and uses_torch([1, {"a": (g,)}]) and uses_torch(torch.float32)
    assert uses_torch({"d": torch.device("cpu")})
    plain = {"a": [jnp.ones(2), np.zeros(3)], "b": 1.0}
    assert not uses_torch(plain)
    assert to_jax(plain) is plain  # nothing to convert: same object back


def test_gaussians_with_torch_leaves_to_jax():
    g = _splat_torch(extras=True)
    gj = to_jax(g)
    assert isinstance(gj, Gaussians) and gj.log_scales is False
    for f in ("means", "quats", "scales", "opacities", "colors"):
        assert isinstance(getattr(gj, f), jax.Array)
        np.testing.assert_array_equal(np.asarray(getattr(gj, f)), getattr(g, f).numpy())
    assert gj.extras["ids"].dtype == jnp.int64
    assert _ptr(gj.means) == g.means.data_ptr()


# --------------------------------------------------------------------------- the decorator


@torch_compat
def _affine(points, T, *, scale=2.0, extra=None):
    """Apply T to points."""
    assert isinstance(points, jax.Array) or isinstance(points, np.ndarray)
    p = jnp.asarray(points)
    out = p @ jnp.asarray(T)[:3, :3].T + jnp.asarray(T)[:3, 3]
    return out * scale, {"count": jnp.asarray(p.shape[0]), "label": "ok", "k": 3}


def test_decorator_converts_inputs_and_outputs():
    p = torch.randn(10, 3, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    out, info = _affine(p, T)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    torch.testing.assert_close(out, (p + T[:3, 3]) * 2.0)
    assert isinstance(info["count"], torch.Tensor) and int(info["count"]) == 10
    assert info["label"] == "ok" and info["k"] == 3


def test_decorator_keeps_metadata_and_is_idempotent():
    assert _affine.__name__ == "_affine" and _affine.__doc__ == "Apply T to points."
    assert list(inspect.signature(_affine).parameters) == ["points", "T", "scale", "extra"]
    assert torch_compat(_affine) is _affine


def test_non_torch_calls_return_jax_and_numpy_unchanged():
    @torch_compat
    def ident(x, y=None):
        return x, y

    a, n = jnp.ones((2, 3)), np.zeros(4)
    out = ident(a, y=n)
    assert out[0] is a and out[1] is n
    out, info = _affine(np.ones((3, 3), np.float32), jnp.eye(4))
    assert isinstance(out, jax.Array) and isinstance(info["count"], jax.Array)


def test_output_dtype_from_first_float_input_and_ints_keep_kind():
    @torch_compat
    def f(idx, x):
        return jnp.asarray(x, jnp.float64) + 1, jnp.asarray(idx), np.arange(3)

    y, i, r = f(torch.tensor([0, 1], dtype=torch.int64), torch.ones(2, dtype=torch.float32))
    assert y.dtype == torch.float32 and i.dtype == torch.int64 and r.dtype == torch.int64
    assert torch.equal(y, torch.full((2,), 2.0))


def test_float64_without_x64_is_narrowed_then_cast_back():
    seen = {}

    @torch_compat
    def f(x, *, dtype=np.float32):
        seen["dtype"], seen["in"] = np.dtype(dtype), x.dtype
        return x * 2, jnp.ones(2, dtype)

    with jax.enable_x64(False):
        y, z = f(torch.full((3,), 1.5, dtype=torch.float64))
        assert seen["in"] == jnp.float32
        assert y.dtype == torch.float64 and torch.equal(y, torch.full((3,), 3.0, dtype=torch.float64))
        _, z = f(torch.zeros(1), dtype=torch.float64)
        assert seen["dtype"] == np.float32 and z.dtype == torch.float64
    y, _ = f(torch.full((3,), 1.5, dtype=torch.float64))  # x64 on: float64 straight through
    assert seen["in"] == jnp.float64 and y.dtype == torch.float64


def test_dtype_and_device_keywords_mark_a_torch_call():
    seen = {}

    @torch_compat
    def load(path, device=None, dtype=np.float32):
        seen.update(device=device, dtype=dtype)
        return Gaussians(jnp.zeros((2, 3), dtype), jnp.ones((2, 4), dtype),
                         jnp.ones((2, 3), dtype), jnp.zeros(2, dtype))

    g = load("x.ply", device="cpu", dtype=torch.float32)
    assert isinstance(g.means, torch.Tensor) and g.means.dtype == torch.float32
    assert g.means.device == torch.device("cpu")
    assert seen == {"device": None, "dtype": np.dtype(np.float32)}
    g = load("x.ply", device=torch.device("cpu"))
    assert isinstance(g.quats, torch.Tensor) and seen["device"] is None
    g = load("x.ply", None, torch.float64)  # positional dtype counts too
    assert g.scales.dtype == torch.float64 and seen["dtype"] == np.float64
    g = load("x.ply", device="cpu")  # a device string alone is not a torch call
    assert isinstance(g.means, jax.Array) and seen["device"] == "cpu"


def test_errors_propagate_unchanged():
    @torch_compat
    def bad(x):
        raise ValueError("points: expected (N, 3), got shape (2,)")

    with pytest.raises(ValueError, match="expected"):
        bad(torch.zeros(2))


def test_torch_compat_methods():
    class Index:
        def __init__(self, points, cell=1.0):
            assert isinstance(points, jax.Array)
            self.points = points

        def nearest(self, q):
            assert isinstance(q, jax.Array)
            d = jnp.linalg.norm(q[:, None] - self.points[None], axis=-1)
            return jnp.min(d, axis=1), jnp.argmin(d, axis=1)

        @staticmethod
        def count(q):
            return jnp.asarray(q).shape[0] + jnp.zeros(())

        @classmethod
        def build(cls, points):
            return cls(points)

        @property
        def n(self):
            return self.points.shape[0]

    assert torch_compat_methods(Index, ["__init__", "nearest", "count", "build"]) is Index
    pts = torch.tensor([[0.0, 0, 0], [1, 0, 0]])
    idx = Index.build(pts)
    assert isinstance(idx.points, jax.Array)
    d, i = idx.nearest(torch.tensor([[0.9, 0.0, 0.0]]))
    assert isinstance(d, torch.Tensor) and i.tolist() == [1]
    assert isinstance(Index.count(torch.zeros(4, 3)), torch.Tensor)
    d, _ = idx.nearest(jnp.zeros((1, 3), jnp.float32))
    assert isinstance(d, jax.Array)
    with pytest.raises(TypeError, match="not a method"):
        torch_compat_methods(Index, ["n"])
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        torch_compat_methods(names=["nope"])(Index)


# --------------------------------------------------------------------------- the flat surface


def test_flat_surface_wraps_functions_not_classes():
    from splatreg.core import types

    assert splatreg.concat_gaussians.__wrapped__ is types.concat_gaussians
    assert splatreg.Gaussians is types.Gaussians and splatreg.RegisterResult is types.RegisterResult
    assert splatreg.core.torch_compat.torch_compat is torch_compat
    g = splatreg.concat_gaussians([_splat_torch(4, torch.float64), _splat_torch(3, torch.float64)])
    assert isinstance(g.means, torch.Tensor) and g.means.dtype == torch.float64 and len(g) == 7


def test_every_exported_function_is_wrapped_and_classes_are_not():
    import importlib

    for name, module in splatreg._EXPORTS.items():
        if name in splatreg._SUBMODULES:  # the submodule shadows it once imported
            continue
        raw = getattr(importlib.import_module(module), name)
        flat = getattr(splatreg, name)
        if isinstance(raw, type) or not callable(raw):
            assert flat is raw, name
        else:
            assert getattr(flat, "__splatreg_torch_compat__", False), name
            assert flat.__name__ == raw.__name__ and flat.__doc__ == raw.__doc__, name


def test_fast_path_never_imports_torch():
    code = (
        "import sys, jax.numpy as jnp, splatreg\n"
        "g = splatreg.Gaussians(jnp.zeros((2, 3)), jnp.ones((2, 4)), jnp.ones((2, 3)), jnp.zeros(2))\n"
        "out = splatreg.concat_gaussians([g, g])\n"
        "assert splatreg.concat_gaussians.__splatreg_torch_compat__\n"
        "assert type(out.means).__module__.startswith('jax'), type(out.means)\n"
        "sys.exit(3 if 'torch' in sys.modules else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def _flat(name):
    try:
        return getattr(splatreg, name)
    except AttributeError:
        pytest.skip(f"splatreg.{name} is not exported yet")


def test_torch_users_script_load_transform_save(tmp_path):
    path = require_data(SPLATS["fruit"])
    load_ply, save_ply, apply_transform = (_flat(n) for n in ("load_ply", "save_ply", "apply_transform"))
    g = load_ply(path, dtype=torch.float32)
    same = tmp_path / "same.ply"
    save_ply(g, same)  # torch-backed round trip stays byte-exact
    assert same.read_bytes() == path.read_bytes()
    for f in ("means", "quats", "scales", "opacities"):
        assert isinstance(getattr(g, f), torch.Tensor) and getattr(g, f).dtype == torch.float32
    assert g.log_scales
    c, s = np.cos(0.3), np.sin(0.3)
    T = torch.tensor([[c, -s, 0, 0.5], [s, c, 0, -1.0], [0, 0, 1, 2.0], [0, 0, 0, 1]],
                     dtype=torch.float32)
    g2 = apply_transform(g, T)
    assert isinstance(g2.means, torch.Tensor) and g2.means.dtype == torch.float32
    torch.testing.assert_close(g2.means, g.means @ T[:3, :3].T + T[:3, 3], atol=1e-4, rtol=1e-5)
    out = tmp_path / "moved.ply"
    save_ply(g2, out)
    g3 = load_ply(out, device="cpu", dtype=torch.float32)
    assert isinstance(g3.means, torch.Tensor)
    torch.testing.assert_close(g3.means, g2.means)
    torch.testing.assert_close(g3.opacities.reshape(-1), g2.opacities.reshape(-1))


def _small_torch_pair(n=2000):
    synthetic = pytest.importorskip("splatreg.synthetic")
    tgt = synthetic.asymmetric_object(n, seed=1)
    c, s = np.cos(0.1), np.sin(0.1)
    T_gt = np.array([[c, -s, 0, 0.05], [s, c, 0, -0.02], [0, 0, 1, 0.03], [0, 0, 0, 1]])
    src = synthetic.transform_gaussians(synthetic.asymmetric_object(n, seed=2), np.linalg.inv(T_gt))
    return to_torch(tgt, dtype=torch.float32), to_torch(src, dtype=torch.float32), T_gt


@pytest.mark.slow  # two registrations: compile-bound (~10 s CPU each on this machine)
def test_torch_users_script_register_and_merge(tmp_path):
    register, merge, save_ply, load_ply = (_flat(n) for n in ("register", "merge", "save_ply",
                                                               "load_ply"))
    tgt, src, T_gt = _small_torch_pair()
    res = register(tgt, src, max_iters=30)
    assert isinstance(res.T, torch.Tensor) and res.T.dtype == torch.float32
    np.testing.assert_allclose(res.T.numpy(), T_gt, atol=2e-2)
    arrays = [v for v in res.info.values() if isinstance(v, (torch.Tensor, np.ndarray, jax.Array))]
    assert all(isinstance(v, torch.Tensor) for v in arrays)
    fused = merge([tgt, src], init=None, max_iters=30)
    assert isinstance(fused.means, torch.Tensor) and fused.means.dtype == torch.float32
    assert len(tgt) <= len(fused) <= len(tgt) + len(src)
    out = tmp_path / "fused.ply"
    save_ply(fused, out)
    back = load_ply(out, dtype=torch.float32)
    torch.testing.assert_close(back.means, fused.means)


def test_gaussians_extras_keep_their_dtype_both_ways():
    @torch_compat
    def ident(g):
        assert isinstance(g.means, jax.Array)
        assert all(isinstance(v, np.ndarray) for v in g.extras.values())
        return g

    g = _splat_torch(4, torch.float32)
    g = g.replace(extras={"_raw_x": torch.arange(4, dtype=torch.float64), "ids": torch.arange(4),
                          "_layout": torch.zeros(4, 0, dtype=torch.uint8)})
    with jax.enable_x64(False):  # extras are not narrowed even without x64
        out = ident(g)
    assert out.means.dtype == torch.float32
    assert {k: v.dtype for k, v in out.extras.items()} == {
        "_raw_x": torch.float64, "ids": torch.int64, "_layout": torch.uint8}
    assert torch.equal(out.extras["_raw_x"], g.extras["_raw_x"])
    gj = Gaussians(jnp.zeros((2, 3)), jnp.ones((2, 4)), jnp.ones((2, 3)), jnp.zeros(2),
                   extras={"nx": np.ones(2, np.float64)})
    assert to_torch(gj, dtype=torch.float16).extras["nx"].dtype == torch.float64


def _flat_cases():
    """name -> call(fn, g, pts) on the flat surface; results compared torch vs JAX."""
    return {
        "voxel_dedupe": lambda f, g, p: f(g, 0.05),
        "knn_dedupe": lambda f, g, p: f(g, 0.03),
        "auto_voxel_size": lambda f, g, p: f(g),
        "auto_knn_radius": lambda f, g, p: f(g),
        "gaussian_sdf": lambda f, g, p: f(g, p, sigma=0.05),
        "gaussian_sdf_grad": lambda f, g, p: f(g, p, sigma=0.05),
        "estimate_anchor_normals": lambda f, g, p: f(g.means, 8),
        "to_gsplat": lambda f, g, p: f(g),
        "concat_gaussians": lambda f, g, p: f([g, g]),
    }


def _leaves(x):
    if isinstance(x, Gaussians):
        return [x.means, x.quats, x.scales, x.opacities, x.colors]
    if isinstance(x, dict):
        return [v for k, v in sorted(x.items()) if v is not None]
    return list(x) if isinstance(x, (tuple, list)) else [x]


_SLOW_FLAT = {"knn_dedupe", "gaussian_sdf"}  # compile-heavy; the rest cover the same wrapper


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.slow) if n in _SLOW_FLAT else n for n in sorted(_flat_cases())
])
def test_flat_surface_function_with_torch_matches_jax(name):
    synthetic = pytest.importorskip("splatreg.synthetic")
    fn = _flat(name)
    g = synthetic.asymmetric_object(300, seed=3)
    pts = jnp.asarray(np.asarray(g.means)[:50] + 0.02, jnp.float32)
    call = _flat_cases()[name]
    ref = call(fn, g, pts)
    got = call(fn, to_torch(g), to_torch(pts))
    for r, t in zip(_leaves(ref), _leaves(got)):
        if isinstance(r, float):
            assert type(t) is float and t == r
            continue
        assert isinstance(t, torch.Tensor), (name, type(t))
        if t.is_floating_point():
            assert t.dtype == torch.float32
        np.testing.assert_allclose(t.numpy(), np.asarray(r), rtol=1e-6, atol=1e-6)


# the functions the API reference documents at their module paths
_DOCUMENTED = [
    "splatreg.pipelines.register.register", "splatreg.pipelines.register.merge", "splatreg.pipelines.bundle.bundle_register",
    "splatreg.pipelines.bundle.pairwise_consistency", "splatreg.pipelines.object_pose.estimate_object_pose",
    "splatreg.pipelines.object_pose.add_metric", "splatreg.pipelines.object_pose.adds_metric",
    "splatreg.pipelines.object_pose.add_auc", "splatreg.pipelines.camera_loc.localize_camera",
    "splatreg.pipelines.camera_loc.coarse_localize_camera", "splatreg.io.load_ply", "splatreg.io.save_ply",
    "splatreg.io.from_gsplat", "splatreg.io.to_gsplat",
    "splatreg.geometry.gaussian_sdf.gaussian_sdf",
    "splatreg.geometry.gaussian_sdf.gaussian_sdf_grad", "splatreg.pipelines.fuse.voxel_dedupe",
    "splatreg.pipelines.fuse.knn_dedupe", "splatreg.pipelines.fuse.auto_voxel_size", "splatreg.pipelines.fuse.auto_knn_radius",
    "splatreg.search.index.build_index",
]


@pytest.mark.parametrize("path", _DOCUMENTED)
def test_documented_module_paths_are_the_torch_compatible_functions(path):
    import importlib

    module, name = path.rsplit(".", 1)
    fn = getattr(importlib.import_module(module), name)
    assert getattr(fn, "__splatreg_torch_compat__", False), path
    assert getattr(splatreg, name) is fn  # the flat name is the same object


def test_documented_classes_wrap_their_array_methods():
    from splatreg.pipelines import register as reg
    from splatreg.pipelines.register import Tracker
    from splatreg.pipelines.object_pose import ObjectPoseEstimator
    from splatreg.search.index import SpatialIndex

    for cls, names in ((SpatialIndex, ["__init__", "knn", "knn_batch", "radius", "radius_batch",
                                       "region"]),
                       (ObjectPoseEstimator, ["__init__"]), (Tracker, ["__init__"])):
        for n in names:
            assert getattr(getattr(cls, n), "__splatreg_torch_compat__", False), (cls, n)
    # Tracker.track keeps its pose in the caller's framework, so it runs each solve through the
    # wrapped module function (torch in, torch out) rather than being wrapped itself
    assert getattr(reg._track_frame, "__splatreg_torch_compat__", False)
    assert "_track_frame(self" in inspect.getsource(Tracker.track)


def test_functional_stays_pure_jax():
    import splatreg.functional as F

    wrapped = [n for n in dir(F) if getattr(getattr(F, n), "__splatreg_torch_compat__", False)]
    assert wrapped == []


def test_module_level_validation_names_a_torch_array():
    from splatreg.core.types import validate_gaussians

    g = _splat_torch()
    with pytest.raises(TypeError, match="torch_compat"):
        validate_gaussians(g)
    assert isinstance(splatreg.validate_gaussians(g).means, torch.Tensor)  # the flat one converts


def test_result_classes_come_back_as_tensors():
    from splatreg.pipelines.bundle import BundleResult
    from splatreg.pipelines.object_pose import ObjectPose

    op = to_torch(ObjectPose(np.eye(4), 1.0, True, {"ambiguity": {"s": np.ones(2)}}))
    assert isinstance(op.T, torch.Tensor) and op.T is op.T_SO
    assert isinstance(op.info["ambiguity"]["s"], torch.Tensor)
    z = np.zeros(0)
    br = to_torch(BundleResult(np.tile(np.eye(4), (2, 1, 1)), [(0, 1)], {(0, 1): np.eye(4)}, z,
                               z, [], 0.0, 0.0, np.tile(np.eye(4), (2, 1, 1)), 0.0, 0.0, 1.0, 3,
                               True, 0.0))
    assert isinstance(br.poses, torch.Tensor) and isinstance(br.rel[(0, 1)], torch.Tensor)
    assert br.edges == [(0, 1)] and br.n_iters == 3
