"""The terms of criterion (3): power W(u) = sum k |u|^{3/2} and the singularity penalty rho/(eps + det)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def power(u: Array, k: Array) -> float:
    """Total power, W = sum_i k_i |u_i|^{3/2} (the reported value; not smoothed)."""
    return float(np.sum(k * np.abs(u) ** 1.5))


def power_gradient(u: Array, k: Array) -> Array:
    """dW_i/du_i = 1.5 k sign(u) |u|^{1/2}: exact, finite everywhere (0 at u = 0)."""
    return 1.5 * k * np.sign(u) * np.sqrt(np.abs(u))


def power_curvature(u: Array, k: Array, smoothing: float) -> Array:
    """Curvature used in the QP's quadratic model of W_i about u_0.

    The exact d2W/du2 = 0.75 k |u|^{-1/2} is infinite at u = 0 (every thruster starting or passing through
    zero thrust), which would freeze u there. Decision: evaluate it at max(|u|, smoothing), a thrust well
    below any operating point (the vessel file's weights.power_smoothing). The gradient stays exact, so a
    converged SQP iterate (delta = 0) satisfies the true first-order conditions; only the step length
    near zero thrust changes. Tested in tests/test_cost.py.
    """
    return 0.75 * k / np.sqrt(np.maximum(np.abs(u), smoothing))


def singularity_penalty(det: float, rho: float, epsilon: float) -> float:
    return rho / (epsilon + det)


def singularity_gradient(det: float, det_grad: Array, rho: float, epsilon: float) -> Array:
    """d/d(alpha) of rho/(eps + det(B B^T)), analytic (the paper used finite differences)."""
    return (-rho / (epsilon + det) ** 2) * det_grad
