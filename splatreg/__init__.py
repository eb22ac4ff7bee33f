"""splatreg: register 3D Gaussian splats in JAX.

The import surface is flat: every documented name is importable from ``splatreg`` directly or
from its submodule. Names resolve lazily on first access, so ``import splatreg`` stays fast and
never imports an optional dependency (torch, open3d).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# JAX's persistent compilation cache, on by default (splatreg/compile_cache.py; does not import jax)
from splatreg import compile_cache as _compile_cache  # noqa: E402

_compile_cache.enable_default()

# name -> defining module (kept in one table; ``tests/test_imports.py`` checks every entry).
_EXPORTS: dict[str, str] = {
    # registration shell
    "register": "splatreg.api",
    "merge": "splatreg.api",
    "Tracker": "splatreg.api",
    "track": "splatreg.api",
    # core
    "Gaussians": "splatreg.core.types",
    "Frame": "splatreg.core.types",
    "RegisterResult": "splatreg.core.types",
    "validate_gaussians": "splatreg.core.types",
    "concat_gaussians": "splatreg.core.types",
    # align (global init)
    "global_align": "splatreg.align",
    "kabsch_umeyama": "splatreg.align",
    # feature-based init (FPFH + batched RANSAC)
    "feature_align": "splatreg.align_features",
    "robust_feature_align": "splatreg.align_features",
    "learned_feature_align": "splatreg.align_features",
    "FeaturesUnavailable": "splatreg.align_features",
    "compute_fpfh": "splatreg.geometry.fpfh",
    # io / sh / transform
    "load_ply": "splatreg.io",
    "save_ply": "splatreg.io",
    "from_gsplat": "splatreg.io",
    "to_gsplat": "splatreg.io",
    "apply_transform": "splatreg.transform",
    "rotate_sh": "splatreg.sh",
    "eval_sh": "splatreg.sh",
    # render ("render" itself is the callable submodule splatreg.render, see _SUBMODULES)
    "render_gaussians": "splatreg.render",
    "count_overlaps": "splatreg.render",
    # geometry (normals, Gaussian-SDF field) / fuse
    "estimate_anchor_normals": "splatreg.geometry.normals",
    "gaussian_sdf": "splatreg.geometry.gaussian_sdf",
    "gaussian_sdf_grad": "splatreg.geometry.gaussian_sdf",
    "voxel_dedupe": "splatreg.fuse",
    "knn_dedupe": "splatreg.fuse",
    "auto_voxel_size": "splatreg.fuse",
    "auto_knn_radius": "splatreg.fuse",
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
    "register_batch": "splatreg.batch",
    # spatial index
    "SpatialIndex": "splatreg.spatial_index",
    "build_index": "splatreg.spatial_index",
    # multi-splat bundle registration
    "bundle_register": "splatreg.bundle",
    "pairwise_consistency": "splatreg.bundle",
    "BundleResult": "splatreg.bundle",
    # object pose
    "estimate_object_pose": "splatreg.object_pose",
    "ObjectPoseEstimator": "splatreg.object_pose",
    "ObjectPose": "splatreg.object_pose",
    "add_metric": "splatreg.object_pose",
    "adds_metric": "splatreg.object_pose",
    "add_auc": "splatreg.object_pose",
    # photometric refinement, camera localization, before/after pictures
    "refine_photometric": "splatreg.residuals.photometric",
    "Photometric": "splatreg.residuals.photometric",
    "localize_camera": "splatreg.camera_loc",
    "coarse_localize_camera": "splatreg.camera_loc",
    "save_before_after": "splatreg.preview",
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


def __getattr__(name: str):
    if name in _EXPORTS:
        value = _torch_compatible(getattr(importlib.import_module(_EXPORTS[name]), name))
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


def _torch_compatible(value):
    """Functions of the flat surface accept / return torch tensors (see splatreg.torch_compat);
    classes, constants and ``None`` placeholders pass through."""
    if callable(value) and not isinstance(value, type):
        from splatreg.torch_compat import torch_compat

        return torch_compat(value)
    return value


def __dir__():
    return __all__
