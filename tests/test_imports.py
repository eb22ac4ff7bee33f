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
