"""Chunked evaluation and exact brute-force k-nearest search (private kernels).

:func:`map_chunks` runs a row-block function over the leading axis with ``lax.map`` so the
peak intermediate is ``(chunk_size, M)``, never ``(N, M)``. :func:`knn_brute` is the exact
chunked ``cdist`` + ``top_k`` scan the truncated SDF field falls back to when no
:class:`splatreg.search.index.SpatialIndex` is supplied. :func:`host_self_knn` is the exact
host-side k-NN of a point set among itself (shell-level preparation: normals, neighbour lists).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["map_chunks", "knn_brute", "pairwise_sq_dists", "host_tree", "host_self_knn"]


def map_chunks(fn, xs, chunk_size: int):
    """Apply ``fn`` (a function of row blocks ``xs``) over the leading axis in blocks.

    ``xs`` is a tuple of arrays sharing the leading length ``N``. Rows are padded (by repeating
    the last row) to a multiple of ``chunk_size``, processed with ``lax.map`` one block at a
    time, and the padding is cut off again. ``fn`` must return a pytree of arrays whose leading
    axis is the block's row count. ``N == 0`` returns correctly shaped empty outputs.
    """
    n = int(xs[0].shape[0])
    chunk = max(1, int(chunk_size))
    if n == 0:
        probe = jax.eval_shape(fn, tuple(jnp.zeros((1,) + x.shape[1:], x.dtype) for x in xs))
        return jax.tree_util.tree_map(lambda s: jnp.zeros((0,) + s.shape[1:], s.dtype), probe)
    if n <= chunk:
        return fn(tuple(xs))
    n_blocks = -(-n // chunk)
    pad = n_blocks * chunk - n

    def block(x):
        x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0) if pad else x
        return x.reshape((n_blocks, chunk) + x.shape[1:])

    out = lax.map(fn, tuple(block(x) for x in xs))
    return jax.tree_util.tree_map(lambda y: y.reshape((n_blocks * chunk,) + y.shape[2:])[:n], out)


def pairwise_sq_dists(queries, anchors):
    """``(Q, M)`` squared distances by direct differences (not the cancelling expansion)."""
    return jnp.sum((queries[:, None, :] - anchors[None, :, :]) ** 2, axis=-1)


def knn_brute(anchors, queries, k: int, *, anchor_mask=None, chunk_size: int = 2048):
    """Exact k nearest anchors of every query by a chunked brute-force scan.

    Args:
      anchors: ``(M, 3)`` points searched.
      queries: ``(Q, 3)`` query points (same dtype as ``anchors``).
      k: neighbours per query (static); must satisfy ``1 <= k <= M``.
      anchor_mask: optional ``(M,)`` bool; ``False`` anchors are never returned ahead of a
        valid one (they sort last with distance ``inf``).
      chunk_size: queries per block; peak memory is ``(chunk_size, M)``.

    Returns:
      ``(idx, dist)``: ``(Q, k)`` int32 anchor indices and Euclidean distances, sorted
      nearest-first (ties keep the lower index first, as ``lax.top_k`` does).
    """
    m = int(anchors.shape[0])
    if not 1 <= int(k) <= m:
        raise ValueError(f"k: expected 1 <= k <= {m} (the anchor count), got {k}")
    valid = None if anchor_mask is None else jnp.asarray(anchor_mask, bool)

    def block(xs):
        (q,) = xs
        d2 = pairwise_sq_dists(q, anchors)
        if valid is not None:
            d2 = jnp.where(valid[None, :], d2, jnp.inf)
        neg, idx = lax.top_k(-d2, int(k))
        return idx.astype(jnp.int32), jnp.sqrt(-neg)

    return map_chunks(block, (queries,), chunk_size)


def host_tree(points):
    """A host k-d tree over ``points``: ``query(queries, k, squared=False) -> (dist (Q, k),
    idx int32 (Q, k))``, exact, nearest first (``squared``: squared distances).

    ``pykdtree`` (an OpenMP k-d tree) when it is installed, searching float32 points in
    float32 (distances then float32, as the device kernels compute them) and anything else in
    float64; else ``scipy.spatial.cKDTree`` in float64 on
    every core. Among exactly tied neighbours the order may differ between them.
    """
    try:
        from pykdtree.kdtree import KDTree
    except ImportError:  # optional speed-up
        KDTree = None
    arr = np.asarray(points)
    if KDTree is not None:
        p = np.ascontiguousarray(arr, np.float32 if arr.dtype == np.float32 else np.float64)
        tree = KDTree(p, leafsize=32)

        def search(q, k, squared):
            return tree.query(np.ascontiguousarray(q, p.dtype), k=k, sqr_dists=squared)
    else:
        from scipy.spatial import cKDTree

        p = np.asarray(arr, np.float64)
        tree = cKDTree(p)

        def search(q, k, squared):
            d, i = tree.query(np.asarray(q, np.float64), k=k, workers=-1)
            return (d * d if squared else d), i

    def query(queries, k: int, squared: bool = False):
        n = np.shape(queries)[0]
        d, i = search(queries, int(k), squared)
        i = np.reshape(i, (n, -1))
        # pykdtree's uint32 row ids (rows < 2^31) are int32 ones: no copy
        return np.reshape(d, (n, -1)), (i.view(np.int32) if i.dtype == np.uint32
                                        else i.astype(np.int32))

    return query


def host_self_knn(points, k: int):
    """Exact k-NN of every row of ``points`` among the rows, on the host:
    ``(dist (M, k), idx int32 (M, k))``, nearest first (each row lists itself first unless it
    has exact duplicates). ``k`` must be ``<= M``. Through :func:`host_tree` (pykdtree when
    installed, else scipy's cKDTree; float32 points searched in float32 by pykdtree)."""
    p = np.asarray(points)
    return host_tree(p)(p, k)
