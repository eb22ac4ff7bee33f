"""Residual terms: the :class:`Residual` base, :class:`ICP`, :class:`SDF`, :class:`Prior`, and
the robust kernels :class:`Huber` / :class:`Cauchy` / :class:`Truncated`. This package only
re-exports."""

from splatreg.residuals.base import Cauchy, Huber, Residual, RobustKernel, Rows, Truncated
from splatreg.residuals.icp import ICP
from splatreg.residuals.prior import Prior
from splatreg.residuals.sdf import SDF

__all__ = ["Residual", "ICP", "SDF", "Prior", "RobustKernel", "Huber", "Cauchy", "Truncated",
           "Rows"]
