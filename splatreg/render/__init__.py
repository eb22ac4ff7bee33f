"""Differentiable Gaussian rasteriser in JAX (EWA projection, SH colour, binned compositing).

:func:`render` / :func:`render_gaussians` return ``dict(rgb, depth, alpha)``; see
:mod:`splatreg.render.projection` for the camera and pixel conventions and
:mod:`splatreg.render.rasterize` for the compositing, its bounds and what happens past them.

``splatreg.render`` names both this package and its main function. Python binds the package
to the attribute ``splatreg.render`` whenever it is imported, so ``splatreg.render`` *is* this
package, made callable: ``splatreg.render(...)`` (and ``from splatreg import render``) forwards
to :func:`splatreg.render.render`. :mod:`splatreg.functional` re-exports the plain function.
"""

import sys
import types

from splatreg.render.api import count_overlaps, overlap_capacity, render, render_gaussians
from splatreg.render.projection import Projected, project_gaussians, splat_colors, world_to_camera
from splatreg.render.rasterize import bin_gaussians, capacity_bucket, rasterize

__all__ = [
    "render", "render_gaussians", "count_overlaps", "overlap_capacity", "capacity_bucket", "Projected",
    "project_gaussians", "splat_colors", "world_to_camera", "rasterize", "bin_gaussians",
]


class _CallableModule(types.ModuleType):
    def __call__(self, *args, **kwargs):
        return render(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
