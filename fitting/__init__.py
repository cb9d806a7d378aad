"""fitting: recover Phong materials and lights from images with optimistix.

The public API is what this module exports: `fit` (checked, timed, reported) over the pure,
jit- and vmap-able core `build_problem` / `solve_problem` / `analyse`; texture fits
(`fitting.texels`, which `fit` calls) over `texture_problem` / `texture_residuals`.
"""

from .batch import fit_batch
from .distributed import fit_distributed
from .fitter import check_inputs, fit
from .objective import Problem, View, build_problem, cost, residuals
from .params import GROUP_NAMES, Layout, Unit, apply, constrained, make_layout, to_theta, unconstrained
from .result import FitResult
from .solve import (SOLVERS, SolverConfig, linear_init, make_solver, multistart_thetas,
                    result_name, solve_problem, solve_starts)
from .texels import texture_problem, texture_residuals
from .uncertainty import UNIDENTIFIABLE, analyse, residuals_and_jacobian

__all__ = [
    "FitResult", "GROUP_NAMES", "Layout", "Problem", "SOLVERS", "SolverConfig", "UNIDENTIFIABLE",
    "Unit", "View", "analyse", "apply", "build_problem", "check_inputs", "constrained", "cost",
    "fit", "fit_batch", "fit_distributed", "linear_init", "make_layout", "make_solver", "multistart_thetas", "residuals",
    "residuals_and_jacobian", "result_name", "solve_problem", "solve_starts", "texture_problem",
    "texture_residuals", "to_theta", "unconstrained",
]
