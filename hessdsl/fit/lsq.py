"""Bounded nonlinear least squares with the numbers an engineer needs to trust the result.

The residual function evaluates many parameter vectors at once (a (k, p) array to (k, N)
residuals), so the forward-difference Jacobian is one call. Parameters are scaled by their
start values; the Jacobian is judged after scaling each column to unit length, whose
condition number says whether the data determine the parameters at all (a pseudo-inverse of
a singular problem gives standard errors of zero, which are lies). Standard errors come from
that scaled Jacobian at the optimum, only when it is well conditioned.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

Residuals = Callable[[np.ndarray], np.ndarray]
STEP = 1e-6
"""Relative forward-difference step of the Jacobian."""


@dataclass
class Solution:
    values: np.ndarray  # SI
    residuals: np.ndarray  # (N,) at the optimum, weighted as fitted
    jacobian: np.ndarray  # (N, p), d residuals / d values
    stderr: np.ndarray  # one standard error each (nan when not determined)
    condition: float  # of the column-scaled Jacobian
    weak: np.ndarray  # weights of the parameters in the least determined direction
    at_bound: tuple[int, ...]  # indices of the values on a bound
    evaluations: int
    message: str


def _scale(x0: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    span = np.where(np.isfinite(upper - lower), upper - lower, 1.0)
    return np.where(x0 != 0, np.abs(x0), np.where(span > 0, span, 1.0))


def jacobian(fun: Residuals, x: np.ndarray, upper: np.ndarray, scale: np.ndarray):
    """(residuals at x, forward-difference Jacobian) from one batched call; a step that
    would cross the upper bound goes backwards."""
    h = STEP * np.maximum(np.abs(x), scale)
    h = np.where(x + h > upper, -h, h)
    batch = np.vstack([x, x + np.diag(h)])
    out = fun(batch)
    return out[0], ((out[1:] - out[0]) / h[:, None]).T


def solve(fun: Residuals, x0, lower, upper, linear=()) -> Solution:
    """Minimise ||fun(x)||² within [lower, upper] from ``x0``. Parameters in ``linear``
    (indices) enter the residuals linearly: one exact linear solve for them first gives the
    nonlinear iteration a start that does not depend on guessing them."""
    x0, lower, upper = (np.asarray(a, dtype=float) for a in (x0, lower, upper))
    scale = _scale(x0, lower, upper)
    if len(linear):
        r, jac = jacobian(fun, x0, upper, scale)
        cols = list(linear)
        step, *_ = np.linalg.lstsq(jac[:, cols], -r, rcond=None)
        x0 = x0.copy()
        x0[cols] = np.clip(x0[cols] + step, lower[cols], upper[cols])
        scale = _scale(x0, lower, upper)
    cache: dict = {}

    def residual(z):
        x = z * scale
        key = z.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = jacobian(fun, x, upper, scale)
        return cache[key][0]

    def jac(z):
        residual(z)
        return cache[z.tobytes()][1] * scale

    lo, hi = lower / scale, upper / scale
    z0 = np.clip(x0 / scale, lo, hi)
    sol = least_squares(residual, z0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200)
    x = sol.x * scale
    r, J = jacobian(fun, x, upper, scale)
    n, p = J.shape
    norms = np.linalg.norm(J, axis=0)
    safe = np.where(norms > 0, norms, 1.0)
    _, s, vt = np.linalg.svd(J / safe, full_matrices=False)
    condition = float(s[0] / s[-1]) if s[-1] > 0 and np.all(norms > 0) else np.inf
    weak = np.abs(vt[-1])
    stderr = np.full(p, np.nan)
    if n > p and np.isfinite(condition):
        s2 = float(r @ r) / (n - p)
        cov = (vt.T / s**2) @ vt * s2 / np.outer(safe, safe)
        stderr = np.sqrt(np.maximum(np.diag(cov), 0.0))
    tol = 1e-6 * np.maximum(np.abs(x), scale)
    at_bound = tuple(i for i in range(p) if x[i] - lower[i] <= tol[i] or upper[i] - x[i]
                     <= tol[i])
    return Solution(x, r, J, stderr, condition, weak, at_bound, int(sol.nfev), sol.message)


def freeing_gain(J: np.ndarray, r: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """For each column of ``extra`` (d residuals / d a fixed parameter): the drop of
    ||r||² a first-order step in that parameter (with the fitted ones re-optimised) gives."""
    q, _ = np.linalg.qr(J)
    perp = extra - q @ (q.T @ extra)
    norm2 = np.einsum("ij,ij->j", perp, perp)
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = (r @ perp) ** 2 / norm2
    return np.where(norm2 > 0, gain, 0.0)
