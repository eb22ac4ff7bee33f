"""splatreg.io: exact PLY round trips, byte orders / ASCII, atomic writes, bad files, gsplat."""
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.lib.recfunctions import repack_fields
from plyfile import PlyData, PlyElement

import splatreg.io.ply as sio
from conftest import SPLATS, require_data
from splatreg.core.types import Gaussians, concat_gaussians
from splatreg.io import from_gsplat, load_ply, save_ply, to_gsplat
from splatreg.geometry.sh import SH_C0
from splatreg.geometry.transform import apply_transform


def vertex_bytes(path) -> bytes:
    data = Path(path).read_bytes()
    return data[data.index(b"end_header\n") + len(b"end_header\n"):]


def raw_vertex(path) -> np.ndarray:
    return np.array(PlyData.read(str(path))["vertex"].data)


def write_ply(path, arr, **kw):
    PlyData([PlyElement.describe(arr, "vertex")], **kw).write(str(path))
    return path


def select(arr, names):
    return repack_fields(arr[list(names)])


def assert_same_splat(a: Gaussians, b: Gaussians):
    for f in ("means", "quats", "scales", "opacities", "colors"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), f)
    assert a.log_scales == b.log_scales
    assert sorted(a.extras) == sorted(b.extras)
    for k in a.extras:
        np.testing.assert_array_equal(np.asarray(a.extras[k]), np.asarray(b.extras[k]), k)


@pytest.fixture(scope="module")
def fruit_small(tmp_path_factory):
    """First 200 rows of the fruit splat (SH3 + an extra 'transform' property), little endian."""
    arr = raw_vertex(require_data(SPLATS["fruit"]))[:200]
    return write_ply(tmp_path_factory.mktemp("fruit") / "small.ply", arr), arr


# --------------------------------------------------------------------------- real splats


@pytest.mark.parametrize("name", ["donut", "kacytran", "fruit"])
def test_real_splat_loads_stored_values_and_round_trips_exactly(tmp_path, name):
    path = require_data(SPLATS[name])
    raw = raw_vertex(path)
    g = load_ply(path)
    n = len(raw)
    assert len(g) == n and g.log_scales and g.means.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(g.means), np.stack([raw[c] for c in "xyz"], 1))
    np.testing.assert_array_equal(np.asarray(g.opacities), raw["opacity"])
    np.testing.assert_array_equal(np.asarray(g.scales),
                                  np.stack([raw[f"scale_{i}"] for i in range(3)], 1))
    rot = np.stack([raw[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    unit = rot / np.linalg.norm(rot, axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(g.quats), unit, atol=3e-7)
    dc = np.stack([raw[f"f_dc_{i}"] for i in range(3)], 1)
    if name == "donut":
        assert g.colors.shape == (n, 3)  # DC only -> RGB
        np.testing.assert_allclose(np.asarray(g.colors), 0.5 + SH_C0 * dc, rtol=1e-6)
    else:
        assert g.colors.shape == (n, 16, 3)
        np.testing.assert_array_equal(np.asarray(g.colors[:, 0]), dc)
        # channel-major f_rest: coefficient j of channel c is f_rest_{c*15 + j}
        np.testing.assert_array_equal(np.asarray(g.colors[:, 4, 1]), raw["f_rest_18"])
        np.testing.assert_array_equal(np.asarray(g.colors[:, 15, 2]), raw["f_rest_44"])
        np.testing.assert_array_equal(g.extras["nx"], raw["nx"])
    if name == "fruit":
        np.testing.assert_array_equal(g.extras["transform"], raw["transform"])
    out = tmp_path / "out.ply"
    save_ply(g, out)
    assert vertex_bytes(out) == vertex_bytes(path)
    assert out.read_bytes() == path.read_bytes()  # these headers are canonical too


def test_float64_and_float16_loads_round_trip_exactly(tmp_path):
    path = require_data(SPLATS["kacytran"])
    g64 = load_ply(path, dtype=jnp.float64)
    assert g64.means.dtype == jnp.float64 and g64.colors.dtype == jnp.float64
    save_ply(g64, tmp_path / "a.ply")
    assert vertex_bytes(tmp_path / "a.ply") == vertex_bytes(path)
    g16 = load_ply(path, dtype="float16")  # lossy: the loader keeps every raw group
    assert g16.colors.dtype == np.float16 and "_raw_f_rest" in g16.extras
    save_ply(g16, tmp_path / "b.ply")
    assert vertex_bytes(tmp_path / "b.ply") == vertex_bytes(path)


def test_big_endian_and_ascii_load_identically(tmp_path, fruit_small):
    path, arr = fruit_small
    ref = load_ply(path)
    be = load_ply(write_ply(tmp_path / "be.ply", arr, byte_order=">"))
    txt = load_ply(write_ply(tmp_path / "txt.ply", arr, text=True))
    assert_same_splat(be, ref)
    assert_same_splat(txt, ref)
    for g, name in ((be, "be_out.ply"), (txt, "txt_out.ply")):
        save_ply(g, tmp_path / name)  # written back little endian, same vertex bytes
        assert vertex_bytes(tmp_path / name) == vertex_bytes(path)


def test_mixed_dtypes_and_property_order_are_kept(tmp_path):
    rng = np.random.default_rng(1)
    names = ["opacity", "rot_0", "rot_1", "rot_2", "rot_3", "x", "y", "z", "label",
             "scale_0", "scale_1", "scale_2", "f_dc_0", "f_dc_1", "f_dc_2"]
    dt = [(nm, "<f8" if nm in "xyz" else "<u1" if nm == "label" else "<f4") for nm in names]
    arr = np.zeros(50, dt)
    for nm in names:
        arr[nm] = rng.integers(0, 255, 50) if nm == "label" else rng.normal(size=50)
    path = write_ply(tmp_path / "odd.ply", arr)
    g = load_ply(path)  # float64 x y z loaded as float32: lossy, so raw columns are kept
    assert "_raw_xyz" in g.extras and g.extras["label"].dtype == np.uint8
    save_ply(g, tmp_path / "out.ply")
    assert (tmp_path / "out.ply").read_bytes() == path.read_bytes()


# --------------------------------------------------------------------------- edits keep correct


def test_subset_concat_and_transform_write_their_own_rows(tmp_path):
    path = require_data(SPLATS["kacytran"])
    g = load_ply(path)
    raw = vertex_bytes(path)
    row = len(raw) // len(g)
    sub = g.subset(np.arange(0, len(g), 2))
    save_ply(sub, tmp_path / "sub.ply")
    assert_same_splat(load_ply(tmp_path / "sub.ply"), sub)
    assert vertex_bytes(tmp_path / "sub.ply") == b"".join(
        raw[i * row:(i + 1) * row] for i in range(0, len(g), 2))
    cat = concat_gaussians([g, g.subset(np.arange(10))])
    save_ply(cat, tmp_path / "cat.ply")
    assert vertex_bytes(tmp_path / "cat.ply") == raw + raw[:10 * row]
    T = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], np.float32)
    moved = apply_transform(g.subset(np.arange(16)), T)  # 16 rows: shares test_transform's compile
    save_ply(moved, tmp_path / "moved.ply")
    back = load_ply(tmp_path / "moved.ply")
    np.testing.assert_array_equal(np.asarray(back.means), np.asarray(moved.means))
    np.testing.assert_array_equal(np.asarray(back.colors), np.asarray(moved.colors))
    np.testing.assert_allclose(np.asarray(back.quats), np.asarray(moved.quats), atol=2e-7)


def test_edited_rows_are_written_from_current_values(tmp_path):
    g = load_ply(require_data(SPLATS["donut"]))
    quats = np.array(g.quats)
    quats[:3] = [1.0, 0.0, 0.0, 0.0]
    rgb = np.array(g.colors)
    rgb[5] = [0.25, 0.5, 1.0]
    save_ply(g.replace(quats=jnp.asarray(quats), colors=jnp.asarray(rgb)), tmp_path / "e.ply")
    out = raw_vertex(tmp_path / "e.ply")
    src = raw_vertex(SPLATS["donut"])
    np.testing.assert_array_equal(np.stack([out[f"rot_{i}"] for i in range(4)], 1)[:3],
                                  np.tile([1, 0, 0, 0], (3, 1)))
    np.testing.assert_allclose([out[f"f_dc_{i}"][5] for i in range(3)],
                               (np.array([0.25, 0.5, 1.0]) - 0.5) / SH_C0, rtol=1e-6)
    unchanged = np.ones(len(src), bool)
    unchanged[[0, 1, 2, 5]] = False
    assert out[unchanged].tobytes() == src[unchanged].tobytes()


# --------------------------------------------------------------------------- synthetic splats


@settings(max_examples=12, deadline=None)
@given(n=st.integers(0, 40), k=st.sampled_from([None, 0, 1, 4, 9, 16]),
       log_scales=st.booleans(), seed=st.integers(0, 2**16))
def test_random_splats_round_trip(tmp_path_factory, n, k, log_scales, seed):
    rng = np.random.default_rng(seed)
    colors = (None if k is None else rng.uniform(size=(n, 3)) if k == 0
              else rng.normal(size=(n, k, 3)))
    scales = rng.normal(size=(n, 3)) if log_scales else rng.uniform(0.01, 1, (n, 3))
    g = Gaussians(*(jnp.asarray(a, jnp.float32) for a in (
        rng.normal(size=(n, 3)), rng.normal(size=(n, 4)), scales, rng.normal(size=n))),
        None if colors is None else jnp.asarray(colors, jnp.float32), log_scales,
        {"label": rng.integers(0, 9, n).astype(np.int32), "uv": rng.normal(size=(n, 2))})
    d = tmp_path_factory.mktemp("rt")
    save_ply(g, d / "a.ply")
    back = load_ply(d / "a.ply")
    assert len(back) == n and back.log_scales
    np.testing.assert_array_equal(np.asarray(back.means), np.asarray(g.means))
    np.testing.assert_array_equal(np.asarray(back.opacities), np.asarray(g.opacities))
    q = np.asarray(g.quats, np.float64)
    np.testing.assert_allclose(np.asarray(back.quats), q / np.linalg.norm(q, axis=1)[:, None],
                               atol=3e-7)
    np.testing.assert_allclose(np.asarray(back.linear_scales), np.asarray(g.linear_scales),
                               rtol=1e-6)
    if k is None:
        np.testing.assert_array_equal(np.asarray(back.colors), np.full((n, 3), 0.5, np.float32))
    elif k in (0, 1):
        rgb = np.asarray(g.colors) if k == 0 else 0.5 + SH_C0 * np.asarray(g.colors[:, 0])
        np.testing.assert_allclose(np.asarray(back.colors), rgb, atol=1e-6)
    else:
        np.testing.assert_array_equal(np.asarray(back.colors), np.asarray(g.colors))
    np.testing.assert_array_equal(back.extras["label"], g.extras["label"])
    np.testing.assert_array_equal(back.extras["uv_1"], g.extras["uv"][:, 1])  # float64 kept
    save_ply(back, d / "b.ply")  # a loaded file saved again: identical bytes
    assert (d / "b.ply").read_bytes() == (d / "a.ply").read_bytes()


def test_zero_norm_quaternion_loads_as_identity_and_is_kept(tmp_path, fruit_small):
    _, arr = fruit_small
    arr = arr.copy()
    for i in range(4):
        arr[f"rot_{i}"][3] = 0.0
    path = write_ply(tmp_path / "zq.ply", arr)
    g = load_ply(path)
    np.testing.assert_array_equal(np.asarray(g.quats[3]), [1, 0, 0, 0])
    save_ply(g, tmp_path / "out.ply")
    assert vertex_bytes(tmp_path / "out.ply") == vertex_bytes(path)


# --------------------------------------------------------------------------- atomic writes


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
@pytest.mark.parametrize("existing", [True, False])
def test_interrupted_save_leaves_no_partial_file(tmp_path, monkeypatch, fruit_small, exc, existing):
    g = load_ply(fruit_small[0])
    dest = tmp_path / "dest.ply"
    if existing:
        dest.write_bytes(b"previous content")

    def broken(f, *args):
        f.write(b"ply\nformat binary_little_endian 1.0\n" + b"\0" * 1000)
        raise exc("disk on fire")

    monkeypatch.setattr(sio, "_write_vertex", broken)
    with pytest.raises(exc, match="disk on fire"):
        save_ply(g, dest)
    assert sorted(p.name for p in tmp_path.iterdir()) == (["dest.ply"] if existing else [])
    if existing:
        assert dest.read_bytes() == b"previous content"


def test_save_creates_parents_and_respects_umask(tmp_path):
    g = load_ply(require_data(SPLATS["fruit"])).subset(np.arange(5))
    dest = tmp_path / "a" / "b" / "out.ply"
    old = os.umask(0o022)
    try:
        save_ply(g, dest)
    finally:
        os.umask(old)
    assert dest.stat().st_mode & 0o777 == 0o644
    assert [p.name for p in dest.parent.iterdir()] == ["out.ply"]


# --------------------------------------------------------------------------- bad files / inputs


def test_bad_files_raise_with_path_and_reason(tmp_path, fruit_small):
    path, arr = fruit_small
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_ply(tmp_path / "nope.ply")
    with pytest.raises(ValueError, match="is a directory"):
        load_ply(tmp_path)
    data = path.read_bytes()
    cases = {
        "trunc.ply": (data[: len(data) // 2], "truncated"),
        "header.ply": (data[:200], "bad header"),
        "text.ply": (b"hello, not a splat\n", "not a PLY"),
        "empty.ply": (b"", "not a PLY"),
        "junk.ply": (bytes(range(256)) * 4, "not a PLY"),
    }
    for name, (content, why) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=why) as err:
            load_ply(tmp_path / name)
        assert name in str(err.value)
    keep = [nm for nm in arr.dtype.names if nm not in ("rot_2", "opacity")]
    write_ply(tmp_path / "norot.ply", select(arr, keep))
    why = r"norot\.ply.*missing vertex properties \['opacity', 'rot_2'\]"
    with pytest.raises(ValueError, match=why):
        load_ply(tmp_path / "norot.ply")
    bad_rest = {"gap.ply": ("f_rest_7", "gaps"), "three.ply": ("f_rest_44", "multiple of 3")}
    for name, (drop, why) in bad_rest.items():
        write_ply(tmp_path / name, select(arr, [n for n in arr.dtype.names if n != drop]))
        with pytest.raises(ValueError, match=why):
            load_ply(tmp_path / name)
    sq = [n for n in arr.dtype.names if not (n.startswith("f_rest_") and int(n[7:]) >= 15)]
    write_ply(tmp_path / "k6.ply", select(arr, sq))
    with pytest.raises(ValueError, match="K=6"):
        load_ply(tmp_path / "k6.ply")
    face = PlyElement.describe(np.zeros(2, [("a", "f4")]), "face")
    PlyData([face]).write(str(tmp_path / "noverts.ply"))
    with pytest.raises(ValueError, match="no 'vertex' element"):
        load_ply(tmp_path / "noverts.ply")


def test_dtype_and_device_arguments(fruit_small):
    path, _ = fruit_small
    cpu = jax.devices("cpu")[0]
    for dev in (None, "cpu", cpu):
        g = load_ply(path, device=dev)
        assert cpu in g.means.devices()
    assert load_ply(path, dtype=np.float64).quats.dtype == jnp.float64
    with pytest.raises(ValueError, match="floating"):
        load_ply(path, dtype=np.int32)
    with pytest.raises(ValueError, match="not a dtype"):
        load_ply(path, dtype="floaty")
    with pytest.raises(ValueError, match="device"):
        load_ply(path, device="tpu:7")
    with pytest.raises(ValueError, match="device"):
        load_ply(path, device=3)


def test_save_rejects_bad_input(tmp_path, fruit_small):
    g = load_ply(fruit_small[0])
    with pytest.raises(ValueError, match="means"):
        save_ply(g.replace(means=g.means[:, :2]), tmp_path / "a.ply")
    with pytest.raises(ValueError, match="non-finite"):
        save_ply(g.replace(scales=g.scales.at[0, 0].set(jnp.nan)), tmp_path / "a.ply")
    with pytest.raises(ValueError, match="collides"):
        save_ply(g.replace(extras={"x": np.zeros(len(g))}), tmp_path / "a.ply")
    with pytest.raises(ValueError, match="collides"):
        save_ply(g.replace(extras={"f_rest_99": np.zeros(len(g))}), tmp_path / "a.ply")
    with pytest.raises(ValueError, match="valid PLY name"):
        save_ply(g.replace(extras={"my label": np.zeros(len(g))}), tmp_path / "a.ply")
    with pytest.raises(ValueError, match="no PLY property type"):
        save_ply(g.replace(extras={"big": np.zeros(len(g), np.int64)}), tmp_path / "a.ply")
    with pytest.raises(ValueError, match="is a directory"):
        save_ply(g, tmp_path)
    assert not list(tmp_path.iterdir())


def test_save_encodes_rgb_linear_scales_and_reserved_keys(tmp_path):
    n = 4
    rgb = np.array([[0.5, 0.5, 0.5], [1, 0, 0], [0, 1, 0], [0.2, 0.3, 0.4]], np.float32)
    g = from_gsplat(np.ones((n, 3), np.float32), np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                    np.full((n, 3), 0.1, np.float32), np.zeros((n, 1), np.float32), rgb)
    g = g.replace(extras={"_private": np.zeros(n), "tag": np.arange(n, dtype=np.int16)})
    save_ply(g, tmp_path / "o.ply")
    out = raw_vertex(tmp_path / "o.ply")
    assert out.dtype.names == ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                               "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2",
                               "rot_3", "tag")
    np.testing.assert_allclose(out["f_dc_0"], (rgb[:, 0] - 0.5) / SH_C0, rtol=1e-6)
    np.testing.assert_allclose(out["scale_1"], np.log(0.1), rtol=1e-6)
    assert out["tag"].dtype == np.int16


# --------------------------------------------------------------------------- gsplat


def test_from_to_gsplat():
    rng = np.random.default_rng(3)
    means = jnp.asarray(rng.normal(size=(6, 3)), jnp.float32)
    quats = jnp.asarray(rng.normal(size=(6, 4)), jnp.float32)
    scales = jnp.asarray(rng.uniform(0.1, 1, (6, 3)), jnp.float32)
    opac = jnp.asarray(rng.normal(size=(6, 1)), jnp.float32)
    g = from_gsplat(means, quats, scales, opac)
    assert g.means is means and g.quats is quats and g.opacities.shape == (6,)
    assert not g.log_scales and g.colors is None
    kw = to_gsplat(g)
    assert sorted(kw) == ["means", "opacities", "quats", "scales"]
    lg = from_gsplat(means, quats, jnp.log(scales), opac, colors=jnp.zeros((6, 4, 3)),
                     log_scales=True)
    kw = to_gsplat(lg)
    np.testing.assert_allclose(np.asarray(kw["scales"]), np.asarray(scales), rtol=1e-6)
    assert kw["colors"].shape == (6, 4, 3) and kw["quats"] is quats
    again = from_gsplat(**kw)
    np.testing.assert_allclose(np.asarray(again.scales), np.asarray(scales), rtol=1e-6)
    with pytest.raises(ValueError, match="quats"):
        from_gsplat(means, quats[:, :3], scales, opac)
    with pytest.raises(ValueError, match="colors"):
        from_gsplat(means, quats, scales, opac, colors=jnp.zeros((6, 5, 3)))
