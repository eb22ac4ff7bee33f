"""Quality policy: turn a user ``quality=`` request into concrete, memory-fitted sizing knobs.

:func:`resolve_quality` works in two stages:

1. **Accuracy knobs** (``n_points``, ``knn``, ``max_iters``, ``refine_iters``) come from the
   requested policy: ``"full"`` (all source anchors), the ``"balanced"`` / ``"low"`` presets, a
   float in ``[0, 1]`` that interpolates between ``"low"``-like sizing (``0``) and full (``1``),
   or ``"auto"``, which reads the free host / device memory and picks the largest sample that fits.
2. **Chunk knobs** (``jac_row_chunk``, ``sdf_chunk_size``) are then *always* fitted to the free
   memory (:func:`_fit_chunks`). Chunking is numerically lossless: it changes the peak footprint
   of a solve, never its result.

A :class:`QualityConfig` passed in is returned unchanged (manual override, no fitting).

This module is shell-level Python: it reads ``/proc/meminfo`` or ``device.memory_stats()`` and is
never called inside compiled code. The solver treats a resolved :class:`QualityConfig` as static
configuration (it is a frozen, hashable dataclass, defined in
:mod:`splatreg.core.quality_config` so that the solve layer never imports this policy).
"""

from __future__ import annotations

import dataclasses
import math
import os

from splatreg.core.quality_config import QualityConfig

__all__ = ["QualityConfig", "resolve_quality"]

_FULL = QualityConfig()  # the full-quality knobs

# named presets: (n_points, jac_row_chunk, sdf_chunk_size, knn, max_iters, refine_iters)
_PRESETS = {
    "balanced": (20000, 16384, 1024, 12, 40, 15),
    "low": (5000, 8192, 512, 10, 25, 8),
}
# float policy: q = 0 gets these, q = 1 is full; n_points scales the source size
_LOW_KNN, _LOW_MAX_ITERS, _LOW_REFINE_ITERS = 10, 25, 8
_MIN_N_POINTS = 1000
_SCALE_BASE_N_POINTS = 100_000  # stands in for the source size when it is not known

# memory model (bytes are itemsize multiples; float32 assumed, the library default)
_ITEMSIZE = 4
_AUTO_FRACTION = 0.5  # share of free memory the accuracy budget may use
_CHUNK_FRACTION = 0.25  # share of free memory one row block / SDF block may use
_FLOATS_PER_SAMPLE = 96  # per source sample per iteration: q, r, J (3x7), idx, dist, weights
_FLOATS_PER_TARGET = 160  # per target anchor: points, normals, index, normal-estimation k-NN
_FLOATS_PER_ROW = 512  # per row in one linearisation block (neighbour candidates dominate)
_FLOATS_PER_SDF_PAIR = 8  # per (query, anchor) pair in one full-field SDF block
_DEFAULT_TARGET_ANCHORS = 200_000
_DEFAULT_SOURCE_ANCHORS = 2_000_000
_MIN_CHUNK = 16

_VALID = "'full', 'balanced', 'low', 'auto', None, a float in [0, 1], or a QualityConfig"


def resolve_quality(quality="full", device=None, *, target_anchors=None, source_anchors=None):
    """Turn a user quality request into a concrete, memory-fitted :class:`QualityConfig`.

    Args:
        quality: ``None`` or ``"full"`` (all source anchors, the default); ``"balanced"`` /
            ``"low"`` (bounded ``n_points``, tighter chunks); a float in ``[0, 1]`` (``1.0`` is
            full, smaller samples ``q`` times the source size, or ``q * 100000`` when the source
            size is unknown, and interpolates ``knn`` / ``max_iters`` towards the ``"low"``
            values); ``"auto"`` (reads free memory and picks the largest ``n_points`` that fits:
            full on a roomy machine, a scaled fraction on a small one); or a
            :class:`QualityConfig`, returned **unchanged** (no fitting: you own the budget).
        device: the JAX device the run executes on (a ``jax.Device`` or a platform string such as
            ``"cpu"`` / ``"gpu"``). ``None`` uses ``jax.devices()[0]`` (the GPU when JAX has one).
            CPU free memory is ``MemAvailable`` from ``/proc/meminfo``; an accelerator's is
            ``bytes_limit - bytes_in_use`` from ``device.memory_stats()`` (host memory when the
            backend does not report it).
        target_anchors: the target splat's Gaussian count, if known (sharpens both fits).
        source_anchors: the source splat's Gaussian count, if known.

    Returns:
        QualityConfig: the resolved sizing; chunk sizes always fitted to free memory.

    Raises:
        ValueError: an unknown preset name, a float outside ``[0, 1]`` (or NaN), a wrong type,
            or a negative anchor count; the message names the valid choices.
    """
    if isinstance(quality, QualityConfig):
        return quality
    target_anchors = _check_count(target_anchors, "target_anchors")
    source_anchors = _check_count(source_anchors, "source_anchors")
    free = None
    if isinstance(quality, str) and quality.strip().lower() == "auto":
        free, where = _free_memory(device)
        cfg = _auto_config(free, where, target_anchors, source_anchors)
    else:
        cfg = _accuracy_config(quality, source_anchors)
    if free is None:
        free, _ = _free_memory(device)
    return _fit_chunks(cfg, free, target_anchors)


def _check_count(n, name: str):
    if n is None:
        return None
    if isinstance(n, bool) or not hasattr(n, "__index__"):
        raise ValueError(f"resolve_quality: {name} must be an int or None, got {n!r}")
    n = int(n.__index__())
    if n < 0:
        raise ValueError(f"resolve_quality: {name} must be >= 0, got {n}")
    return n


def _accuracy_config(quality, source_anchors) -> QualityConfig:
    if quality is None:
        return QualityConfig()
    if isinstance(quality, str):
        key = quality.strip().lower()
        if key == "full":
            return QualityConfig()
        if key in _PRESETS:
            n, jac, sdf, knn, iters, refine = _PRESETS[key]
            return QualityConfig(n, jac, sdf, knn, iters, refine, key)
        raise ValueError(f"quality: unknown preset {quality!r}; valid choices are {_VALID}")
    if isinstance(quality, bool) or not isinstance(quality, (int, float)):
        raise ValueError(
            f"quality: expected {_VALID}; got {type(quality).__name__} {quality!r}"
        )
    q = float(quality)
    if not (0.0 <= q <= 1.0):  # also rejects NaN
        raise ValueError(f"quality: a float must lie in [0, 1], got {quality!r}; valid: {_VALID}")
    return _scaled_config(q, source_anchors, f"{q:.2f}")


def _lerp_int(lo: int, hi: int, q: float) -> int:
    return int(round(lo + q * (hi - lo)))


def _scaled_config(q: float, source_anchors, label: str) -> QualityConfig:
    if q >= 1.0:
        return QualityConfig(label=label)
    base = source_anchors if source_anchors else _SCALE_BASE_N_POINTS
    n = max(_MIN_N_POINTS, int(round(q * base)))
    return QualityConfig(
        n_points=n,
        knn=_lerp_int(_LOW_KNN, _FULL.knn, q),
        max_iters=_lerp_int(_LOW_MAX_ITERS, _FULL.max_iters, q),
        refine_iters=_lerp_int(_LOW_REFINE_ITERS, _FULL.refine_iters, q),
        label=label,
    )


def _auto_config(free: int, where: str, target_anchors, source_anchors) -> QualityConfig:
    m = target_anchors if target_anchors is not None else _DEFAULT_TARGET_ANCHORS
    n_src = source_anchors if source_anchors else _DEFAULT_SOURCE_ANCHORS
    budget = _AUTO_FRACTION * free - _FLOATS_PER_TARGET * _ITEMSIZE * m
    n_fit = max(0, int(budget // (_FLOATS_PER_SAMPLE * _ITEMSIZE)))
    gib = f"{free / 2**30:.1f}GiB-free"
    if n_fit >= n_src:
        return QualityConfig(label=f"auto:{where} {gib} -> full")
    q = max(0.0, min(1.0, n_fit / n_src))
    cfg = _scaled_config(q, n_src, "")
    return dataclasses.replace(cfg, label=f"auto:{where} {gib} -> {q:.2f}")


def _pow2_floor(x: float) -> int:
    return 1 << max(0, int(math.floor(math.log2(max(x, 1.0)))))


def _fit_chunks(cfg: QualityConfig, free: int, target_anchors) -> QualityConfig:
    """Shrink ``jac_row_chunk`` / ``sdf_chunk_size`` (powers of two, never below ``16``, never
    above the policy's value) so one row block and one SDF block fit the chunk budget."""
    budget = _CHUNK_FRACTION * free
    m = target_anchors if target_anchors is not None else _DEFAULT_TARGET_ANCHORS
    sdf_fit = budget / (_FLOATS_PER_SDF_PAIR * _ITEMSIZE * max(m, 1))
    jac_fit = budget / (_FLOATS_PER_ROW * _ITEMSIZE)
    sdf = max(_MIN_CHUNK, min(cfg.sdf_chunk_size, _pow2_floor(sdf_fit)))
    # not capped by the source's size: a solve with fewer rows than a block runs in one call
    # anyway (map_rows), and a size-dependent block would split one size class's program
    jac = max(_MIN_CHUNK, min(cfg.jac_row_chunk, _pow2_floor(jac_fit)))
    return dataclasses.replace(cfg, jac_row_chunk=int(jac), sdf_chunk_size=int(sdf))


# --------------------------------------------------------------------------- memory probes


def _resolve_device(device):
    import jax

    if device is None:
        return jax.devices()[0]
    if isinstance(device, str):
        name = {"cuda": "gpu"}.get(device.lower(), device.lower())
        try:
            return jax.devices(name)[0]
        except RuntimeError as e:
            raise ValueError(f"resolve_quality: no JAX device for platform {device!r}") from e
    return device


def _free_memory(device) -> tuple[int, str]:
    """``(free_bytes, platform)`` of the device the run will use."""
    dev = _resolve_device(device)
    platform = getattr(dev, "platform", "cpu")
    if platform != "cpu":
        stats = None
        try:
            stats = dev.memory_stats()
        except Exception:  # backends without memory stats
            stats = None
        if stats and "bytes_limit" in stats:
            return max(0, int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))), platform
    return _host_free_memory(), platform


def _host_free_memory() -> int:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 4 * 2**30
