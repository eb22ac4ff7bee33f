"""SO(3), SE(3) and Sim(3) on 4x4 / 3x3 matrices: exp, log, compose, inverse, act, adjoint.

Tangent conventions (used by every solver and residual in splatreg):

* so(3): ``omega`` (3,), the rotation vector (axis * angle, radians).
* se(3): ``xi = [v, omega]`` (6,) -- **translation part first, then rotation**.
* sim(3): ``xi = [v, omega, sigma]`` (7,) with scale ``s = exp(sigma)``.
* Updates are **right perturbations**: ``retract(T, delta) = T @ Exp(delta)``.

All functions take leading batch axes (``(..., 3)``, ``(..., 4, 4)``), follow the input dtype
(float32 or float64) and are jit / vmap / grad safe: near-zero angles use Taylor branches behind
a double ``where`` so neither values nor gradients produce NaN, and the logarithm goes through a
quaternion (``atan2``) so it stays accurate up to and at ``theta = pi``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "host_scale", "host_project_to_so3",
    "hat", "vee", "so3_exp", "so3_log", "so3_left_jacobian",
    "quat_to_rotmat", "rotmat_to_quat", "quat_multiply", "quat_normalize",
    "se3_exp", "se3_log", "sim3_exp", "sim3_log",
    "make_transform", "compose", "inverse", "act", "se3_adjoint", "sim3_adjoint",
    "retract", "exp", "log", "adjoint", "scale_of", "rotation_of", "project_to_so3",
]


def _eps(dtype) -> float:
    return 1e-6 if jnp.finfo(dtype).bits <= 32 else 1e-10


def hat(w):
    """``(..., 3) -> (..., 3, 3)`` skew-symmetric matrix with ``hat(w) @ x == cross(w, x)``."""
    w = jnp.asarray(w)
    z = jnp.zeros_like(w[..., 0])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return jnp.stack(
        [jnp.stack([z, -zz, y], -1), jnp.stack([zz, z, -x], -1), jnp.stack([-y, x, z], -1)], -2
    )


def vee(W):
    """Inverse of :func:`hat` (antisymmetric part)."""
    return 0.5 * jnp.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], -1
    )


def _theta_coeffs(theta2):
    """Safe ``A = sin t / t``, ``B = (1 - cos t) / t^2``, ``C = (t - sin t) / t^3`` from ``t^2``."""
    small = theta2 < _eps(theta2.dtype)
    t2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    t = jnp.sqrt(t2)
    a = jnp.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, (1.0 - jnp.cos(t)) / t2)
    c = jnp.where(small, 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0, (t - jnp.sin(t)) / (t2 * t))
    return a, b, c


def so3_exp(omega):
    """Rodrigues: ``(..., 3)`` rotation vector -> ``(..., 3, 3)`` rotation matrix."""
    omega = jnp.asarray(omega)
    W = hat(omega)
    a, b, _ = _theta_coeffs(jnp.sum(omega * omega, -1))
    eye = jnp.eye(3, dtype=omega.dtype)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_left_jacobian(omega):
    """Left Jacobian ``V(omega) = I + B W + C W^2`` of SO(3) (maps v to the SE(3) translation)."""
    omega = jnp.asarray(omega)
    W = hat(omega)
    _, b, c = _theta_coeffs(jnp.sum(omega * omega, -1))
    eye = jnp.eye(3, dtype=omega.dtype)
    return eye + b[..., None, None] * W + c[..., None, None] * (W @ W)


def quat_normalize(q):
    q = jnp.asarray(q)
    n = jnp.sqrt(jnp.sum(q * q, -1, keepdims=True))
    return q / jnp.maximum(n, jnp.finfo(q.dtype).tiny)


def quat_to_rotmat(q):
    """wxyz quaternion ``(..., 4)`` (normalised here) -> ``(..., 3, 3)``."""
    q = quat_normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(row, -1) for row in r], -2)


def rotmat_to_quat(R):
    """``(..., 3, 3)`` rotation -> unit wxyz quaternion with ``w >= 0`` (Shepperd, branch-free)."""
    R = jnp.asarray(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # four candidate (unnormalised) quaternions, each well conditioned in its own region
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            jnp.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            jnp.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            jnp.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )
    diag = jnp.stack([tr, m00, m11, m22], -1)
    k = jnp.argmax(diag, -1)
    q = jnp.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_multiply(q1, q2):
    """Hamilton product of wxyz quaternions (``q1 * q2`` rotates by q2 then q1)."""
    w1, x1, y1, z1 = jnp.moveaxis(jnp.asarray(q1), -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(jnp.asarray(q2), -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def so3_log(R):
    """``(..., 3, 3)`` rotation -> rotation vector, accurate and NaN-free at 0 and at pi."""
    q = rotmat_to_quat(R)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, -1)
    small = n2 < _eps(n2.dtype)
    n = jnp.sqrt(jnp.where(small, jnp.ones_like(n2), n2))
    ws = jnp.where(small, w, jnp.ones_like(w))  # w ~ 1 where small; 1 keeps the untaken branch finite
    # theta / n with theta = 2 atan2(n, w); Taylor of 2 atan(n/w)/n near n = 0 (w ~ 1 there)
    factor = jnp.where(small, 2.0 / ws - 2.0 * n2 / (3.0 * ws**3), 2.0 * jnp.arctan2(n, w) / n)
    return factor[..., None] * v


def project_to_so3(M):
    """Nearest rotation (SVD, det +1) to a ``(..., 3, 3)`` matrix."""
    U, _, Vt = jnp.linalg.svd(M)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    D = jnp.ones(M.shape[:-1], M.dtype).at[..., -1].set(d)
    return (U * D[..., None, :]) @ Vt


# --------------------------------------------------------------------------- 4x4 transforms


def make_transform(R, t, scale=None):
    """Assemble ``[[s R, t], [0, 1]]`` from ``R (...,3,3)``, ``t (...,3)`` and optional ``s``."""
    R = jnp.asarray(R)
    t = jnp.asarray(t, R.dtype)
    sR = R if scale is None else jnp.asarray(scale, R.dtype)[..., None, None] * R
    top = jnp.concatenate([sR, t[..., :, None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], R.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def scale_of(T):
    """Similarity scale ``s`` of ``[[s R, t], [0, 1]]`` (cube root of ``det(sR)``)."""
    d = jnp.linalg.det(T[..., :3, :3])
    return jnp.cbrt(d)


def rotation_of(T):
    """Rotation part ``R`` of an SE(3) or Sim(3) matrix."""
    return T[..., :3, :3] / scale_of(T)[..., None, None]


def se3_exp(xi):
    """``(..., 6)`` tangent ``[v, omega]`` -> ``(..., 4, 4)`` SE(3) matrix."""
    xi = jnp.asarray(xi)
    v, w = xi[..., :3], xi[..., 3:6]
    R = so3_exp(w)
    t = jnp.einsum("...ij,...j->...i", so3_left_jacobian(w), v)
    return make_transform(R, t)


def se3_log(T):
    """``(..., 4, 4)`` SE(3) -> ``(..., 6)`` tangent ``[v, omega]``."""
    T = jnp.asarray(T)
    w = so3_log(T[..., :3, :3])
    W = hat(w)
    theta2 = jnp.sum(w * w, -1)
    a, b, _ = _theta_coeffs(theta2)
    small = theta2 < _eps(theta2.dtype)
    t2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    bs = jnp.where(small, jnp.ones_like(b), b)
    d = jnp.where(small, 1.0 / 12.0 + theta2 / 720.0, (1.0 - a / (2.0 * bs)) / t2)
    eye = jnp.eye(3, dtype=T.dtype)
    Vinv = eye - 0.5 * W + d[..., None, None] * (W @ W)
    v = jnp.einsum("...ij,...j->...i", Vinv, T[..., :3, 3])
    return jnp.concatenate([v, w], -1)


def _sim3_generator_blocks(w, sigma):
    """``exp([[sigma I + W, I], [0, 0]])`` -> ``(s R, V)`` with ``t = V v`` (6x6 expm)."""
    A = sigma[..., None, None] * jnp.eye(3, dtype=w.dtype) + hat(w)
    top = jnp.concatenate([A, jnp.broadcast_to(jnp.eye(3, dtype=w.dtype), A.shape)], -1)
    M = jnp.concatenate([top, jnp.zeros_like(top)], -2)
    E = _expm(M)
    return E[..., :3, :3], E[..., :3, 3:]


def _expm(M):
    flat = M.reshape((-1,) + M.shape[-2:])
    out = jax.vmap(jax.scipy.linalg.expm)(flat)
    return out.reshape(M.shape)


def sim3_exp(xi):
    """``(..., 7)`` tangent ``[v, omega, sigma]`` -> ``(..., 4, 4)`` Sim(3) matrix, ``s = e^sigma``."""
    xi = jnp.asarray(xi)
    v, w, sigma = xi[..., :3], xi[..., 3:6], xi[..., 6]
    _, V = _sim3_generator_blocks(w, sigma)
    R = so3_exp(w)
    t = jnp.einsum("...ij,...j->...i", V, v)
    return make_transform(R, t, jnp.exp(sigma))


def sim3_log(T):
    """``(..., 4, 4)`` Sim(3) -> ``(..., 7)`` tangent ``[v, omega, sigma]``."""
    T = jnp.asarray(T)
    s = scale_of(T)
    sigma = jnp.log(s)
    w = so3_log(T[..., :3, :3] / s[..., None, None])
    _, V = _sim3_generator_blocks(w, sigma)
    v = jnp.linalg.solve(V, T[..., :3, 3:4])[..., 0]
    return jnp.concatenate([v, w, sigma[..., None]], -1)


def compose(A, B):
    """``A @ B`` (apply B first)."""
    return jnp.asarray(A) @ jnp.asarray(B)


def inverse(T):
    """Inverse of an SE(3) or Sim(3) matrix in closed form."""
    T = jnp.asarray(T)
    s = scale_of(T)
    R = T[..., :3, :3] / s[..., None, None]
    Rt = jnp.swapaxes(R, -1, -2)
    inv_sRt = Rt / s[..., None, None]
    t = -jnp.einsum("...ij,...j->...i", inv_sRt, T[..., :3, 3])
    return make_transform(inv_sRt, t)


def act(T, p):
    """Apply ``T`` to points: ``s R p + t``. Batch axes broadcast (``T (4,4)`` with ``p (N,3)``;
    ``T (B,1,4,4)`` with ``p (B,N,3)``)."""
    T = jnp.asarray(T)
    return jnp.einsum("...ij,...j->...i", T[..., :3, :3], jnp.asarray(p)) + T[..., :3, 3]


def se3_adjoint(T):
    """6x6 adjoint for tangent ``[v, omega]``: ``T Exp(xi) T^-1 = Exp(Ad_T xi)``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    top = jnp.concatenate([R, hat(t) @ R], -1)
    bot = jnp.concatenate([jnp.zeros_like(R), R], -1)
    return jnp.concatenate([top, bot], -2)


def sim3_adjoint(T):
    """7x7 adjoint for tangent ``[v, omega, sigma]``."""
    s = scale_of(T)
    R = T[..., :3, :3] / s[..., None, None]
    t = T[..., :3, 3]
    z3 = jnp.zeros_like(R)
    z31 = jnp.zeros(R.shape[:-1] + (1,), R.dtype)
    row1 = jnp.concatenate([s[..., None, None] * R, hat(t) @ R, -t[..., :, None]], -1)
    row2 = jnp.concatenate([z3, R, z31], -1)
    row3 = jnp.concatenate([jnp.zeros(R.shape[:-2] + (1, 6), R.dtype), jnp.ones(R.shape[:-2] + (1, 1), R.dtype)], -1)
    return jnp.concatenate([row1, row2, row3], -2)


def exp(xi):
    """Dispatch on the tangent width: 3 -> SO(3), 6 -> SE(3), 7 -> Sim(3)."""
    n = jnp.shape(xi)[-1]
    return {3: so3_exp, 6: se3_exp, 7: sim3_exp}[n](xi)


def log(T, transform: str = "se3"):
    """``"so3"`` / ``"se3"`` / ``"sim3"`` logarithm."""
    return {"so3": so3_log, "se3": se3_log, "sim3": sim3_log}[transform](T)


def adjoint(T, transform: str = "se3"):
    return {"se3": se3_adjoint, "sim3": sim3_adjoint}[transform](T)


def retract(T, delta):
    """Right-perturbation update ``T @ Exp(delta)`` (6-vector SE(3) or 7-vector Sim(3))."""
    return jnp.asarray(T) @ exp(delta)


# --------------------------------------------------------------------------- host (NumPy float64)


def host_scale(T) -> float:
    """:func:`scale_of` of one host ``(4, 4)`` (or ``(3, 3)``) matrix in float64 NumPy (no
    device round trip, no float32 narrowing)."""
    M = np.asarray(T, np.float64)[:3, :3]
    return float(np.cbrt(np.linalg.det(M)))


def host_project_to_so3(M) -> np.ndarray:
    """:func:`project_to_so3` of one host ``(3, 3)`` matrix in float64 NumPy."""
    U, _, Vt = np.linalg.svd(np.asarray(M, np.float64))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
