"""What an LM solve reports: its stop reasons, the "never worse than the start" test, and the
plain-Python ``info`` dict of a finished solve (:func:`lm_info`, shared by the builtin LM, the
optimistix / jaxopt backends and the batch path)."""

from __future__ import annotations

import numpy as np

from splatreg.core import lie

__all__ = ["STOP_REASONS", "CONVERGED_REASONS", "lm_info", "worse_than_start"]

(RUNNING, CONVERGED_STEP, CONVERGED_COST, CONVERGED_GRADIENT, MAX_ITERS, NONFINITE,
 STALLED) = range(7)
STOP_REASONS = ("running", "converged_step", "converged_cost", "converged_gradient", "max_iters",
                "nonfinite", "stalled")
CONVERGED_REASONS = frozenset({"converged_step", "converged_cost", "converged_gradient"})


def _term_records(objective, terms, n_valid, stats) -> list[dict]:
    out = []
    for k, r in enumerate(objective.residuals):
        rec = {"type": type(r).__name__, "weight": float(np.asarray(r.weight)),
               "cost": float(terms[k]), "n_valid": int(n_valid[k])}
        rec.update({name: float(v) for name, v in stats[k].items()})
        out.append(rec)
    return out


def _headline(records, key):
    for rec in records:
        if "overlap" in rec and key in rec:
            return rec[key]
    for rec in records:
        if key in rec:
            return rec[key]
    return None


def lm_info(res, objective, *, quality_label: str, timings: dict,
            backend: str, extra: dict | None = None) -> dict:
    """Plain-Python ``info`` dict from a (host) :class:`~splatreg.solvers.lm.LMResult` of
    ``objective`` (see :func:`splatreg.solvers.lm.run_lm`)."""
    n = int(res.n_iters)
    records = _term_records(objective, res.terms, res.n_valid, res.stats)
    reason = STOP_REASONS[int(res.reason)]
    T = np.asarray(res.T)
    info = {
        "cost": float(res.cost),
        "cost_history": np.asarray(res.cost_history)[: n + 1],
        "n_iters": n,
        "n_accepted": int(res.n_accepted),
        "converged": bool(res.converged),
        "stop_reason": reason,
        "rmse": _headline(records, "rmse"),
        "overlap": _headline(records, "overlap"),
        "overlap_estimate": _headline(records, "overlap_estimate"),
        "correspondence_distance": _headline(records, "correspondence_distance"),
        "trimmed_rmse": _headline(records, "trimmed_rmse"),
        "scale": lie.host_scale(T),
        "information": np.asarray(res.information),
        "covariance": np.asarray(res.covariance) if bool(res.covariance_ok) else None,
        "residuals": records,
        "timings": timings,
        "quality": quality_label,
        "transform": objective.transform,
        "backend": backend,
        "damping": float(res.damping),
    }
    start = float(res.start_cost)
    info["start_cost"] = start
    if extra:
        info.update(extra)
    info["worse_than_start"] = worse_than_start(float(res.cost), start) \
        or bool(info.get("coarse_worse_than_start", False))
    if info["worse_than_start"]:
        info["converged"] = False
    return info


_WORSE_RTOL = 1e-2  # a final cost this much above the start's (same scales) is a failure


def worse_than_start(cost: float, start_cost: float) -> bool:
    """Whether a solve ended above its start on its own cost (the start evaluated under the
    final robust scales, so an adaptive scale cannot hide a drift): ``cost > (1 + 1e-2) *
    start_cost``. A NaN ``start_cost`` (not evaluated) is never worse."""
    return bool(np.isfinite(start_cost) and cost > (1.0 + _WORSE_RTOL) * start_cost
                + np.finfo(np.float32).tiny)
