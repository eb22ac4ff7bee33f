"""splatreg: register 3D Gaussian splats in JAX.

The import surface is flat: every documented name is importable from ``splatreg`` directly or
from its submodule. Names resolve lazily on first access, so ``import splatreg`` stays fast and
never imports an optional dependency (torch, open3d).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> defining module (kept in one table; ``tests/test_imports.py`` checks every entry).
_EXPORTS: dict[str, str] = {
    # core
    "Gaussians": "splatreg.core.types",
    "Frame": "splatreg.core.types",
    "RegisterResult": "splatreg.core.types",
    "validate_gaussians": "splatreg.core.types",
    "concat_gaussians": "splatreg.core.types",
}

_SUBMODULES = {
    "core", "lie", "types",
}

__all__ = sorted(_EXPORTS) + sorted(_SUBMODULES) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name == "lie":
        value = importlib.import_module("splatreg.core.lie")
    elif name == "types":
        value = importlib.import_module("splatreg.core.types")
    elif name in _SUBMODULES:
        value = importlib.import_module(f"splatreg.{name}")
    else:
        raise AttributeError(f"module 'splatreg' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return __all__
