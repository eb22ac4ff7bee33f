"""Kernels: exact nearest-neighbour search. :mod:`~splatreg.search.index` (the
:class:`SpatialIndex` pytree: voxel-hash grid plus leaf boxes, k-NN / nearest / radius queries),
:mod:`~splatreg.search.grid` (cell keys, Hilbert order, sorting), :mod:`~splatreg.search.exact`
(the exact k-NN tiers), :mod:`~splatreg.search.warm` (the warm-started search over k-NN lists
inside the solve), :mod:`~splatreg.search.tiles` (the kd-tile search of batched solves) and
:mod:`~splatreg.search.host` (host k-d tree queries for once-per-target lists)."""
