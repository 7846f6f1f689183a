"""One SQP iteration: linearise criterion (3) and constraint (4) at (alpha_k, u_k), build QP (8)-(12),
solve it with a pluggable backend, and recover a solution that meets every limit exactly.

QP variables x = (du, dalpha, s), relative to the linearisation point. Decisions where the paper is
silent or loose:
- (8) prints the second-order power term as W'' du^2; the Taylor model is 1/2 W'' du^2, used here
  (the paper's form would double the curvature and halve every Newton step on the thrust).
- W'' is infinite at u = 0: see cost.power_curvature.
- With more than one iteration per sample the azimuth term stays (alpha - alpha_prev)' Omega (...) about
  the previous *sample*, and the rate bounds stay relative to it: iterations refine, they do not add rate.
- The QP is scaled (x = S x~ with S = diag(1/sqrt(H)), unit-norm equality rows) so every backend sees
  H = I and O(1) rows whatever the vessel's units; the slack keeps it always feasible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .cost import power_curvature, power_gradient, singularity_gradient
from .effectiveness import columns, manipulability, manipulability_hessian, manipulability_of
from .qp import QPBackend, QPProblem, QPSolution
from .vessel import Vessel, Weights

Array = NDArray[np.float64]


@dataclass
class SampleBounds:
    """Absolute bounds on u and alpha for one sample: limits, rates and faults already intersected."""

    u_lo: Array
    u_hi: Array
    a_lo: Array
    a_hi: Array


@dataclass
class Linearisation:
    """Everything evaluated at one alpha: B, dB/d(alpha), det(B B^T) and its gradient.

    The allocator keeps the one at its current state, so a sample computes it once (the next sample's
    linearisation point is this sample's solution) and the reported tau and det come from it.
    """

    alpha: Array
    b: Array
    db: Array
    det: float
    det_grad: Array

    @classmethod
    def at(cls, vessel: Vessel, alpha: Array) -> Linearisation:
        b, db = columns(alpha, vessel.x, vessel.y)
        det, grad = manipulability_of(b, db)
        return cls(alpha, b, db, det, grad)


@dataclass
class StepResult:
    alpha: Array
    u: Array
    qp: QPSolution


def penalty_gradient(vessel: Vessel, weights: Weights, lin: Linearisation, bounds: SampleBounds) -> Array:
    """Gradient of rho/(eps + det(B B^T)) at alpha_k, with an escape from exactly singular points.

    At a singular configuration that is a stationary point of det (e.g. all azimuths equal in the paper's
    layout) the gradient is exactly zero: the penalty has its peak there, and a method that only sees the
    first-order term never leaves. There we take the gradient one rate-limited step away along the
    direction in which det grows fastest to second order (top eigenvector of its Hessian over the
    thrusters that may move), so the QP starts down the slope. Deterministic: the eigenvector's sign is
    fixed so that its largest component is positive.
    """
    if weights.rho == 0.0:
        return np.zeros(vessel.m)
    det, grad = lin.det, lin.det_grad
    step = 0.5 * (bounds.a_hi - bounds.a_lo)
    scale = (float(np.einsum("ij,ij->", lin.b, lin.b)) / 3.0) ** 3  # det <= (tr BB'/3)^3
    if det < 1e-9 * scale and float(np.abs(grad) @ step) < 1e-12 * scale and np.any(step > 0):
        movable = step > 0
        hess = manipulability_hessian(lin.alpha, vessel.x, vessel.y)[np.ix_(movable, movable)]
        _, vecs = np.linalg.eigh(hess)
        v = np.zeros(vessel.m)
        v[movable] = vecs[:, -1]
        if v[np.argmax(np.abs(v))] < 0:
            v = -v
        probe = np.clip(lin.alpha + step * v / np.abs(v).max(), bounds.a_lo, bounds.a_hi)
        det, grad = manipulability(probe, vessel.x, vessel.y)
    return singularity_gradient(det, grad, weights.rho, weights.epsilon)


def build_qp(
    vessel: Vessel,
    weights: Weights,
    tau: Array,
    lin: Linearisation,
    u_k: Array,
    alpha_prev: Array,
    bounds: SampleBounds,
) -> tuple[QPProblem, Array]:
    """QP (8)-(12) at (alpha_k = lin.alpha, u_k), scaled; returns the problem and S (x = S x~)."""
    m = vessel.m
    omega = np.asarray(weights.omega)
    alpha_k = lin.alpha
    h = np.concatenate([
        power_curvature(u_k, vessel.k, weights.power_smoothing), 2.0 * omega, 2.0 * np.asarray(weights.Q)
    ])
    f = np.concatenate([
        power_gradient(u_k, vessel.k),
        2.0 * omega * (alpha_k - alpha_prev) + penalty_gradient(vessel, weights, lin, bounds),
        np.zeros(3),
    ])
    s = 1.0 / np.sqrt(h)
    a_eq = np.empty((3, 2 * m + 3))
    a_eq[:, :m] = lin.b * s[:m]
    a_eq[:, m : 2 * m] = lin.db * (u_k * s[m : 2 * m])  # d(B u)/d(alpha), constraint (9)
    a_eq[:, 2 * m :] = np.diag(s[2 * m :])
    row = 1.0 / np.sqrt(np.einsum("ij,ij->i", a_eq, a_eq))
    a_eq *= row[:, None]
    b_eq = (tau - lin.b @ u_k) * row
    inf = np.full(3, np.inf)
    lb = np.concatenate([bounds.u_lo - u_k, bounds.a_lo - alpha_k, -inf]) / s
    ub = np.concatenate([bounds.u_hi - u_k, bounds.a_hi - alpha_k, inf]) / s
    return QPProblem(h=np.ones(2 * m + 3), f=f * s, a_eq=a_eq, b_eq=b_eq, lb=lb, ub=ub), s


def sqp_step(
    vessel: Vessel,
    weights: Weights,
    backend: QPBackend,
    tau: Array,
    lin: Linearisation,
    u_k: Array,
    alpha_prev: Array,
    bounds: SampleBounds,
) -> StepResult:
    """Build, solve, recover. On a failed solve it returns the (bounded) linearisation point."""
    problem, s = build_qp(vessel, weights, tau, lin, u_k, alpha_prev, bounds)
    sol = backend.solve(problem)
    m = vessel.m
    if sol.ok:
        x = sol.x * s
        u, alpha = u_k + x[:m], lin.alpha + x[m : 2 * m]
    else:
        u, alpha = u_k, lin.alpha
    # The one place every limit is enforced: whatever the solver's tolerance, the result is inside.
    return StepResult(
        alpha=np.clip(alpha, bounds.a_lo, bounds.a_hi),
        u=np.clip(u, bounds.u_lo, bounds.u_hi),
        qp=sol,
    )
