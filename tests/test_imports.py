"""The flat import surface: every exported name resolves; import stays light."""
import subprocess
import sys

import splatreg


def test_every_export_resolves():
    for name in splatreg.__all__:
        assert getattr(splatreg, name) is not None, name


def test_import_does_not_pull_optional_heavy_deps():
    code = (
        "import sys, splatreg; splatreg.Gaussians; "
        "bad = [m for m in ('torch', 'open3d', 'matplotlib') if m in sys.modules]; "
        "print(','.join(bad)); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, f"optional modules imported at import time: {out.stdout}{out.stderr}"


def test_unknown_attribute_raises():
    import pytest

    with pytest.raises(AttributeError, match="no attribute"):
        splatreg.does_not_exist


def test_documented_module_paths_are_the_moved_modules():
    """Every documented path of a module that lives in a layer package imports the module
    itself (one object: a monkeypatch through either name is seen by both)."""
    import importlib

    for old, new in splatreg._MOVED.items():
        mod = importlib.import_module(f"splatreg.{old}")
        assert mod is importlib.import_module(new), old
        assert getattr(splatreg, old) is mod, old
    from splatreg.api import register
    from splatreg.spatial_index import build_index

    assert register is importlib.import_module("splatreg.pipelines.register").register
    assert build_index.__module__ == "splatreg.search.index"


def test_layers_import_downwards_only():
    """A module imports only from its own layer or below, and no private name crosses a
    package boundary (the README's architecture). Imports inside functions count too, except a
    module ``__getattr__`` serving a documented path from the layer above. The
    quality policy sits above the solve layer: residuals and solvers take a resolved
    ``QualityConfig`` (``splatreg.core.quality_config``) and never import the policy."""
    import ast
    from pathlib import Path

    layer = {"core": 0, "search": 0, "geometry": 0, "render": 0, "synthetic": 0,
             "residuals": 1, "solvers": 1, "quality": 2, "testing": 1, "init": 2,
             "pipelines": 3, "io": 4, "cli": 4, "functional": 4, "compile_cache": 0,
             "program_store": 0}
    root = Path(splatreg.__file__).parent
    bad = []
    for f in root.rglob("*.py"):
        parts = f.relative_to(root).with_suffix("").parts
        if parts[0] in ("__init__", "__main__"):
            continue
        me = parts[0]
        tree = ast.parse(f.read_text())
        shims = {n for fn in tree.body if isinstance(fn, ast.FunctionDef)
                 and fn.name == "__getattr__" for n in ast.walk(fn)}
        for node in ast.walk(tree):
            if node in shims:
                continue
            if not (isinstance(node, ast.ImportFrom) and node.module
                    and node.module.startswith("splatreg.")):
                continue
            other = node.module.split(".")[1]
            if other == me:
                continue
            if layer[other] > layer[me]:
                bad.append(f"{'/'.join(parts)} imports {node.module}")
            bad += [f"{'/'.join(parts)} imports {node.module}.{a.name}" for a in node.names
                    if a.name.startswith("_")]
    assert not bad, bad
