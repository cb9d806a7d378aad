"""The report of a batch: one `FitResult` per problem, as `fitting.fit` gives it.

Identifiability and standard errors come from `uncertainty.analyse_batch` over the whole
batch in one NumPy pass; the fitted values are written into every problem's scene at once
(`params.applier`).
"""

from __future__ import annotations

import math

import numpy as np

from diffphong import Scene

from .batch_prepare import Prepared
from .fitter import result_message
from .params import applier, constrained, grouped
from .result import FitResult, grouped_errors
from .solve import SolverConfig, result_name
from .uncertainty import TOLERANCE, analyse_batch, length_scales, scene_centre

__all__ = ["finish", "scene_centre"]


def finish(prepared: Prepared, out: dict, config: SolverConfig, wall_seconds: float,
           compile_seconds: float, tol: float = TOLERANCE,
           programs: dict[str, int] | None = None) -> list[FitResult]:
    """One FitResult per problem, as `fitting.fit` reports it (identifiability and standard
    errors as `fitting.uncertainty.analyse` gives them, from `analyse_batch` over the whole
    batch). `history` is empty (a batch has no per-step log); wall and compile seconds are
    those of the whole batch, and so is `programs` (what the batch compiled)."""
    layout = prepared.layout
    n = prepared.theta0.shape[0]
    thetas = np.asarray(out["theta"])
    views = prepared.problems.views
    models = np.concatenate([np.asarray(v.target * v.sqrt_weight).reshape(n, -1)
                             for v in views], axis=1)
    sizes = [r.stop - r.start if isinstance(r, slice) else r.size for r in prepared.rows]
    if all(u.log for u in layout.units):
        refs = np.zeros((n, 3))
        centres = cameras = refs
    else:
        centres = np.stack([scene_centre(s) for s in prepared.scenes])
        cameras = np.stack([np.asarray(s.camera.target) for s in prepared.scenes])
    scales = length_scales(layout, thetas, centres, cameras)
    infos = analyse_batch(layout, thetas, out["r"], out["jac"], models, sizes, scales, tol,
                          prepared.rows)
    x_all = np.asarray(constrained(layout, thetas.astype(np.float64)), np.float64)
    fitted = applier(layout, prepared.scenes[0])(thetas, x_all, prepared.scenes)
    results = []
    for i, info in enumerate(infos):
        theta = thetas[i]
        flagged = info["flagged"]
        result = result_name(int(out["result"][i]))
        if result == "successful" and flagged.any():
            result = "unidentifiable"
        count = prepared.counts[i]
        c = float(out["cost"][i])
        x = x_all[i]
        results.append(FitResult(
            scene=fitted[i],
            values={g: np.asarray(v) for g, v in grouped(layout, x).items()},
            standard_errors=grouped_errors(layout, info["standard_errors"], flagged),
            iterations=int(out["steps"][i]), coarse_iterations=int(out["coarse_steps"][i]),
            residual=math.sqrt(c / count) if math.isfinite(c) else float("inf"),
            result=result, success=result == "successful", solver=config.solver,
            wall_seconds=wall_seconds, compile_seconds=compile_seconds,
            identifiability=info["identifiability"], history=[],
            message=result_message(result, config, info), theta=theta, labels=tuple(layout.labels()),
            covariance=info["covariance"],
            start_residual=math.sqrt(float(out["start_cost"][i]) / count), programs=programs))
    return results
