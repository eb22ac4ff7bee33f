"""Geometry kernels: anchor normals and the Gaussian-SDF field.

:mod:`splatreg.geometry.normals` (k-NN PCA normals, outward-oriented) and
:mod:`splatreg.geometry.gaussian_sdf` (the kernel-weighted signed-distance proxy and its exact
closed-form gradient). This package only re-exports.
"""

from splatreg.geometry.gaussian_sdf import (
    gaussian_sdf,
    gaussian_sdf_grad,
    sdf_field,
    sdf_field_trunc,
)
from splatreg.geometry.normals import estimate_anchor_normals, orient_away_from, pca_normals

__all__ = [
    "estimate_anchor_normals",
    "gaussian_sdf",
    "gaussian_sdf_grad",
    "orient_away_from",
    "pca_normals",
    "sdf_field",
    "sdf_field_trunc",
]
