"""Kernel-level data model and Lie groups."""
from splatreg.core import lie, types
from splatreg.core.types import Frame, Gaussians, RegisterResult, validate_gaussians

__all__ = ["Frame", "Gaussians", "RegisterResult", "validate_gaussians", "lie", "types"]
