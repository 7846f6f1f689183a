"""One SQP iteration: linearise criterion (3) and constraint (4) at (alpha_k, u_k), build QP (8)-(12),
solve it with a pluggable backend, and recover a solution that meets every limit exactly.

QP variables x = (du, dalpha, s), relative to the linearisation point. Decisions where the paper is
silent or loose:
- (8) prints the second-order power term as W'' du^2; the Taylor model is 1/2 W'' du^2, used here
  (the paper's form would double the curvature and halve every Newton step on the thrust).
- W'' is infinite at u = 0: see cost.power_curvature.
- An idle thruster (u_k = 0) has a zero column u_k dB/dalpha in (9): the QP sees no use in turning it,
  so it stays idle wherever it points (e.g. splayed by the penalty to where its thrust would add the
  wrong yaw) while the command goes unattained. Unidirectional thrusters (u_min >= 0) are therefore
  linearised at max(u_k, power_smoothing): the QP sees which way turning would help, at the price of
  a prediction error of at most power_smoothing * |dalpha| (~2 N here) that the next sample corrects.
- With more than one iteration per sample the azimuth term stays (alpha - alpha_prev)' Omega (...) about
  the previous *sample*, and the rate bounds stay relative to it: iterations refine, they do not add rate.
- The QP is scaled (x = S x~ with S = diag(1/sqrt(H))) so every backend sees H = I whatever the
  vessel's units; the slack keeps it always feasible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .cost import PowerModel, singularity_gradient
from .effectiveness import Columns, manipulability, manipulability_hessian, manipulability_of
from .qp import QPBackend, QPProblem, QPSolution
from .vessel import Vessel, Weights

Array = NDArray[np.float64]


@dataclass
class SampleBounds:
    """Absolute bounds on z = (u, alpha) for one sample: limits, rates and faults already intersected."""

    lo: Array  # (2m,)
    hi: Array  # (2m,)

    @property
    def m(self) -> int:
        return self.lo.size // 2

    @property
    def u_lo(self) -> Array:
        return self.lo[: self.m]

    @property
    def u_hi(self) -> Array:
        return self.hi[: self.m]

    @property
    def a_lo(self) -> Array:
        return self.lo[self.m :]

    @property
    def a_hi(self) -> Array:
        return self.hi[self.m :]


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
    trace: float  # tr(B B^T); det <= (trace/3)^3 gives det its natural scale

    @classmethod
    def at(cls, columns: Columns, alpha: Array) -> Linearisation:
        b, db = columns(alpha)
        det, grad, trace = manipulability_of(b, db)
        return cls(alpha, b, db, det, grad, trace)


@dataclass
class StepResult:
    z: Array  # (u, alpha), inside the sample's bounds
    qp: QPSolution


ESCAPE_LOOKAHEAD = np.radians(10.0)  # how far ahead the escape compares candidate directions


def penalty_gradient(vessel: Vessel, weights: Weights, lin: Linearisation, bounds: SampleBounds) -> Array:
    """Gradient of rho/(eps + det(B B^T)) at alpha_k, with an escape from exactly singular points.

    At a singular configuration that is a stationary point of det (e.g. all azimuths equal in the paper's
    layout) the gradient is exactly zero: the penalty has its peak there, and a method that only sees the
    first-order term never leaves. There we take the gradient one rate-limited step away along a
    direction of positive curvature of det (eigenvectors of its Hessian over the thrusters that may
    move). Directions that grow equally fast at second order can lead to very different configurations
    (in the paper's layout one of them tops out at det ~ 6 m^2, another passes 1000 m^2), so each
    candidate, with either sign, is compared by det a look-ahead distance away and the largest wins.
    Deterministic for a given state.
    """
    det, grad = lin.det, lin.det_grad
    scale = (lin.trace / 3.0) ** 3
    if det < 1e-9 * scale:
        step = 0.5 * (bounds.a_hi - bounds.a_lo)
        if float(np.abs(grad) @ step) < 1e-12 * scale and np.any(step > 0):
            direction = _escape_direction(vessel, lin.alpha, step > 0)
            probe = np.clip(lin.alpha + step * direction, bounds.a_lo, bounds.a_hi)
            det, grad = manipulability(probe, vessel.x, vessel.y)
    return singularity_gradient(det, grad, weights.rho, weights.epsilon)


def _escape_direction(vessel: Vessel, alpha: Array, movable: NDArray[np.bool_]) -> Array:
    """Direction (max-norm 1) out of a singular point: see penalty_gradient.

    Candidates: every positive-curvature eigenvector with both signs and, because the top eigenvalue is
    often repeated (symmetric layouts) so LAPACK's basis of that plane is arbitrary, 24 directions
    around the plane of the top two eigenvectors.
    """
    hess = manipulability_hessian(alpha, vessel.x, vessel.y)[np.ix_(movable, movable)]
    vals, vecs = np.linalg.eigh(hess)
    positive = vecs[:, vals > 1e-9 * max(float(np.abs(vals).max()), 1e-300)]
    candidates = [sign * positive[:, j] for j in range(positive.shape[1]) for sign in (1.0, -1.0)]
    if positive.shape[1] >= 2:
        for theta in np.linspace(0.0, 2 * np.pi, 24, endpoint=False):
            candidates.append(np.cos(theta) * positive[:, -1] + np.sin(theta) * positive[:, -2])
    best, best_det = np.zeros(vessel.m), 0.0
    for c in candidates:
        d = np.zeros(vessel.m)
        d[movable] = c
        d /= np.abs(d).max()
        ahead = np.clip(alpha + ESCAPE_LOOKAHEAD * d, vessel.alpha_min, vessel.alpha_max)
        det_ahead = manipulability(ahead, vessel.x, vessel.y)[0]
        if det_ahead > best_det:
            best, best_det = d, det_ahead
    return best


class SqpStep:
    """One SQP iteration for one vessel: build QP (8)-(12) at (alpha_k, u_k), solve, recover.

    Everything that depends only on the vessel and the weights is computed once (set_weights); the
    per-sample work is a few dozen small vector operations into reused buffers, plus the solve.
    """

    def __init__(self, vessel: Vessel, weights: Weights, backend: QPBackend) -> None:
        self.vessel = vessel
        self.backend = backend
        self.columns = Columns(vessel.x, vessel.y)
        m = vessel.m
        n = 2 * m + 3
        ones = np.ones(n)
        ones.setflags(write=False)  # constant: backends may cache what they derive from it
        self._s = np.empty(n)
        self._a = np.zeros((3, n))
        inf = np.full(n, np.inf)
        self._problem = QPProblem(ones, np.zeros(n), self._a, np.zeros(3), lb=-inf, ub=inf.copy())
        self.set_weights(weights)

    def set_weights(self, weights: Weights) -> None:
        m = self.vessel.m
        self.weights = weights
        self._power = PowerModel(self.vessel.k, weights.power_smoothing)
        # Only unidirectional thrusters (u_min >= 0) have a side to turn towards; see build().
        self._u_floor = np.where(self.vessel.u_min >= 0.0, weights.power_smoothing, -np.inf)
        self._u_floor_on = bool(np.isfinite(self._u_floor).any())
        self._two_omega = 2.0 * np.asarray(weights.omega, dtype=float)
        # The azimuth and slack variables' scaling is constant: their curvatures 2 Omega and 2 Q are.
        self._s[m : 2 * m] = 1.0 / np.sqrt(self._two_omega)
        self._s[2 * m :] = 1.0 / np.sqrt(2.0 * np.asarray(weights.Q, dtype=float))
        self._a[:, 2 * m :] = np.diag(self._s[2 * m :])

    @property
    def scaling(self) -> Array:
        """S in x = S x~ for the problem last built."""
        return self._s

    def build(
        self, tau: Array, lin: Linearisation, z_k: Array, alpha_prev: Array, bounds: SampleBounds
    ) -> QPProblem:
        """The scaled QP at (u_k, alpha_k) = z_k (lin is evaluated at alpha_k)."""
        v, w, m = self.vessel, self.weights, self.vessel.m
        p = self._problem
        s, f, a = self._s, p.f, self._a
        u_k = z_k[:m]
        s_u, s_a, s_z = s[:m], s[m : 2 * m], s[: 2 * m]
        grad_u, s_u[:] = self._power.gradient_and_scale(u_k)
        f[:m] = grad_u * s_u
        pen = penalty_gradient(v, w, lin, bounds) if w.rho else 0.0
        f[m : 2 * m] = (self._two_omega * (lin.alpha - alpha_prev) + pen) * s_a
        a[:, :m] = lin.b * s_u
        # d(B u)/d(alpha), constraint (9), with idle thrusters linearised at a small virtual thrust (see
        # the module docstring): at u = 0 the exact column is zero and an idle azimuth would never turn.
        u_lin = np.maximum(u_k, self._u_floor) if self._u_floor_on else u_k
        a[:, m : 2 * m] = lin.db * (u_lin * s_a)
        p.b_eq = tau - lin.b @ u_k
        p.lb[: 2 * m] = (bounds.lo - z_k) / s_z
        p.ub[: 2 * m] = (bounds.hi - z_k) / s_z
        return p

    def __call__(
        self, tau: Array, lin: Linearisation, z_k: Array, alpha_prev: Array, bounds: SampleBounds
    ) -> StepResult:
        """Build, solve, recover. On a failed solve it returns the linearisation point (inside bounds)."""
        sol = self.backend.solve(self.build(tau, lin, z_k, alpha_prev, bounds))
        n = z_k.size
        z = z_k + sol.x[:n] * self._s[:n] if sol.ok else z_k
        # The one place every limit is enforced: whatever the solver's tolerance, the result is inside.
        return StepResult(z=np.minimum(np.maximum(z, bounds.lo), bounds.hi), qp=sol)
