"""The terms of criterion (3): power W(u) = sum k |u|^{3/2} and the singularity penalty rho/(eps + det)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def power(u: Array, k: Array) -> float:
    """Total power, W = sum_i k_i |u_i|^{3/2} (the reported value; not smoothed)."""
    a = np.abs(u)
    return float(k @ (a * np.sqrt(a)))


def power_gradient(u: Array, k: Array) -> Array:
    """dW_i/du_i = 1.5 k sign(u) |u|^{1/2}: exact, finite everywhere (0 at u = 0)."""
    return 1.5 * k * np.sign(u) * np.sqrt(np.abs(u))


def power_curvature(u: Array, k: Array, smoothing: float) -> Array:
    """W''_i used in the QP's quadratic model W' du + W'' du^2 of W_i about u_0 (the majoriser: sqp.py).

    The exact d2W/du2 = 0.75 k |u|^{-1/2} is infinite at u = 0 (every thruster starting or passing through
    zero thrust), which would freeze u there. Decision: evaluate it at max(|u|, smoothing), a thrust well
    below any operating point (the vessel file's weights.power_smoothing). The gradient stays exact, so a
    converged SQP iterate (delta = 0) satisfies the true first-order conditions; only the step length
    near zero thrust changes.
    """
    return 0.75 * k / np.sqrt(np.maximum(np.abs(u), smoothing))


class PowerModel:
    """power_gradient and 1/sqrt(2 power_curvature) (the QP's thrust scaling: its Hessian is 2 W''), in
    plain floats for the per-sample hot path (see effectiveness.Layout for why); the same formulas as
    above, tested against them."""

    def __init__(self, k: Array, smoothing: float) -> None:
        self._coef = [(1.5 * kk, 1.0 / math.sqrt(1.5 * kk)) for kk in np.asarray(k, float).tolist()]
        self._sqrt_smoothing = math.sqrt(smoothing)

    def gradient_and_scale(self, u: list[float]) -> tuple[list[float], list[float]]:
        sqrt, floor = math.sqrt, self._sqrt_smoothing
        grad, scale = [], []
        for ui, (g, c) in zip(u, self._coef, strict=False):
            r = sqrt(abs(ui))
            grad.append(math.copysign(r, ui) * g)
            scale.append(sqrt(r if r > floor else floor) * c)
        return grad, scale


def singularity_penalty(det: float, rho: float, epsilon: float) -> float:
    return rho / (epsilon + det)


def singularity_gradient(det: float, det_grad: Array, rho: float, epsilon: float) -> Array:
    """d/d(alpha) of rho/(eps + det(B B^T)), analytic (the paper used finite differences)."""
    return singularity_slope(det, rho, epsilon) * det_grad


def singularity_slope(det: float, rho: float, epsilon: float) -> float:
    """d/d(det) of rho/(eps + det): the chain-rule factor of singularity_gradient."""
    return -rho / (epsilon + det) ** 2
