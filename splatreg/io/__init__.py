"""Boundary: the INRIA / gsplat 3DGS PLY format (:mod:`splatreg.io.ply`, its property layout in
:mod:`splatreg.io.ply_format`)."""

from splatreg.io.ply import LAYOUT_PREFIX, RAW_PREFIX, from_gsplat, load_ply, save_ply, to_gsplat

__all__ = ["load_ply", "save_ply", "from_gsplat", "to_gsplat", "RAW_PREFIX", "LAYOUT_PREFIX"]
