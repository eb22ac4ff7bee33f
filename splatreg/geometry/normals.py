"""Anchor normals: k-NN PCA plus a consistent outward orientation.

:func:`estimate_anchor_normals` is what :func:`splatreg.geometry.gaussian_sdf.gaussian_sdf` calls
when no normals are given. It runs once per target (outside any solver loop):

1. **Neighbours.** The ``knn`` nearest anchors of every anchor (the anchor itself included):
   through a prebuilt :class:`splatreg.search.index.SpatialIndex` when ``index`` is given,
   otherwise an exact host k-d tree query (:func:`splatreg.search.host.host_self_knn`).
2. **PCA** (:func:`pca_normals`, a jit-able kernel): the unit eigenvector of the smallest
   eigenvalue of each neighbourhood's covariance. Its sign is arbitrary.
3. **Orientation** (``orient=``):

   * ``"propagate"`` (default) — Hoppe-style consistency: a minimum spanning tree over the
     symmetric k-NN graph with edge cost ``1 - |n_i . n_j|`` (so signs travel across nearly
     parallel neighbours first), signs propagated from a root along the tree, then one sign per
     connected component chosen so that ``sum_i n_i . (p_i - c) >= 0`` with ``c`` the centroid
     of all points. For a closed surface that sum approximates the flux integral
     ``∮ (p - c) . n dA = 3 * volume > 0`` (divergence theorem), which holds for any ``c`` and any
     closed shape, star-shaped or not (spheres, boxes, tori): the normals come out outward.
   * ``"centroid"`` — each normal independently points away from the centroid
     (:func:`orient_away_from`). Exact for star-shaped closed shapes, wrong on the
     centroid-facing side of non-star-shaped ones (the inner wall of a torus).

Limits: orientation is only as good as the sampling. Thin sheets whose two sides fall in one
k-NN neighbourhood can let the propagation jump sides; an open scan has no inside, so the
per-component sign is then the centroid heuristic (normals facing away from the centroid on
balance), which a caller with a viewpoint should override. Fewer than 3 points give an
arbitrary (but unit) PCA normal.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.device import to_device
from splatreg.core.types import Gaussians, validate_points
from splatreg.core.validation import check_option
from splatreg.core.validation import as_positive_int
from splatreg.program_store import stored_program

__all__ = ["estimate_anchor_normals", "pca_normals", "orient_away_from"]

_ORIENT = ("propagate", "centroid")
_MST_EPS = 1e-6  # keeps every MST edge cost strictly positive (csgraph drops zero entries)


@jax.jit
def pca_normals(points, neighbour_idx):
    """Unit PCA normals from neighbour lists (jit-able kernel).

    Args:
      points: ``(M, 3)`` positions.
      neighbour_idx: ``(M, k)`` integer indices into ``points`` (each row the neighbourhood of
        that point, usually including itself).

    Returns:
      ``(M, 3)`` unit eigenvectors of the smallest eigenvalue of each neighbourhood's covariance,
      in ``points``' dtype, with arbitrary sign.

    The 3x3 eigenproblem is solved in closed form (:func:`_smallest_eigvec`: the trigonometric
    eigenvalue formula, then the null vector of ``C - lambda_min I`` as the longest cross
    product of its rows), several times faster than a batched ``eigh`` on CPU.
    """
    from splatreg.search.host import map_chunks

    # row blocks: the gathered (rows, k) planes and 3 x 3 temporaries of one block at a time
    return map_chunks(lambda xs: _block_normals(points, xs[0]), (neighbour_idx,), _PCA_ROWS)


_PCA_ROWS = 1 << 16  # rows per block of pca_normals (about 20 MB of float32 temporaries)


def _block_normals(points, neighbour_idx):
    """:func:`pca_normals` of the rows whose neighbour lists are ``neighbour_idx (B, k)``."""
    k = neighbour_idx.shape[1]
    xs = []
    for ax in range(3):  # one gather per coordinate: (B, k) planes fuse into the sums below
        v = points[:, ax][neighbour_idx]
        xs.append(v - jnp.mean(v, axis=1, keepdims=True))
    c = {(i, j): jnp.sum(xs[i] * xs[j], axis=1) / k for i in range(3) for j in range(i, 3)}
    cov = jnp.stack([jnp.stack([c[min(i, j), max(i, j)] for j in range(3)], -1)
                     for i in range(3)], 1)
    return _smallest_eigvec(cov)


def _smallest_eigvec(C):
    """Unit eigenvector of the smallest eigenvalue of symmetric PSD ``(M, 3, 3)`` matrices.

    ``lambda_min = q + 2 p cos(phi + 2 pi / 3)`` (``q = tr C / 3``, ``p^2 = |C - q I|^2 / 6``,
    ``cos 3 phi = det((C - q I) / p) / 2``), then the cross product of two rows of
    ``C - lambda_min I`` with the largest norm (exact when the smallest eigenvalue is simple; an
    arbitrary vector of the eigenspace otherwise). An isotropic ``C`` gives ``+z``.
    """
    eye = jnp.eye(3, dtype=C.dtype)
    q = jnp.trace(C, axis1=1, axis2=2) / 3
    B = C - q[:, None, None] * eye
    p = jnp.sqrt(jnp.sum(B * B, (1, 2)) / 6)
    r = jnp.clip(jnp.linalg.det(B / jnp.where(p > 0, p, 1)[:, None, None]) / 2, -1, 1)
    lam = q + 2 * p * jnp.cos(jnp.arccos(r) / 3 + 2 * jnp.pi / 3)
    M = C - lam[:, None, None] * eye
    c = jnp.stack([jnp.cross(M[:, 0], M[:, 1]), jnp.cross(M[:, 0], M[:, 2]),
                   jnp.cross(M[:, 1], M[:, 2])], 1)
    norms = jnp.linalg.norm(c, axis=-1)
    best = jnp.argmax(norms, 1)
    v = jnp.take_along_axis(c, best[:, None, None], 1)[:, 0]
    vn = jnp.take_along_axis(norms, best[:, None], 1)
    ok = vn > 0
    return jnp.where(ok, v / jnp.where(ok, vn, 1), eye[2])


@jax.jit
def orient_away_from(points, normals, center):
    """Flip each normal so that ``n . (p - center) >= 0`` (jit-able kernel)."""
    s = jnp.sum(normals * (points - center), axis=-1)
    return jnp.where((s < 0)[:, None], -normals, normals)


@stored_program(name="splatreg.geometry.normals._pca_away_from_centroid")
def _pca_away_from_centroid(points, neighbour_idx):
    """:func:`pca_normals` then :func:`orient_away_from` the centroid, in one program."""
    return orient_away_from(points, pca_normals(points, neighbour_idx), jnp.mean(points, axis=0))


def estimate_anchor_normals(points, knn: int = 16, *, index=None, orient: str = "propagate",
                            return_neighbours: bool = False, neighbours=None):
    """Outward unit normals for a set of anchors by k-NN PCA (see the module docstring).

    Args:
      points: ``(M, 3)`` anchor positions, or a :class:`~splatreg.core.types.Gaussians` (its
        means are used).
      knn: neighbourhood size including the point itself (clamped to ``M``); must be >= 3.
      index: optional prebuilt :class:`splatreg.search.index.SpatialIndex` over exactly these
        points, serving the neighbour search (same neighbours as the default exact KD-tree).
      orient: ``"propagate"`` (default, consistent over each connected k-NN component, outward on
        closed shapes) or ``"centroid"`` (each normal away from the centroid).

      return_neighbours: also return the neighbour lists the PCA used.
      neighbours: optional precomputed ``(M, >= knn)`` int k-NN lists of these points (nearest
        first, each point itself first); the first ``knn`` columns replace the search.

    Returns:
      ``(M, 3)`` unit normals (a JAX array) in ``points``' floating dtype; with
      ``return_neighbours``, ``(normals, idx)`` with ``idx`` the ``(M, min(knn, M))`` int64 numpy
      k-NN lists (nearest first).

    Raises:
      ValueError: malformed or empty ``points``, ``knn < 3``, or an unknown ``orient``.
    """
    pts = points.means if isinstance(points, Gaussians) else points
    pts = validate_points(pts, "points", allow_empty=False)
    check_option(return_neighbours, "return_neighbours", (True, False))
    knn = as_positive_int(knn, "knn")
    if knn < 3:
        raise ValueError(f"knn: a PCA normal needs at least 3 neighbours, got knn={knn}")
    if orient not in _ORIENT:
        raise ValueError(f"orient: expected one of {_ORIENT}, got {orient!r}")
    pts_j = to_device(pts)
    m = int(pts_j.shape[0])
    k = min(knn, m)
    if neighbours is None:
        idx = _neighbours(pts_j, k, index)
        dev = to_device(idx)
    else:  # stays on the device unless the host needs it (propagation, return_neighbours)
        idx, dev = None, _given(neighbours, m, k)
    if orient == "centroid":
        normals = _pca_away_from_centroid(pts_j, dev)
    else:
        normals = pca_normals(pts_j, dev)
        idx = np.asarray(dev, np.int64) if idx is None else idx
        signs = _propagated_signs(np.asarray(pts_j, np.float64), np.asarray(normals, np.float64),
                                  idx)
        normals = to_device(np.asarray(normals) * signs.astype(normals.dtype)[:, None])
    if not return_neighbours:
        return normals
    return normals, (np.asarray(dev, np.int64) if idx is None else idx)


def _given(neighbours, m: int, k: int):
    """The first ``k`` columns of precomputed lists, as a device int32 array (shape checked)."""
    shape = tuple(getattr(neighbours, "shape", np.shape(neighbours)))
    if len(shape) != 2 or shape[0] != m or shape[1] < k:
        raise ValueError(f"neighbours: expected ({m}, >= {k}) k-NN lists, got {shape}")
    lists = to_device(neighbours)
    lists = lists if shape[1] == k else lists[:, :k]
    return lists if lists.dtype == jnp.int32 else lists.astype(jnp.int32)


def _neighbours(pts, k: int, index) -> np.ndarray:
    """``(M, k)`` int64 k-nearest-neighbour indices of every point among the points."""
    if index is not None:
        idx, _ = index.knn(pts, k)
        return np.asarray(idx, np.int64)
    from splatreg.search.host import host_self_knn

    return host_self_knn(pts, k)[1].astype(np.int64)


def _propagated_signs(p: np.ndarray, n: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Per-point signs (+-1) making the normals consistent per component and outward on balance."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components
    from scipy.sparse.csgraph import minimum_spanning_tree

    m = len(p)
    rows = np.repeat(np.arange(m), idx.shape[1])
    cols = idx.reshape(-1)
    keep = rows != cols
    rows, cols = rows[keep], cols[keep]
    cost = 1.0 - np.abs(np.einsum("ij,ij->i", n[rows], n[cols])) + _MST_EPS
    graph = coo_matrix((cost, (rows, cols)), shape=(m, m)).tocsr()
    graph = graph.maximum(graph.T)
    tree = minimum_spanning_tree(graph)
    tree = (tree + tree.T).tocsr()
    n_comp, labels = connected_components(tree, directed=False)
    sign_list = [1.0] * m
    _, roots = np.unique(labels, return_index=True)
    sizes = np.bincount(labels, minlength=n_comp)
    for root in roots[sizes[labels[roots]] > 1]:
        order, pred = breadth_first_order(tree, int(root), directed=False, return_predecessors=True)
        _propagate_along(order, pred, n, sign_list)
    signs = np.asarray(sign_list)
    flux = np.einsum("ij,ij->i", n, p - p.mean(axis=0)) * signs
    comp_flux = np.bincount(labels, weights=flux, minlength=n_comp)
    return np.where(comp_flux[labels] < 0, -signs, signs)


def _propagate_along(order: np.ndarray, pred: np.ndarray, n: np.ndarray, signs: list):
    """Walk a BFS order: each child takes its parent's sign times the sign of their normal dot."""
    children = order[1:]
    parents = pred[children]
    rel = np.where(np.einsum("ij,ij->i", n[children], n[parents]) < 0, -1.0, 1.0).tolist()
    for child, parent, r in zip(children.tolist(), parents.tolist(), rel):
        signs[child] = signs[parent] * r  # parents precede children in BFS order
