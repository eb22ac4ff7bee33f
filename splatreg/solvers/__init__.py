"""Solvers: the :func:`solve` entry point, the builtin Levenberg-Marquardt (:func:`run_lm`, the
pure compiled :func:`lm_solve`), the optimistix / jaxopt backends, and the :class:`Solver` step
interface. This package only re-exports."""

from splatreg.solvers.backends import (
    BACKENDS, UnsupportedBackendError, run_jaxopt, run_optimistix, solve, whitened_residuals,
)
from splatreg.solvers.base import (
    DenseSolver, Evaluation, NormalEquations, Objective, Solver, evaluate, prepare_objective,
)
from splatreg.solvers.lm import (
    CONVERGED_REASONS, STOP_REASONS, LMParams, LMResult, lm_params, lm_solve, run_lm,
)

__all__ = [
    "solve", "run_lm", "run_optimistix", "run_jaxopt", "lm_solve", "lm_params", "LMParams",
    "LMResult", "Solver", "DenseSolver", "NormalEquations", "Objective", "Evaluation",
    "evaluate", "prepare_objective", "whitened_residuals", "BACKENDS", "UnsupportedBackendError",
    "STOP_REASONS", "CONVERGED_REASONS",
]
