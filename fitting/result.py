"""FitResult: what a fit returns, and its JSON "fit" section (SCENE_FORMAT.md)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from diffphong import Scene

from .uncertainty import UNIDENTIFIABLE


def _json(value) -> Any:
    """Numbers and nested lists; NaN/inf never reach JSON (strings stand for them)."""
    if isinstance(value, str) or value is None:
        return value
    if isinstance(value, dict):
        return {k: _json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json(v) for v in value]
    arr = np.asarray(value)
    if arr.dtype == bool:
        return arr.tolist()
    if np.issubdtype(arr.dtype, np.integer):
        return arr.tolist()
    if arr.ndim == 0:
        v = float(arr)
        return v if np.isfinite(v) else ("infinite" if np.isinf(v) else "undefined")
    return [_json(v) for v in arr]


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of `fitting.fit`.

    scene: the fitted Scene (a list of Scenes when several were given).
    values: {name: np.ndarray} fitted values per name given in `free`; shaped like the
        parameter, stacked (n, ...) where the name covers several objects or lights.
    standard_errors: {name: array shaped like the parameter, or the string "unidentifiable";
        a list of those where several objects or lights share the name}.
    iterations: solver steps (of the best start with multistart).
    residual: root mean square of the weighted residual (fit - target) * sqrt(weight) over
        every pixel and channel of every view with non-zero weight (background pixels
        included); with no masks or weights, the plain RMS over pixels and channels.
    result: "successful", "max_steps_reached", "nonfinite", "diverged", "unidentifiable", ...
    success: result == "successful".
    solver, wall_seconds (the whole fit, compilation included), compile_seconds (its part
        JAX spent tracing and compiling, the rasterizer's included), solve_seconds (the
        compiled solve alone, after compilation; without the final Jacobian and report), identifiability ({singular_values, condition_number, tolerance,
        unidentifiable: [{parameters, message}]}), history (one dict per solver step:
        iteration, residual (RMS at the point evaluated), accepted_residual, step (max
        |delta theta|), seconds (since the solve began), theta (accepted point); with
        multistart one dict per start), message (one line in words).
    coarse_iterations: steps of the coarse stage that came before `iterations` (a fit of
        many cached pixels is first solved on a subset of them: `fitting.solve.lm_solve`).
    programs: for `fit_batch`, what the batch compiled: "size_classes" (groups of problems
        whose meshes share a size class, `diffphong.sizes`), "rasterize" and "solve"
        (programs traced and compiled for them; 0 where this process had them already).
    theta, labels, covariance: the unconstrained solution, one label per free number, and
        the covariance of the free numbers in their own units (NaN rows for flagged ones);
        in a texture fit (`fitting.texels`), those of the numbers other than the texels.
    unseen: in a texture fit, per free texture (keyed "objects[i].diffuse"), a bool array
        shaped like its texels: True where no weighted pixel samples the texel (it keeps its
        start value, and its standard error is NaN).
    """
    scene: Scene | list[Scene]
    values: dict[str, np.ndarray]
    standard_errors: dict[str, Any]
    iterations: int
    residual: float
    result: str
    success: bool
    solver: str
    wall_seconds: float
    compile_seconds: float
    identifiability: dict[str, Any]
    history: list[dict[str, Any]]
    message: str = ""
    theta: np.ndarray | None = None
    labels: tuple[str, ...] = ()
    covariance: np.ndarray | None = None
    start_residual: float = float("nan")
    solve_seconds: float = float("nan")
    programs: dict[str, int] | None = None
    coarse_iterations: int = 0
    unseen: dict[str, np.ndarray] | None = None

    def report(self) -> dict[str, Any]:
        """The JSON-safe "fit" section: standard errors ("unidentifiable" for flagged
        parameters), iterations, residual, times, solver, result, identifiability, values."""
        textures = set(self.unseen or {})
        return _json({
            # a texture's texels and standard errors are images, written as files by the
            # command line (`diffphong fit`); here, their summary
            "standard_errors": {k: (_texture_summary(v, self.unseen[k]) if k in textures else v)
                                for k, v in self.standard_errors.items()},
            "values": {k: ({"shape": list(np.shape(v))} if k in textures else v)
                       for k, v in self.values.items()},
            "iterations": int(self.iterations),
            **({"coarse_iterations": int(self.coarse_iterations)} if self.coarse_iterations
               else {}),
            "residual": self.residual,
            "start_residual": self.start_residual,
            "wall_seconds": self.wall_seconds,
            "compile_seconds": self.compile_seconds,
            "solver": self.solver,
            "result": self.result,
            "message": self.message,
            "identifiability": self.identifiability,
            **({} if self.unseen is None else
               {"unseen_texels": {k: int(np.sum(v)) for k, v in self.unseen.items()}}),
            **({} if self.programs is None else {"programs": self.programs}),
        })


def _texture_summary(se: np.ndarray, unseen: np.ndarray) -> dict[str, Any]:
    seen = ~np.asarray(unseen)
    return {"shape": list(np.shape(se)), "seen": int(seen.sum()),
            "unseen": int((~seen).sum()),
            "median": float(np.median(se[seen])) if seen.any() else float("nan")}


def grouped_errors(layout, se: np.ndarray, flagged: np.ndarray) -> dict[str, Any]:
    out: dict[str, list] = {g: [] for g in layout.groups}
    for u in layout.units:
        sl = slice(u.offset, u.offset + u.size)
        out[u.group].append(UNIDENTIFIABLE if flagged[sl].any() else se[sl].reshape(u.shape))
    return {g: (v[0] if len(v) == 1 else v) for g, v in out.items()}
