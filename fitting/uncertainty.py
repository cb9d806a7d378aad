"""Standard errors and the identifiability report at a solution.

Identifiability. The Jacobian is taken in *relative* units: for a positive parameter x the
column is dr/d(log x) (the image change per 100% change of x); for a position, dr/dp times
its distance to the objects' centre. Divided by the norm M of the weighted model image, its
singular values s_i say by what fraction of the image a unit relative change along the right
singular vector v_i changes the image. A direction is unidentifiable when

    s_i < tol * M        (the images barely depend on it: an exact product such as
                          ambient * ambient_light gives s_i ~ rounding; k of a far light
                          gives s_i ~ k / d), or
    s_i < sigma          (its relative standard error exceeds 100%: noise hides it),

with sigma^2 = sum(r^2) / (n_residuals - n_params). The parameters with a large entry in v_i
are flagged together, with a message in words.

Standard errors (the delta method): cov = sigma^2 (J^T J)^-1 with J = dr/dx in the parameters'
own units (x = exp(theta) for log-stored ones), over the identifiable parameters only (the
flagged ones held at their fitted values). Flagged ones are reported as "unidentifiable".
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .objective import Problem, jacobian, residuals
from .params import Layout, constrained, dx_dtheta

UNIDENTIFIABLE = "unidentifiable"
#: default relative-sensitivity threshold (see the module doc)
TOLERANCE = 1e-3
_MEMBER = 0.2
#: the coefficients of the general attenuation (params.ATTENUATION_NAMES)
_ATTENUATION = {"attenuation_constant", "attenuation_linear", "attenuation_quadratic"}


def _length_scale(problem: Problem, layout: Layout, theta) -> np.ndarray:
    """Per theta entry: |x| for positive parameters, a distance for positions
    (`length_scales` for one problem)."""
    scene = problem.scenes[0]
    centre = scene_centre(scene)
    return length_scales(layout, np.asarray(theta)[None], centre[None],
                         np.asarray(scene.camera.target)[None])[0]


def scene_centre(scene) -> np.ndarray:
    """The mean of the vertices that the faces of `scene` use (world frame): where a position's
    length scale is measured. Padding to a size class (`diffphong.pad_scene`) changes it not:
    its vertices are used by no face."""
    used = [np.asarray(o.mesh.vertices)[np.unique(np.asarray(o.mesh.faces))] for o in scene.objects]
    return np.mean(np.concatenate(used), 0)


def _words(keys: list[str], labels: list[str], layout: Layout) -> str:
    fields = {layout.units[[u.key for u in layout.units].index(k)].field for k in keys}
    names = " and ".join(labels) if len(labels) <= 2 else ", ".join(labels)
    if fields & _ATTENUATION and "intensity" in fields:
        return (f"{names}: a light's term is I / (c + l d + q d^2), so scaling the light's "
                "intensity and the free attenuation coefficients by one factor leaves the images "
                "unchanged (a lone quadratic term against a free intensity is the one number "
                "I / q, not two); fix the intensity or one of the coefficients")
    if fields & _ATTENUATION:
        return (f"{names}: over the distances from the light to the lit surface, the terms of "
                "c + l d + q d^2 change almost alike (d varies little across the surface), so "
                "they cannot be told apart; fix all but one of them")
    if "attenuation_k" in fields:
        return (f"{names}: the light is far from the surface compared with attenuation_k, so "
                "1/(d + k) is almost the same at every pixel and k cannot be told apart from "
                "the light's brightness; fix attenuation_k (or use null)")
    if fields == {"ambient", "ambient_light"}:
        return (f"{names}: the images depend only on the product ambient_light * ambient "
                "(per channel); fix one of them")
    if "intensity" in fields and fields & {"diffuse", "specular", "ambient"}:
        return (f"{names}: the images depend only on the products of the light intensity and "
                "the coefficients; fix the intensity or the coefficients")
    if len(keys) == 1:
        return f"{names}: the images (almost) do not depend on it"
    return f"{names}: the images cannot separate these parameters (they act together)"


def residuals_and_jacobian(problem: Problem, theta):
    """(r, dr/dtheta) at theta: pure, jit it (forward mode, unit by unit: objective.jacobian)."""
    return residuals(theta, problem), jacobian(theta, problem)


def analyse(problem: Problem, theta, tol: float = TOLERANCE, r=None, jac=None) -> dict:
    """Standard errors, covariance and the identifiability report at theta (NumPy results).
    `r`, `jac`: residuals_and_jacobian(problem, theta) where already computed."""
    layout = problem.layout
    theta = jnp.asarray(theta)
    if r is None or jac is None:
        r, jac = residuals_and_jacobian(problem, theta)
    jac = np.asarray(jac, np.float64)   # dr/dtheta
    r = np.asarray(r, np.float64)
    jac_x = jac / np.asarray(dx_dtheta(layout, theta), np.float64)        # dr/dx
    n, p = jac.shape
    model = np.concatenate([np.ravel(np.asarray(v.target * v.sqrt_weight)) for v in problem.views]) + r
    norm = max(float(np.linalg.norm(model)), 1e-300)
    sigma2 = float(r @ r) / max(n - p, 1)
    s, vt, jtj_x = _svd_and_gram(jac_x, _length_scale(problem, layout, theta))
    return _summary(layout, s, vt, norm, sigma2, jtj_x, n, tol, jac_x)


def _svd_and_gram(jac_x, scale):
    """Singular values (descending) and right singular vectors (rows) of the relative
    Jacobian jac_x * scale (jac_x: (..., N, P) in the parameters' own units, `scale` their
    length scales), and J^T J = jac_x^T jac_x, all from that P x P Gram matrix in float64
    (the relative one is it scaled on both sides; its eigenvalues are the squared singular
    values): one pass over the tall matrix instead of an SVD of it (the 256x256 fit's
    102,588 x 11: 6-7 ms against 90-480 ms for NumPy's SVD on this 2-core machine). The
    singular values lose accuracy only below sqrt(eps) ~ 1e-8 of the largest, far under
    the flagging tolerance (TOLERANCE of the model's norm)."""
    gram = np.swapaxes(jac_x, -1, -2) @ jac_x
    scale = np.asarray(scale, np.float64)
    eig, vec = np.linalg.eigh(gram * (scale[..., :, None] * scale[..., None, :]))
    s = np.sqrt(np.maximum(eig[..., ::-1], 0.0))
    vt = np.swapaxes(vec[..., ::-1], -1, -2)
    return s, vt, gram


def analyse_batch(layout: Layout, thetas, r, jac, models, n_residuals, scales, tol: float = TOLERANCE,
                  rows=None) -> list[dict]:
    """`analyse` for B problems of one layout at once, from stacked arrays: thetas (B, P),
    r (B, N) and jac (B, N, P) at the solutions and models (B, N) the weighted targets, where
    rows beyond a problem's own residuals are zero (padding: they change no sum, product or
    singular value); `n_residuals[i]` is problem i's own count, `scales` (B, P) the length
    scales (`length_scales`). The array work (relative Jacobians, their SVDs, J^T J) is one
    batched NumPy call each; only the flagging and the covariance (P x P) are per problem.
    `rows[i]` (optional) picks problem i's own rows for the returned "jacobian"."""
    thetas = np.asarray(thetas, np.float64)
    jac = np.asarray(jac, np.float64)
    r = np.asarray(r, np.float64)
    jac_x = jac / np.asarray(dx_dtheta(layout, thetas), np.float64)[:, None, :]
    p = jac.shape[-1]
    model = np.asarray(models, np.float64) + r
    norms = np.maximum(np.sqrt(np.einsum("bn,bn->b", model, model)), 1e-300)
    n = np.asarray(n_residuals)
    sigma2 = np.einsum("bn,bn->b", r, r) / np.maximum(n - p, 1)
    s, vt, jtj = _svd_and_gram(jac_x, scales)
    described = _described(layout)
    infos = [_summary(layout, s[i], vt[i], float(norms[i]), float(sigma2[i]), jtj[i], int(n[i]),
                      tol, jac_x[i] if rows is None else jac_x[i][rows[i]], described,
                      covariance=False)
             for i in range(jac.shape[0])]
    # the covariances: one stacked pseudo-inverse per pattern of flagged parameters
    patterns: dict = {}
    for i, info in enumerate(infos):
        patterns.setdefault(info["flagged"].tobytes(), []).append(i)
    for members in patterns.values():
        keep = ~infos[members[0]]["flagged"]
        if not keep.any():
            continue
        inv = np.linalg.pinv(jtj[members][:, keep][:, :, keep])
        for i, block in zip(members, inv):
            _set_covariance(infos[i], keep, sigma2[i] * block)
    return infos


def _set_covariance(info: dict, keep: np.ndarray, block: np.ndarray) -> None:
    info["covariance"][np.ix_(keep, keep)] = block
    info["standard_errors"][keep] = np.sqrt(np.maximum(np.diag(block), 0.0))


def _described(layout: Layout) -> tuple:
    """Per theta entry its label and unit key, and each unit's slice (once per layout)."""
    return (layout.labels(), [u.key for u in layout.units for _ in range(u.size)],
            [slice(u.offset, u.offset + u.size) for u in layout.units])


def length_scales(layout: Layout, thetas, centres, camera_targets) -> np.ndarray:
    """`_length_scale` for stacked thetas (B, P): |x| for positive parameters, a position's
    distance to `centres[i]` (the objects' vertex mean) or, for the camera,
    `camera_targets[i]`; both (B, 3), needed only where a position is free."""
    x = np.asarray(constrained(layout, np.asarray(thetas, np.float64)), np.float64)
    scale = np.abs(x)
    for u in layout.units:
        if not u.log:
            ref = np.asarray(camera_targets if u.kind == "camera" else centres, np.float64)
            d = np.linalg.norm(x[:, u.offset:u.offset + u.size] - ref, axis=1)
            scale[:, u.offset:u.offset + u.size] = np.maximum(d, 1e-12)[:, None]
    return scale


def _summary(layout: Layout, s, vt, norm: float, sigma2: float, jtj_x, n: int, tol: float,
             jac_x, described: tuple | None = None, covariance: bool = True) -> dict:
    """The report from the relative Jacobian's singular values `s` and right vectors `vt`,
    the weighted model's norm, sigma^2 and J^T J in the parameters' own units (with
    `covariance` False the covariance and standard errors are left NaN, for the caller)."""
    p = jtj_x.shape[0]
    labels, entry_unit, slices = _described(layout) if described is None else described
    groups: dict[tuple, list] = {}
    flagged = np.zeros(p, bool)
    for si, v in zip(s, vt):
        if si >= tol * norm and si >= np.sqrt(sigma2):
            continue
        members = np.nonzero(np.abs(v) >= _MEMBER * np.max(np.abs(v)))[0]
        flagged[members] = True
        keys = tuple(dict.fromkeys(entry_unit[j] for j in members))
        groups.setdefault(keys, []).extend(labels[j] for j in members)
    for sl in slices:  # a unit is reported as a whole
        if flagged[sl].any():
            flagged[sl] = True
    unidentifiable = [{"parameters": list(keys), "message": _words(list(keys), sorted(set(lab)), layout)}
                      for keys, lab in groups.items()]
    keep = ~flagged
    se = np.full(p, np.nan)
    cov = np.full((p, p), np.nan)
    smin = float(s[-1]) if s.size else 0.0
    info = {
        "standard_errors": se, "covariance": cov, "flagged": flagged, "sigma": np.sqrt(sigma2),
        "n_residuals": n, "jacobian": jac_x,
        "identifiability": {
            "singular_values": [float(v / norm) for v in s],
            "condition_number": float(s[0] / smin) if smin > 0 else "infinite",
            "tolerance": tol,
            "unidentifiable": unidentifiable,
        },
    }
    if covariance and keep.any():
        _set_covariance(info, keep, sigma2 * np.linalg.pinv(jtj_x[np.ix_(keep, keep)]))
    return info
