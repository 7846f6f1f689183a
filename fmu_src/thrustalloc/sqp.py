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
- The per-sample arithmetic is plain Python floats (see effectiveness.Layout); numpy arrays exist only
  at the backend's interface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .cost import PowerModel, singularity_slope
from .effectiveness import Layout, Linearisation, manipulability, manipulability_hessian
from .qp import QPBackend, QPProblem, QPSolution
from .vessel import Vessel, Weights

Array = NDArray[np.float64]

ESCAPE_LOOKAHEAD = math.radians(10.0)  # how far ahead the escape compares candidate directions


@dataclass(slots=True)
class SampleBounds:
    """Absolute bounds on z = (u, alpha) for one sample: limits, rates and faults already intersected."""

    lo: list[float]  # 2m
    hi: list[float]  # 2m
    contain_state: bool = False  # the previous sample's z is known to lie within [lo, hi]


@dataclass(slots=True)
class StepResult:
    z: list[float]  # (u, alpha), inside the sample's bounds
    qp: QPSolution


def penalty_gradient(
    vessel: Vessel, weights: Weights, lin: Linearisation, bounds: SampleBounds, escape: EscapeDirection | None = None
) -> list[float]:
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
        m = vessel.m
        a_lo, a_hi = np.array(bounds.lo[m:]), np.array(bounds.hi[m:])
        step = 0.5 * (a_hi - a_lo)
        if float(np.abs(grad) @ step) < 1e-12 * scale and np.any(step > 0):
            alpha = np.array(lin.alpha)
            direction = (escape or EscapeDirection(vessel))(alpha, step > 0)
            probe = np.clip(alpha + step * direction, a_lo, a_hi)
            det, g = manipulability(probe, vessel.x, vessel.y)
            grad = g.tolist()
    slope = singularity_slope(det, weights.rho, weights.epsilon)
    return [slope * gi for gi in grad]


class EscapeDirection:
    """Direction (max-norm 1) out of a singular point: see penalty_gradient.

    Candidates: every positive-curvature eigenvector with both signs and, because the top eigenvalue is
    often repeated (symmetric layouts) so LAPACK's basis of that plane is arbitrary, 24 directions
    around the plane of the top two eigenvectors. This costs milliseconds, so the last answer is kept:
    thrusters held at a singular configuration (e.g. parallel at the sector's edge by a saturating
    command) would otherwise pay it every sample.
    """

    def __init__(self, vessel: Vessel) -> None:
        self.vessel = vessel
        self._last: tuple[bytes, Array] | None = None

    def __call__(self, alpha: Array, movable: NDArray[np.bool_]) -> Array:
        key = alpha.tobytes() + movable.tobytes()
        if self._last is None or self._last[0] != key:
            self._last = (key, self._compute(alpha, movable))
        return self._last[1]

    def _compute(self, alpha: Array, movable: NDArray[np.bool_]) -> Array:
        vessel = self.vessel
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

    Everything that depends only on the vessel and the weights is computed once (set_weights).
    """

    def __init__(self, vessel: Vessel, weights: Weights, backend: QPBackend) -> None:
        self.vessel = vessel
        self.backend = backend
        self.layout = Layout(vessel.x, vessel.y)
        self._m = m = vessel.m
        self._n = 2 * m + 3
        ones = np.ones(2 * m + 3)
        ones.setflags(write=False)  # constant: backends may cache what they derive from it
        self._ones = ones
        self._unidirectional = (vessel.u_min >= 0.0).tolist()
        self._inf = [math.inf] * 3
        self._minus_inf = [-math.inf] * 3
        self._escape = EscapeDirection(vessel)
        self.set_weights(weights)

    def set_weights(self, weights: Weights) -> None:
        self.weights = w = weights
        self._power = PowerModel(self.vessel.k, w.power_smoothing)
        self._two_omega = [2.0 * o for o in w.omega]
        # The azimuth and slack variables' scaling is constant: their curvatures 2 Omega and 2 Q are.
        self._s_alpha = [1.0 / math.sqrt(2.0 * o) for o in w.omega]
        self._s_slack = [1.0 / math.sqrt(2.0 * q) for q in w.Q]
        # Virtual thrust for idle unidirectional thrusters in (9) (module docstring).
        self._u_floor = [w.power_smoothing if uni else -math.inf for uni in self._unidirectional]

    def build(
        self, tau: list[float], lin: Linearisation, z_k: list[float], alpha_prev: list[float], bounds: SampleBounds
    ) -> tuple[QPProblem, list[float]]:
        """The scaled QP at (u_k, alpha_k) = z_k (lin is evaluated at alpha_k), and its scaling S (x = S x~)."""
        m, w = self._m, self.weights
        u_k = z_k[:m]
        grad_u, s_u = self._power.gradient_and_scale(u_k)
        s_a, s_q = self._s_alpha, self._s_slack
        f = [g * s for g, s in zip(grad_u, s_u, strict=False)]
        pen = penalty_gradient(self.vessel, w, lin, bounds, self._escape) if w.rho else [0.0] * m
        f += [
            (tw * (a - ap) + p) * s
            for tw, a, ap, p, s in zip(self._two_omega, lin.alpha, alpha_prev, pen, s_a, strict=False)
        ]
        f += [0.0, 0.0, 0.0]
        # Rows of (9): B(alpha_k) du + d(B u)/d(alpha) dalpha + s = tau - B(alpha_k) u_k, with idle
        # unidirectional thrusters at their virtual thrust in the second block (module docstring).
        r0, r1, r2 = [], [], []
        d0, d1, d2 = [], [], []
        bu0 = bu1 = bu2 = 0.0
        for (b0, b1, b2), (e0, e1, e2), ui, su, fl, sa in zip(
            lin.b, lin.db, u_k, s_u, self._u_floor, s_a, strict=False
        ):
            r0.append(b0 * su)
            r1.append(b1 * su)
            r2.append(b2 * su)
            wa = (ui if ui > fl else fl) * sa
            d0.append(e0 * wa)
            d1.append(e1 * wa)
            d2.append(e2 * wa)
            bu0 += b0 * ui
            bu1 += b1 * ui
            bu2 += b2 * ui
        q0, q1, q2 = s_q
        rows = [r0 + d0 + [q0, 0.0, 0.0], r1 + d1 + [0.0, q1, 0.0], r2 + d2 + [0.0, 0.0, q2]]
        b_eq = [tau[0] - bu0, tau[1] - bu1, tau[2] - bu2]
        scaling = s_u + s_a + s_q
        lo_x = [(lo - z) / s for lo, z, s in zip(bounds.lo, z_k, scaling, strict=False)]
        hi_x = [(hi - z) / s for hi, z, s in zip(bounds.hi, z_k, scaling, strict=False)]
        lower, upper = np.array(lo_x + self._minus_inf + b_eq), np.array(hi_x + self._inf + b_eq)
        n = self._n
        problem = QPProblem(
            h=self._ones, f=np.array(f), a_eq=np.array(rows), b_eq=lower[n:], lb=lower[:n], ub=upper[:n],
            lower=lower, upper=upper,
        )
        return problem, scaling

    def __call__(
        self, tau: list[float], lin: Linearisation, z_k: list[float], alpha_prev: list[float], bounds: SampleBounds
    ) -> StepResult:
        """Build, solve, recover. On a failed solve it returns the linearisation point (inside bounds)."""
        problem, scaling = self.build(tau, lin, z_k, alpha_prev, bounds)
        sol = self.backend.solve(problem)
        z = [zi + xi * si for zi, xi, si in zip(z_k, sol.x.tolist(), scaling, strict=False)] if sol.ok else z_k
        # The one place every limit is enforced: whatever the solver's tolerance, the result is inside.
        z = [lo if zi < lo else hi if zi > hi else zi for zi, lo, hi in zip(z, bounds.lo, bounds.hi, strict=False)]
        return StepResult(z=z, qp=sol)
