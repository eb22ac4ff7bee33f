"""splatreg: register 3D Gaussian splats in JAX.

The import surface is flat: every documented name is importable from ``splatreg`` directly or
from its submodule. Names resolve lazily on first access, so ``import splatreg`` stays fast and
never imports an optional dependency (torch, open3d).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys

__version__ = "0.1.0"

# JAX's persistent compilation cache, on by default (splatreg/compile_cache.py; does not import jax)
from splatreg import compile_cache as _compile_cache  # noqa: E402

_compile_cache.enable_default()

# name -> defining module (kept in one table; ``tests/test_imports.py`` checks every entry).
_EXPORTS: dict[str, str] = {
    # registration shell
    "register": "splatreg.pipelines.register",
    "merge": "splatreg.pipelines.register",
    "Tracker": "splatreg.pipelines.register",
    "track": "splatreg.pipelines.register",
    # core
    "Gaussians": "splatreg.core.types",
    "Frame": "splatreg.core.types",
    "RegisterResult": "splatreg.core.types",
    "validate_gaussians": "splatreg.core.types",
    "concat_gaussians": "splatreg.core.types",
    # align (global init)
    "global_align": "splatreg.init.global_sweep",
    "kabsch_umeyama": "splatreg.init.global_sweep",
    # feature-based init (FPFH + batched RANSAC)
    "feature_align": "splatreg.init.features",
    "robust_feature_align": "splatreg.init.features",
    "learned_feature_align": "splatreg.init.features",
    "FeaturesUnavailable": "splatreg.init.features",
    "compute_fpfh": "splatreg.geometry.fpfh",
    # io / sh / transform
    "load_ply": "splatreg.io",
    "save_ply": "splatreg.io",
    "from_gsplat": "splatreg.io",
    "to_gsplat": "splatreg.io",
    "apply_transform": "splatreg.geometry.transform",
    "rotate_sh": "splatreg.geometry.sh",
    "eval_sh": "splatreg.geometry.sh",
    # render ("render" itself is the callable submodule splatreg.render, see _SUBMODULES)
    "render_gaussians": "splatreg.render",
    "count_overlaps": "splatreg.render",
    # geometry (normals, Gaussian-SDF field) / fuse
    "estimate_anchor_normals": "splatreg.geometry.normals",
    "gaussian_sdf": "splatreg.geometry.gaussian_sdf",
    "gaussian_sdf_grad": "splatreg.geometry.gaussian_sdf",
    "voxel_dedupe": "splatreg.pipelines.fuse",
    "knn_dedupe": "splatreg.pipelines.fuse",
    "auto_voxel_size": "splatreg.pipelines.fuse",
    "auto_knn_radius": "splatreg.pipelines.fuse",
    # solve layer: residuals, solvers, quality policy, testing helpers
    "Residual": "splatreg.residuals",
    "ICP": "splatreg.residuals",
    "SDF": "splatreg.residuals",
    "Prior": "splatreg.residuals",
    "Solver": "splatreg.solvers",
    "resolve_quality": "splatreg.quality",
    "QualityConfig": "splatreg.quality",
    "assert_residual_jacobian": "splatreg.testing",
    # many pairs in one compiled solve
    "register_batch": "splatreg.pipelines.batch",
    # spatial index
    "SpatialIndex": "splatreg.search.index",
    "build_index": "splatreg.search.index",
    # multi-splat bundle registration
    "bundle_register": "splatreg.pipelines.bundle",
    "pairwise_consistency": "splatreg.pipelines.bundle",
    "BundleResult": "splatreg.pipelines.bundle",
    # object pose
    "estimate_object_pose": "splatreg.pipelines.object_pose",
    "ObjectPoseEstimator": "splatreg.pipelines.object_pose",
    "ObjectPose": "splatreg.pipelines.object_pose",
    "add_metric": "splatreg.pipelines.object_pose",
    "adds_metric": "splatreg.pipelines.object_pose",
    "add_auc": "splatreg.pipelines.object_pose",
    # photometric refinement, camera localization, before/after pictures
    "refine_photometric": "splatreg.pipelines.photometric_refine",
    "Photometric": "splatreg.residuals.photometric",
    "localize_camera": "splatreg.pipelines.camera_loc",
    "coarse_localize_camera": "splatreg.pipelines.camera_loc",
    "save_before_after": "splatreg.pipelines.preview",
}

_SUBMODULES = {
    "batch", "diffreg", "functional",
    "core", "lie", "types", "api", "cli_register",
    "align", "align_features", "ransac",
    "synthetic", "cli",
    "torch_compat",
    "render",
    "io", "sh", "transform",
    "geometry", "fuse",
    "spatial_index",
    "residuals", "solvers", "quality", "testing",
    "bundle", "pose_graph", "object_pose",
    "camera_loc", "preview",
}

__all__ = sorted(_EXPORTS) + sorted(_SUBMODULES) + ["__version__"]

# documented module paths of modules that live in the layer packages: ``import splatreg.api``
# and ``splatreg.api`` give the module itself (one object under both names)
_MOVED: dict[str, str] = {
    "api": "splatreg.pipelines.register",
    "batch": "splatreg.pipelines.batch",
    "bundle": "splatreg.pipelines.bundle",
    "object_pose": "splatreg.pipelines.object_pose",
    "camera_loc": "splatreg.pipelines.camera_loc",
    "fuse": "splatreg.pipelines.fuse",
    "preview": "splatreg.pipelines.preview",
    "diffreg": "splatreg.pipelines.diffreg",
    "align": "splatreg.init.global_sweep",
    "align_features": "splatreg.init.features",
    "ransac": "splatreg.init.ransac",
    "spatial_index": "splatreg.search.index",
    "sh": "splatreg.geometry.sh",
    "transform": "splatreg.geometry.transform",
    "pose_graph": "splatreg.solvers.pose_graph",
    "torch_compat": "splatreg.core.torch_compat",
    "cli_register": "splatreg.cli.commands",
    "cameras": "splatreg.render.cameras",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves ``splatreg.<old>`` (the :data:`_MOVED` table) to the module at its new path."""

    def find_spec(self, fullname, path=None, target=None):
        head, _, name = fullname.partition(".")
        if head != "splatreg" or name not in _MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec):
        return importlib.import_module(_MOVED[spec.name.partition(".")[2]])

    def exec_module(self, module):
        """The module ran under its own name already."""


if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
    sys.meta_path.append(_MovedModules())


def __getattr__(name: str):
    if name in _EXPORTS:
        value = _torch_compatible(getattr(importlib.import_module(_EXPORTS[name]), name))
    elif name == "lie":
        value = importlib.import_module("splatreg.core.lie")
    elif name == "types":
        value = importlib.import_module("splatreg.core.types")
    elif name in _MOVED:
        value = importlib.import_module(_MOVED[name])
    elif name in _SUBMODULES:
        value = importlib.import_module(f"splatreg.{name}")
    else:
        raise AttributeError(f"module 'splatreg' has no attribute {name!r}")
    globals()[name] = value
    return value


def _torch_compatible(value):
    """Functions of the flat surface accept / return torch tensors (see splatreg.core.torch_compat);
    classes, constants and ``None`` placeholders pass through."""
    if callable(value) and not isinstance(value, type):
        from splatreg.core.torch_compat import torch_compat

        return torch_compat(value)
    return value


def __dir__():
    return __all__
