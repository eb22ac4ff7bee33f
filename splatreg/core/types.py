"""Frozen pytree data model: :class:`Gaussians`, :class:`Frame`, :class:`RegisterResult`.

Conventions (the documented ones, shared by every module):

* ``quats`` are ``(N, 4)`` **wxyz** (scalar first), unit norm after :func:`splatreg.io.load_ply`.
* ``scales`` are ``(N, 3)`` **linear** unless ``log_scales=True`` (then natural-log scales, as
  stored in a 3DGS PLY).
* ``opacities`` are ``(N,)`` and passed through untouched (raw logits after ``load_ply``).
* ``colors`` is ``None``, ``(N, 3)`` RGB, or ``(N, K, 3)`` SH coefficients (``K = (deg+1)^2``).
* ``extras`` is ``None`` or a dict of per-Gaussian arrays with leading axis ``N`` (extra PLY
  vertex properties and the loader's raw columns); every subset / concat carries them along.

Array fields are pytree leaves; ``log_scales`` is static metadata, so the classes pass through
``jit`` / ``vmap`` / ``grad`` unchanged.  Construction never converts or copies: validation is a
separate, explicit step (:func:`validate_gaussians`) that every public function calls where its
input enters, raising :class:`ValueError` naming the field and the problem.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.device import on_host, to_device

Array = Any

__all__ = [
    "Gaussians",
    "Frame",
    "RegisterResult",
    "validate_gaussians",
    "validate_points",
    "validate_transform",
    "concat_gaussians",
]


@dataclass(frozen=True)
class Gaussians:
    """A 3D Gaussian splat, gsplat-compatible. All arrays share a device.

    Fields: ``means (N,3)``, ``quats (N,4)`` wxyz, ``scales (N,3)`` (linear unless
    ``log_scales``), ``opacities (N,)`` (opaque to splatreg), ``colors`` ``None`` / ``(N,3)`` RGB /
    ``(N,K,3)`` SH, ``extras`` ``None`` or ``{name: (N, ...)}``.
    """

    means: Array
    quats: Array
    scales: Array
    opacities: Array
    colors: Array | None = None
    log_scales: bool = False
    extras: Mapping[str, Array] | None = None

    def __len__(self) -> int:
        return int(np.shape(self.means)[0])

    @property
    def n(self) -> int:
        """Number of Gaussians."""
        return len(self)

    @property
    def sh_degree(self) -> int | None:
        """SH degree of ``colors`` (0 for RGB / DC-only), ``None`` without colours."""
        if self.colors is None:
            return None
        if np.ndim(self.colors) == 2:
            return 0
        k = np.shape(self.colors)[1]
        return int(round(np.sqrt(k))) - 1

    @property
    def linear_scales(self) -> Array:
        """Scales in linear units whatever the storage convention."""
        return jnp.exp(self.scales) if self.log_scales else self.scales

    def replace(self, **changes) -> "Gaussians":
        return dataclasses.replace(self, **changes)

    def subset(self, idx) -> "Gaussians":
        """Rows ``idx`` (an index array or boolean mask) of every per-Gaussian field. Concrete
        fields held on the CPU are gathered by numpy (no compiled program per field shape)."""
        leaves = [a for a in (self.means, self.quats, self.scales, self.opacities, self.colors,
                              *(self.extras or {}).values()) if a is not None]
        host = on_host([*leaves, idx])
        rows = np.asarray(idx) if host and not isinstance(idx, slice) else idx

        def take(a):
            if a is None:
                return None
            if not host:
                return a[idx]
            return np.asarray(a)[rows] if isinstance(a, np.ndarray) else to_device(
                np.asarray(a)[rows])

        extras = None if self.extras is None else {k: take(v) for k, v in self.extras.items()}
        return Gaussians(
            take(self.means), take(self.quats), take(self.scales), take(self.opacities),
            take(self.colors), self.log_scales, extras,
        )


@dataclass(frozen=True)
class Frame:
    """A single observation (camera / object tracking modes).

    ``rgb (H,W,3)``, ``depth (H,W)``, ``K (3,3)`` pinhole intrinsics, ``mask (H,W)``,
    ``point_cloud (P,3)``; every field optional. For splat-to-splat registration the source is
    another :class:`Gaussians`, not a ``Frame``.
    """

    rgb: Array | None = None
    depth: Array | None = None
    K: Array | None = None
    mask: Array | None = None
    point_cloud: Array | None = None


@dataclass(frozen=True)
class RegisterResult:
    """Output of ``register`` / ``Tracker.track``.

    ``T`` is the 4x4 transform taking source points into the target frame (``[[s R, t], [0, 1]]``
    for Sim(3)); ``scale`` the recovered ``s`` (1.0 for SE(3)); ``info`` diagnostics (cost history,
    rmse, overlap, n_iters, timings, residual breakdown, covariance).
    """

    T: Array
    scale: Any = 1.0
    converged: Any = False
    info: dict = field(default_factory=dict)


jax.tree_util.register_dataclass(
    Gaussians,
    data_fields=["means", "quats", "scales", "opacities", "colors", "extras"],
    meta_fields=["log_scales"],
)
jax.tree_util.register_dataclass(
    Frame, data_fields=["rgb", "depth", "K", "mask", "point_cloud"], meta_fields=[]
)
jax.tree_util.register_dataclass(
    RegisterResult, data_fields=["T", "scale", "converged", "info"], meta_fields=[]
)


# --------------------------------------------------------------------------- validation


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_float_array(x, name: str, shape_desc: str, ndim: int | tuple[int, ...]):
    if x is None:
        raise ValueError(f"{name}: missing (got None), expected {shape_desc}")
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        try:
            x = np.asarray(x)
        except Exception as e:  # pragma: no cover - exotic inputs
            raise ValueError(f"{name}: not an array ({type(x).__name__})") from e
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if len(x.shape) not in ndims:
        raise ValueError(f"{name}: expected {shape_desc}, got shape {tuple(x.shape)}")
    _check_array_kind(x, name)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name}: expected a floating dtype, got {x.dtype}")
    if not _is_traced(x):
        xv = np.asarray(x)
        # fast path: a finite sum means no NaN/Inf (an overflowing sum falls through to the
        # exact per-element check)
        if xv.size and not np.isfinite(xv.sum(dtype=np.float64)) and not np.all(np.isfinite(xv)):
            bad = int(np.size(xv) - np.count_nonzero(np.isfinite(xv)))
            raise ValueError(f"{name}: contains {bad} non-finite value(s) (NaN or Inf)")
    return x


def _check_array_kind(x, name: str) -> None:
    """A foreign array (a torch tensor, say) whose dtype NumPy cannot read: a ``TypeError``
    saying where the conversion happens, instead of NumPy's "cannot interpret" message."""
    try:
        np.dtype(x.dtype)
    except TypeError:
        raise TypeError(
            f"{name}: a {type(x).__module__}.{type(x).__name__} (dtype {x.dtype}) reached a "
            "JAX-only function; the documented splatreg functions convert torch tensors "
            "themselves, or convert first with splatreg.core.torch_compat.to_jax"
        ) from None


def validate_points(points, name: str = "points", *, allow_empty: bool = True):
    """Check an ``(N, 3)`` float array of finite points; returns it unchanged."""
    x = _check_float_array(points, name, "(N, 3)", 2)
    if x.shape[-1] != 3:
        raise ValueError(f"{name}: expected (N, 3), got shape {tuple(x.shape)}")
    if not allow_empty and x.shape[0] == 0:
        raise ValueError(f"{name}: empty point set (0 points); at least one is required")
    return x


def validate_transform(T, name: str = "T"):
    """Check a ``(..., 4, 4)`` finite float transform; returns it unchanged."""
    x = _check_float_array(T, name, "(4, 4)", tuple(range(2, 8)))
    if tuple(x.shape[-2:]) != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) transform, got shape {tuple(x.shape)}")
    return x


def validate_gaussians(g, name: str = "gaussians", *, require_nonempty: bool = True) -> Gaussians:
    """The one validation entry every public function calls where a splat enters.

    Raises :class:`ValueError` naming the field and the problem: wrong type or shapes, mismatched
    lengths, non-float dtypes, NaN/Inf, zero-norm quaternions, negative linear scales, and an
    empty splat when ``require_nonempty``. Value checks are skipped for traced arrays (inside
    ``jit``), shape and dtype checks are not. Returns ``g`` unchanged.
    """
    if not isinstance(g, Gaussians):
        raise ValueError(f"{name}: expected a splatreg Gaussians, got {type(g).__name__}")
    means = validate_points(g.means, f"{name}.means")
    n = means.shape[0]
    if require_nonempty and n == 0:
        raise ValueError(f"{name}: empty splat (0 Gaussians); at least one is required")
    quats = _check_float_array(g.quats, f"{name}.quats", "(N, 4) wxyz", 2)
    scales = _check_float_array(g.scales, f"{name}.scales", "(N, 3)", 2)
    opac = _check_float_array(g.opacities, f"{name}.opacities", "(N,) or (N, 1)", (1, 2))
    _check_rows(quats, n, 4, f"{name}.quats")
    _check_rows(scales, n, 3, f"{name}.scales")
    if opac.shape[0] != n or (opac.ndim == 2 and opac.shape[1] != 1):
        raise ValueError(f"{name}.opacities: expected ({n},), got shape {tuple(opac.shape)}")
    if g.colors is not None:
        c = _check_float_array(g.colors, f"{name}.colors", "(N, 3) RGB or (N, K, 3) SH", (2, 3))
        if c.shape[0] != n or c.shape[-1] != 3:
            raise ValueError(
                f"{name}.colors: expected ({n}, 3) or ({n}, K, 3), got shape {tuple(c.shape)}"
            )
        if c.ndim == 3 and int(round(np.sqrt(c.shape[1]))) ** 2 != c.shape[1]:
            raise ValueError(
                f"{name}.colors: SH axis K={c.shape[1]} is not a square (1, 4, 9, 16)"
            )
    if g.extras is not None:
        for k, v in g.extras.items():
            if np.shape(v)[:1] != (n,):
                raise ValueError(
                    f"{name}.extras[{k!r}]: expected leading length {n}, got {np.shape(v)}"
                )
    if not _is_traced(quats) and n:
        qv = np.asarray(quats)
        qn = np.einsum("ij,ij->i", qv, qv, dtype=np.float64)
        if np.any(qn <= 1e-24):
            raise ValueError(
                f"{name}.quats: {int(np.sum(qn <= 1e-24))} zero-norm quaternion(s) "
                f"(first at row {int(np.argmax(qn <= 1e-24))})"
            )
    if not g.log_scales and not _is_traced(scales) and n:
        neg = np.asarray(scales) < 0
        if np.any(neg):
            raise ValueError(
                f"{name}.scales: {int(neg.any(-1).sum())} row(s) with negative linear scales "
                f"(log_scales=False); pass log_scales=True if these are log-scales"
            )
    return g


def _check_rows(x, n: int, width: int, name: str) -> None:
    if x.shape[0] != n or x.shape[1] != width:
        raise ValueError(f"{name}: expected ({n}, {width}), got shape {tuple(x.shape)}")


def concat_gaussians(gs) -> Gaussians:
    """Concatenate splats row-wise (same ``log_scales``; colours and extras kept when all agree).

    Colours of different SH degree are padded with zero higher bands to the largest degree;
    RGB mixed with SH raises ``ValueError``. An extras key is kept only if every splat has it.
    """
    gs = list(gs)
    if not gs:
        raise ValueError("concat_gaussians: empty list")
    ls = {g.log_scales for g in gs}
    if len(ls) != 1:
        gs = [_to_log_scales(g) for g in gs]
    cat = _concat_rows
    colors = _concat_colors([g.colors for g in gs])
    extras = None
    if all(g.extras is not None for g in gs):
        keys = set.intersection(*(set(g.extras) for g in gs))
        extras = {k: cat([g.extras[k] for g in gs]) for k in sorted(keys)} or None
    return Gaussians(
        cat([g.means for g in gs]), cat([g.quats for g in gs]), cat([g.scales for g in gs]),
        cat([jnp.reshape(jnp.asarray(g.opacities), (-1,)) for g in gs]), colors,
        gs[0].log_scales, extras,
    )


def _concat_rows(xs):
    """Row-wise concatenation as a JAX array; by numpy when every part is concrete on the
    CPU (no compiled program per combination of shapes)."""
    if on_host(xs):
        return to_device(np.concatenate([np.asarray(x) for x in xs], axis=0))
    return jnp.concatenate([jnp.asarray(x) for x in xs], axis=0)


def _to_log_scales(g: Gaussians) -> Gaussians:
    if g.log_scales:
        return g
    return g.replace(scales=jnp.log(jnp.maximum(jnp.asarray(g.scales), 1e-30)), log_scales=True)


def _concat_colors(cols):
    if any(c is None for c in cols):
        return None
    nd = {np.ndim(c) for c in cols}
    if nd == {2}:
        return _concat_rows(cols)
    if 2 in nd:
        raise ValueError("concat_gaussians: cannot mix RGB (N,3) and SH (N,K,3) colours")
    k = max(np.shape(c)[1] for c in cols)
    widths = lambda c: ((0, 0), (0, k - np.shape(c)[1]), (0, 0))  # noqa: E731
    if on_host(cols):
        padded = [np.pad(np.asarray(c), widths(c)) for c in cols]
    else:
        padded = [jnp.pad(jnp.asarray(c), widths(c)) for c in cols]
    return _concat_rows(padded)
