"""The terms of criterion (3): power W(u) = sum k |u|^{3/2} and the singularity penalty rho/(eps + det)."""

from __future__ import annotations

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
    """Curvature used in the QP's quadratic model of W_i about u_0.

    The exact d2W/du2 = 0.75 k |u|^{-1/2} is infinite at u = 0 (every thruster starting or passing through
    zero thrust), which would freeze u there. Decision: evaluate it at max(|u|, smoothing), a thrust well
    below any operating point (the vessel file's weights.power_smoothing). The gradient stays exact, so a
    converged SQP iterate (delta = 0) satisfies the true first-order conditions; only the step length
    near zero thrust changes.
    """
    return 0.75 * k / np.sqrt(np.maximum(np.abs(u), smoothing))


class PowerModel:
    """power_gradient and 1/sqrt(power_curvature) (the QP's thrust scaling) with coefficients precomputed:
    the same formulas as above in the fewest vector operations, for the per-sample hot path."""

    def __init__(self, k: Array, smoothing: float) -> None:
        self._grad_coef = 1.5 * k
        self._scale_coef = 1.0 / np.sqrt(0.75 * k)
        self._sqrt_smoothing = float(np.sqrt(smoothing))

    def gradient_and_scale(self, u: Array) -> tuple[Array, Array]:
        r = np.sqrt(np.abs(u))
        grad = np.copysign(r, u) * self._grad_coef
        grad[r == 0.0] = 0.0  # copysign keeps -0.0; sign(0) = 0 in power_gradient
        return grad, np.sqrt(np.maximum(r, self._sqrt_smoothing)) * self._scale_coef


def singularity_penalty(det: float, rho: float, epsilon: float) -> float:
    return rho / (epsilon + det)


def singularity_gradient(det: float, det_grad: Array, rho: float, epsilon: float) -> Array:
    """d/d(alpha) of rho/(eps + det(B B^T)), analytic (the paper used finite differences)."""
    return (-rho / (epsilon + det) ** 2) * det_grad
