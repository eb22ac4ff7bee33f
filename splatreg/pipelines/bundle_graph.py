"""The edge graph of :func:`splatreg.bundle_register`: the ``"auto"`` chain, edge checks,
connectivity, the spanning-tree chain of relative poses, and the padding of a graph to a shape
bucket for the compiled pose-graph solve."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.torch_compat import torch_compat

__all__ = ["auto_pairs", "spanning_tree", "chain_poses", "joins"]


def auto_pairs(n: int) -> list:
    """The ``"auto"`` graph: chain ``(0,1), ..., (n-2, n-1)`` plus loop closure ``(n-1, 0)``
    (no closure for ``n <= 2``, where it would repeat the only edge)."""
    edges = [(k, k + 1) for k in range(n - 1)]
    return edges + [(n - 1, 0)] if n > 2 else edges


def _check_edges(edges, n: int) -> list:
    out, seen = [], set()
    for k, e in enumerate(edges):
        try:
            i, j = (int(v) for v in e)
            if (i, j) != tuple(e):
                raise TypeError
        except (TypeError, ValueError):
            raise ValueError(f"pairs[{k}]: expected an (i, j) pair of ints, got {e!r}") from None
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"pairs[{k}]: ({i}, {j}) out of range for {n} splats")
        if i == j:
            raise ValueError(f"pairs[{k}]: self-edge ({i}, {j}); an edge joins two splats")
        if (i, j) in seen:
            raise ValueError(f"pairs[{k}]: duplicate edge ({i}, {j})")
        seen.add((i, j))
        out.append((i, j))
    return out


def _check_connected(edges, n: int, ref: int) -> None:
    adj = {k: set() for k in range(n)}
    for i, j in edges:
        adj[i].add(j)
        adj[j].add(i)
    seen, todo = {ref}, [ref]
    while todo:
        for m in adj[todo.pop()] - seen:
            seen.add(m)
            todo.append(m)
    if len(seen) != n:
        missing = sorted(set(range(n)) - seen)
        raise ValueError(f"pairs: the graph does not connect splat(s) {missing} to the "
                         f"reference {ref}; their poses would be undetermined")


def spanning_tree(n: int, edges, ref: int = 0) -> list:
    """The edges the sequential chain uses, as ``[(k, i, j), ...]`` in composition order.

    Edges are visited in list order, repeatedly; an edge with exactly one posed end poses the
    other. For the ``"auto"`` graph this is the chain ``0 -> 1 -> ... -> N-1`` (the
    loop-closure edge is left out).
    """
    posed, used, changed = {ref}, [], True
    while changed:
        changed = False
        for k, (i, j) in enumerate(edges):
            if (i in posed) != (j in posed):
                posed |= {i, j}
                used.append((k, i, j))
                changed = True
    return used


@torch_compat
def chain_poses(n: int, edges, rel, ref: int = 0) -> np.ndarray:
    """Sequential poses: compose measurements outward from ``ref`` along :func:`spanning_tree`
    (``T_j = T_i T_ij`` forwards, ``T_i = T_j T_ij^-1`` backwards). ``rel`` is ``(E, 4, 4)`` in
    edge order. Unreached nodes keep NaN poses. Returns ``(N, 4, 4)`` float64.
    """
    rel = np.asarray(rel, np.float64)
    poses = np.full((n, 4, 4), np.nan)
    poses[ref] = np.eye(4)
    posed = {ref}
    for k, i, j in spanning_tree(n, edges, ref):
        if i in posed:
            poses[j] = poses[i] @ rel[k]
        else:
            poses[i] = poses[j] @ np.linalg.inv(rel[k])
        posed |= {i, j}
    return poses


def _bucket(n: int, lo: int) -> int:
    return max(lo, 1 << (max(n, 1) - 1).bit_length())


def _solve_dtype():
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def _padded_graph(n: int, edges, rel):
    """Graph arrays padded to shape buckets (``N`` -> pow2 >= 8, ``E`` -> pow2 >= 8): padding
    poses are isolated identities, padding edges masked ``(0, 0)`` identities."""
    nb, eb = _bucket(n, 8), _bucket(len(edges), 8)
    ei, ej = np.zeros(eb, np.int32), np.zeros(eb, np.int32)
    ei[: len(edges)] = [e[0] for e in edges]
    ej[: len(edges)] = [e[1] for e in edges]
    R = np.tile(np.eye(4), (eb, 1, 1))
    R[: len(edges)] = rel
    mask = np.arange(eb) < len(edges)
    return nb, ei, ej, R, mask


def joins(edges, e, n) -> bool:
    """Whether ``e``'s two splats are already connected through ``edges`` (or ``e`` is in it)."""
    comp = list(range(n))

    def root(a):
        while comp[a] != a:
            a = comp[a]
        return a

    for i, j in edges:
        comp[root(i)] = root(j)
    return root(e[0]) == root(e[1])
