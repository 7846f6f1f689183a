"""Thrust effectiveness, eqs. (1)-(2): tau = B(alpha) u, its derivatives and the singularity measure.

Column i of B is (cos a, sin a, -l_y cos a + l_x sin a): the yaw moment of a force (Fx, Fy) at (l_x, l_y)
is l_x Fy - l_y Fx. (The extracted paper text prints "l_v"; it is l_y.)
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def effectiveness(alpha: Array, x: Array, y: Array) -> Array:
    """B(alpha), 3 x m."""
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([c, s, -y * c + x * s])


def effectiveness_derivative(alpha: Array, x: Array, y: Array) -> Array:
    """dB_i/d(alpha_i) column by column, 3 x m (B_i depends on alpha_i only)."""
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([-s, c, y * s + x * c])


def force_jacobian(alpha: Array, u: Array, x: Array, y: Array) -> Array:
    """d(B(alpha) u)/d(alpha), 3 x m: the linearisation in constraint (9)."""
    return effectiveness_derivative(alpha, x, y) * u


def columns(alpha: Array, x: Array, y: Array) -> tuple[Array, Array]:
    """B(alpha) and dB/d(alpha) together (see Columns for the hot path's version)."""
    return Columns(x, y)(alpha)


class Columns:
    """B(alpha) and dB/d(alpha) for one layout in five vector operations: stacked, each row of either is
    p0 cos(alpha) + p1 sin(alpha) with per-thruster coefficients fixed by the layout (exact zeros stay
    exact, so singular configurations give det = 0 exactly)."""

    def __init__(self, x: Array, y: Array) -> None:
        one, zero = np.ones_like(x), np.zeros_like(x)
        self._p0 = np.array([one, zero, -y, zero, one, x])
        self._p1 = np.array([zero, one, x, -one, zero, y])

    def __call__(self, alpha: Array) -> tuple[Array, Array]:
        stacked = self._p0 * np.cos(alpha) + self._p1 * np.sin(alpha)
        return stacked[:3], stacked[3:]


def manipulability(alpha: Array, x: Array, y: Array) -> tuple[float, Array]:
    """det(B B^T) and its analytic gradient with respect to alpha.

    With M = sum_i b_i b_i^T, d det(M) = tr(adj(M) dM) and dM/d(alpha_i) = b_i' b_i^T + b_i b_i'^T,
    so d det/d(alpha_i) = 2 b_i^T adj(M) b_i'. The adjugate form stays exact at singular M, where
    det(M) M^{-1} is undefined.
    """
    det, grad, _ = manipulability_of(*columns(alpha, x, y))
    return det, grad


def manipulability_of(b: Array, db: Array) -> tuple[float, Array, float]:
    """det(B B^T), its gradient and tr(B B^T), from B and dB/d(alpha) already computed."""
    (a, bb, c), (_, d, e), (_, _, f) = (b @ b.T).tolist()
    c00, c01, c02 = d * f - e * e, c * e - bb * f, bb * e - c * d
    c11, c12, c22 = a * f - c * c, bb * c - a * e, a * d - bb * bb
    det = a * c00 + bb * c01 + c * c02
    adj2 = np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]])
    adj2 *= 2.0
    grad = (b * (adj2 @ db)).sum(axis=0)
    return det, grad, a + d + f


def manipulability_hessian(alpha: Array, x: Array, y: Array, h: float = 1e-6) -> Array:
    """Hessian of det(B B^T), by central differences of the analytic gradient (used only off the hot path)."""
    m = alpha.size
    hess = np.empty((m, m))
    for i in range(m):
        e = np.zeros(m)
        e[i] = h
        hess[:, i] = (manipulability(alpha + e, x, y)[1] - manipulability(alpha - e, x, y)[1]) / (2 * h)
    return 0.5 * (hess + hess.T)
