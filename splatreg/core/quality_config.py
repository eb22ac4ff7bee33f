"""The resolved sizing knobs of one run: :class:`QualityConfig`.

A plain frozen record, read by the residuals and the solvers as static configuration. Turning a
user's ``quality=`` request (``"full"``, ``"auto"``, a float) into one is the quality policy's
job (:func:`splatreg.quality.resolve_quality`), done by the pipelines before a solve.
"""

from __future__ import annotations

from dataclasses import dataclass

from splatreg.core.validation import check_int

__all__ = ["QualityConfig"]

# full-quality defaults (the documented QualityConfig defaults)
_FULL_N_POINTS = None
_FULL_JAC_ROW_CHUNK = 32768
_FULL_SDF_CHUNK = 2048
_FULL_KNN = 16
_FULL_MAX_ITERS = 50
_FULL_REFINE_ITERS = 30


@dataclass(frozen=True)
class QualityConfig:
    """Resolved per-run sizing knobs (the output of :func:`resolve_quality`).

    Attributes:
        n_points: source-anchor sample size for the SDF / ICP residuals, or ``None`` for *all*
            anchors (full quality). A residual's own ``n_points`` overrides it.
        jac_row_chunk: row block of the per-iteration linearisation of the builtin residuals
            (source samples processed per block when building residuals and Jacobians). Bounds
            the per-iteration working set with no effect on the result.
        sdf_chunk_size: per-query row block of the Gaussian-SDF field evaluation.
        knn: neighbourhood size for anchor-normal estimation.
        max_iters: default LM iteration count (an explicit ``max_iters=`` wins).
        refine_iters: default iteration count of the opt-in photometric refinement stage.
        label: human-readable provenance (``"full"``, ``"auto:cpu 6.0GiB-free -> 0.50"``).
    """

    n_points: int | None = _FULL_N_POINTS
    jac_row_chunk: int = _FULL_JAC_ROW_CHUNK
    sdf_chunk_size: int = _FULL_SDF_CHUNK
    knn: int = _FULL_KNN
    max_iters: int = _FULL_MAX_ITERS
    refine_iters: int = _FULL_REFINE_ITERS
    label: str = "full"

    def __post_init__(self):
        if self.n_points is not None:
            check_int(self.n_points, "QualityConfig.n_points", 1)
        check_int(self.jac_row_chunk, "QualityConfig.jac_row_chunk", 1)
        check_int(self.sdf_chunk_size, "QualityConfig.sdf_chunk_size", 1)
        check_int(self.knn, "QualityConfig.knn", 3)
        check_int(self.max_iters, "QualityConfig.max_iters", 0)
        check_int(self.refine_iters, "QualityConfig.refine_iters", 0)
        if not isinstance(self.label, str):
            raise ValueError(
                f"QualityConfig.label: expected a str, got {type(self.label).__name__}")
