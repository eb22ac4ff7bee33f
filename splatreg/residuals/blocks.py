"""Row blocks shared by the builtin residuals: the deterministic source sample
(:func:`sample_rows`), its spatial order (:func:`spatial_order`), the closed-form Jacobian
blocks of a moved point (:func:`point_jacobian`) and of a projection on a per-row vector
(:func:`plane_jacobian`), and row-chunked evaluation (:func:`map_rows`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from splatreg.core import lie
from splatreg.core.device import to_device
from splatreg.residuals.target import is_traced
from splatreg.program_store import stored_program

__all__ = ["sample_rows", "spatial_order", "point_jacobian", "plane_jacobian", "map_rows"]


def sample_rows(points, mask, n_points, seed: int = 0):
    """A deterministic random sample of ``n_points`` valid rows (all rows when ``None`` or when
    there are fewer). Padded rows (``mask`` False) are never drawn while valid ones remain.

    Returns ``(points (n, 3), mask (n,))``; jit-able (static ``n_points``).
    """
    N = points.shape[0]
    if mask is None:
        mask = jnp.ones((N,), bool)
    if n_points is None or n_points >= N:
        return points, mask
    scores = jax.random.uniform(jax.random.PRNGKey(seed), (N,))
    scores = jnp.where(mask, scores, 2.0)
    _, idx = jax.lax.top_k(-scores, int(n_points))
    return points[idx], mask[idx]


def spatial_order(points, mask):
    """Permutation putting the valid rows first, along a Hilbert curve over their bounding box
    (the sort on the host when the inputs are concrete: the same permutation, faster on CPU)."""
    from splatreg.search import grid as _grid

    if is_traced(points) or is_traced(mask):
        return _grid.sort_perm(_order_keys(points, mask), 3 * _grid._ORDER_BITS + 1)
    return to_device(_grid.host_sort_perm(_order_keys(points, mask)))


@stored_program(name="splatreg.residuals.blocks._order_keys")
def _order_keys(points, mask):
    from splatreg.search import grid as _grid

    lo = jnp.min(jnp.where(mask[:, None], points, jnp.inf), 0)
    hi = jnp.max(jnp.where(mask[:, None], points, -jnp.inf), 0)
    ok = jnp.all(jnp.isfinite(lo) & jnp.isfinite(hi))
    lo, ext = jnp.where(ok, lo, 0), jnp.where(ok, jnp.max(hi - lo), 1)
    top = (1 << _grid._ORDER_BITS) - 1
    c = jnp.floor((points - lo) * (top / jnp.maximum(ext, jnp.finfo(points.dtype).tiny)))
    c = jnp.clip(jnp.where(jnp.isfinite(c), c, 0), 0, top).astype(jnp.int32)
    return jnp.where(mask, _grid.hilbert_codes(c), 1 << (3 * _grid._ORDER_BITS))


def point_jacobian(sR, p, dof: int):
    """``d(T Exp(delta) p)/d delta = sR [I, -[p]x, p]`` for source points ``p (n, 3)``:
    ``(n, 3, dof)`` (dof 6 drops the scale column)."""
    n = p.shape[0]
    Jv = jnp.broadcast_to(sR, (n, 3, 3))
    Jw = -jnp.einsum("ij,njk->nik", sR, lie.hat(p))
    cols = [Jv, Jw]
    if dof == 7:
        cols.append((p @ sR.T)[:, :, None])
    return jnp.concatenate(cols, -1)


def plane_jacobian(sR, p, nvec, dof: int):
    """``n^T d(T Exp(delta) p)/d delta`` for per-row vectors ``nvec (n, 3)``: ``(n, 1, dof)``.

    With ``a = (sR)^T n``: ``[a, p x a, a . p]``.
    """
    a = nvec @ sR
    cols = [a, jnp.cross(p, a)]
    if dof == 7:
        cols.append(jnp.sum(a * p, -1, keepdims=True))
    return jnp.concatenate(cols, -1)[:, None, :]


def map_rows(fn, arrays, chunk: int):
    """Apply ``fn(*arrays) -> pytree of (n, ...)`` in row blocks of ``chunk`` (``lax.map``).

    One call when ``n <= chunk``; otherwise rows are zero-padded to a multiple of ``chunk``, mapped
    block by block (bounding the working set) and the padding dropped. Lossless.
    """
    n = arrays[0].shape[0]
    if n <= chunk:
        return fn(*arrays)
    nb = -(-n // chunk)
    pad = nb * chunk - n
    blocks = [jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1)).reshape((nb, chunk) + a.shape[1:])
              for a in arrays]
    out = jax.lax.map(lambda xs: fn(*xs), tuple(blocks))
    return jax.tree_util.tree_map(lambda x: x.reshape((nb * chunk,) + x.shape[2:])[:n], out)
