"""splatreg.program_store: traced programs exported to disk and loaded by later processes."""
import logging
import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from splatreg import program_store as ps
from splatreg.residuals import ICP
from splatreg.residuals import Huber


class _Config(eqx.Module):
    scale: jax.Array
    power: int = eqx.field(static=True)


def _f(x, cfg, *, offset):
    return {"y": cfg.scale * x ** cfg.power + offset, "n": jnp.sum(x > 0)}


@pytest.fixture
def store_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("SPLATREG_CACHE_DIR", str(tmp_path))
    return tmp_path / "programs"


def _args(n=5, power=2):
    return (jnp.linspace(-1.0, 1.0, n), _Config(jnp.asarray(3.0), power))


def _expected(x, cfg, offset):
    return eqx.filter_jit(_f)(x, cfg, offset=offset)


def _files(folder):
    return sorted(p.name for p in folder.glob("*" + ps._SUFFIX)) if folder.exists() else []


def test_first_call_exports_and_matches_filter_jit(store_dir):
    prog = ps.StoredProgram(_f, name="test._f")
    x, cfg = _args()
    out = prog(x, cfg, offset=1)
    ref = _expected(x, cfg, 1)
    np.testing.assert_array_equal(out["y"], ref["y"])
    assert int(out["n"]) == int(ref["n"])
    assert len(_files(store_dir)) == 1
    # same key again: no new file; new static values or shapes: one file each
    prog(x * 2, cfg, offset=1)
    assert len(_files(store_dir)) == 1
    prog(x, _Config(jnp.asarray(3.0), 3), offset=1)
    prog(*_args(n=7), offset=1)
    prog(x, cfg, offset=2)
    assert len(_files(store_dir)) == 4


def test_a_new_object_loads_from_disk_without_tracing(store_dir, monkeypatch):
    x, cfg = _args()
    ps.StoredProgram(_f, name="test._f")(x, cfg, offset=1)

    def no_export(*a, **k):
        raise AssertionError("traced again")

    monkeypatch.setattr(jax.export, "export", no_export)
    out = ps.StoredProgram(_f, name="test._f")(x + 1, cfg, offset=1)
    np.testing.assert_allclose(out["y"], _expected(x + 1, cfg, 1)["y"])


def test_another_process_loads_the_stored_program(tmp_path):
    script = textwrap.dedent("""
        import sys, jax, jax.numpy as jnp
        from splatreg import program_store as ps
        if sys.argv[1] == "load":
            def no_export(*a, **k):
                raise SystemExit("traced again")
            jax.export.export = no_export
        def g(x, k):
            return jnp.cumsum(x) * k
        out = ps.StoredProgram(g, name="test.g")(jnp.arange(6.0), 3)
        print(float(out[-1]))
    """)
    env = {**os.environ, "SPLATREG_CACHE_DIR": str(tmp_path)}
    outs = [subprocess.run([sys.executable, "-c", script, mode], env=env, capture_output=True,
                           text=True, timeout=120) for mode in ("export", "load")]
    for r in outs:
        assert r.returncode == 0, r.stderr[-2000:]
    assert [r.stdout.strip() for r in outs] == ["45.0", "45.0"]
    assert len(_files(tmp_path / "programs")) == 1


def test_unreadable_file_is_rebuilt(store_dir, caplog):
    x, cfg = _args()
    ps.StoredProgram(_f, name="test._f")(x, cfg, offset=1)
    (path,) = store_dir.glob("*" + ps._SUFFIX)
    path.write_bytes(b"truncated")
    with caplog.at_level(logging.WARNING, logger="splatreg.program_store"):
        out = ps.StoredProgram(_f, name="test._f")(x, cfg, offset=1)
    assert "unreadable stored program" in caplog.text
    np.testing.assert_array_equal(out["y"], _expected(x, cfg, 1)["y"])
    assert path.stat().st_size > 1000  # written again, whole
    assert not list(store_dir.glob(".tmp-*"))


def test_trim_leaves_files_being_written(tmp_path):
    part = tmp_path / ".tmp-abc.part"
    part.write_bytes(b"x" * 500)
    (tmp_path / ("a" + ps._SUFFIX)).write_bytes(b"x" * 100)
    ps.trim(tmp_path, max_bytes=0)
    assert part.exists() and _files(tmp_path) == []


def test_off_unkeyable_and_traced_calls_run_plain(store_dir, monkeypatch):
    x, cfg = _args()
    prog = ps.StoredProgram(_f, name="test._f")
    # a static closure has no stable description: not stored, same answer
    scale = 2.0
    closure = ps.StoredProgram(lambda v, fn: fn(v), name="test.closure")
    np.testing.assert_allclose(closure(x, lambda v: v * scale), x * scale)
    # under a transformation the inputs are tracers: the plain filter_jit runs
    ys = jax.vmap(lambda v: prog(v, cfg, offset=1)["y"])(jnp.stack([x, x + 1]))
    np.testing.assert_allclose(ys[1], _expected(x + 1, cfg, 1)["y"])
    assert _files(store_dir) == []
    monkeypatch.setenv("SPLATREG_CACHE_DIR", "off")
    assert ps.program_folder() is None
    np.testing.assert_array_equal(prog(x, cfg, offset=1)["y"], _expected(x, cfg, 1)["y"])
    assert not store_dir.exists()


def test_describe_static_is_exact_and_refuses_unstable_values():
    d = ps.describe_static
    assert d(ICP()) == d(ICP())
    assert d(ICP()) != d(ICP(point_to_plane=True))
    assert d(ICP(robust=Huber(0.1))) != d(ICP(robust=Huber(0.2)))
    assert d((1, 2)) != d([1, 2]) != d((1.0, 2.0))
    assert d(True) != d(1)
    assert d({"b": 1, "a": 2}) == d({"a": 2, "b": 1})
    assert d(np.arange(3)) != d(np.arange(3) + 1)
    for bad in (object(), lambda v: v, logging.getLogger("x")):
        with pytest.raises(ps.Unkeyable):
            d(bad)


def test_key_is_the_same_in_another_process():
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp
        jax.config.update("jax_enable_x64", True)
        from splatreg import program_store as ps
        from splatreg.residuals import ICP
        leaves, tree = jax.tree_util.tree_flatten(((jnp.ones((4, 3)), ICP(), 8), {"k": 2}))
        print(ps.program_key("n", tree, leaves))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    leaves, tree = jax.tree_util.tree_flatten(((jnp.ones((4, 3)), ICP(), 8), {"k": 2}))
    assert out.stdout.strip() == ps.program_key("n", tree, leaves)
    other = jax.tree_util.tree_flatten(((jnp.ones((4, 3), jnp.float32), ICP(), 8), {"k": 2}))
    assert ps.program_key("n", other[1], other[0]) != ps.program_key("n", tree, leaves)


def test_trim_drops_the_least_recently_used_files(tmp_path):
    for i, name in enumerate("abcd"):
        path = tmp_path / (name + ps._SUFFIX)
        path.write_bytes(b"x" * 100)
        os.utime(path, (1000 + i, 1000 + i))  # a oldest ... d newest
    (tmp_path / "notes.txt").write_bytes(b"y" * 1000)  # not a program file: left alone
    ps.trim(tmp_path, max_bytes=250)
    assert _files(tmp_path) == ["c" + ps._SUFFIX, "d" + ps._SUFFIX]
    assert (tmp_path / "notes.txt").exists()
    ps.trim(tmp_path, max_bytes=1000)  # under the bound: nothing goes
    assert len(_files(tmp_path)) == 2


def test_a_load_marks_the_file_as_recently_used(store_dir):
    x, cfg = _args()
    ps.StoredProgram(_f, name="test._f")(x, cfg, offset=1)
    (path,) = store_dir.glob("*" + ps._SUFFIX)
    os.utime(path, (1000, 1000))
    ps.StoredProgram(_f, name="test._f")(x, cfg, offset=1)
    assert path.stat().st_mtime > 1000
