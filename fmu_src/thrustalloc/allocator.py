"""The allocator: per-sample state, command validation, faults and limits around the SQP step.

    alloc = Allocator(load_vessel())
    result = alloc.step(tau=np.array([X, Y, N]), faults=np.zeros(m, bool))

It knows nothing of FMI or CAN. Bad commands never raise and never produce NaN or out-of-limit output:
they are flagged in `Allocation.status` and the last accepted command is used instead.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from .cost import power
from .qp import DEFAULT_BACKEND, make_backend
from .sqp import Linearisation, SampleBounds, sqp_step
from .vessel import Vessel, Weights

Array = NDArray[np.float64]

# Commands beyond this multiple of what the thrusters can ever produce are clamped (and flagged):
# the slack absorbs any unattainable command, but 1e300 squared would overflow the criterion.
TAU_CLAMP_FACTOR = 10.0
# Slack above this fraction of the attainable range counts as "command not attained".
SATURATION_FRACTION = 1e-3


class Status(enum.IntFlag):
    OK = 0
    SATURATED = 1  # commanded tau not attained (slack non-negligible)
    INPUT_CLAMPED = 2  # |tau| absurdly large, clamped
    INPUT_REJECTED = 4  # tau not finite: last accepted command used
    SOLVER_FALLBACK = 8  # QP failed: previous azimuths held, thrust kept within limits
    ALL_FAULTED = 16  # no healthy thruster


@dataclass
class Allocation:
    u: Array  # N
    alpha: Array  # rad
    tau: Array  # achieved B(alpha) u (nonlinear)
    slack: Array  # commanded (as used) - achieved
    power: float  # sum k |u|^{3/2}
    det_bbt: float  # det(B B^T)
    status: Status
    solver_status: str
    iterations: int  # QP iterations summed over SQP iterations


@dataclass
class AllocatorState:
    """Everything that changes a later step: previous azimuths and thrusts, last accepted command."""

    alpha: Array
    u: Array
    tau: Array

    def copy(self) -> AllocatorState:
        return AllocatorState(self.alpha.copy(), self.u.copy(), self.tau.copy())

    def to_bytes(self) -> bytes:
        m = self.alpha.size
        return struct.pack("<4sI", b"TAS1", m) + np.concatenate([self.alpha, self.u, self.tau]).astype("<f8").tobytes()

    @classmethod
    def from_bytes(cls, data: bytes) -> AllocatorState:
        magic, m = struct.unpack_from("<4sI", data)
        if magic != b"TAS1" or len(data) != 8 + 8 * (2 * m + 3):
            raise ValueError("not a thrust-allocator state")
        v = np.frombuffer(data, dtype="<f8", offset=8).astype(float)
        return cls(v[:m].copy(), v[m : 2 * m].copy(), v[2 * m :].copy())


class Allocator:
    def __init__(
        self,
        vessel: Vessel,
        backend: str = DEFAULT_BACKEND,
        weights: Weights | None = None,
        sqp_iterations: int = 1,
    ) -> None:
        if sqp_iterations < 1:
            raise ValueError("sqp_iterations must be >= 1")
        self.vessel = vessel
        self.weights = weights or vessel.weights
        self.backend_name = backend
        self.backend = make_backend(backend)
        self.sqp_iterations = sqp_iterations
        self._tau_bound = vessel.tau_bound
        self._tau_limit = TAU_CLAMP_FACTOR * self._tau_bound
        self.reset()

    # --- state -----------------------------------------------------------------------------------------
    def reset(self, alpha: Array | None = None, u: Array | None = None) -> None:
        v = self.vessel
        a = v.alpha_init.copy() if alpha is None else np.clip(np.asarray(alpha, float), v.alpha_min, v.alpha_max)
        uu = v.u_init.copy() if u is None else np.clip(np.asarray(u, float), v.u_min, v.u_max)
        self._set(AllocatorState(a, uu, np.zeros(3)))

    def _set(self, state: AllocatorState) -> None:
        self.state = state
        # Derived from state.alpha alone, so restoring a state restores it bit for bit.
        self._lin = Linearisation.at(self.vessel, state.alpha)

    def get_state(self) -> AllocatorState:
        return self.state.copy()

    def set_state(self, state: AllocatorState) -> None:
        if state.alpha.shape != (self.vessel.m,) or state.u.shape != (self.vessel.m,):
            raise ValueError(f"state is for {state.alpha.size} thrusters, vessel has {self.vessel.m}")
        self._set(state.copy())

    def set_weights(self, **changes: float | tuple[float, ...]) -> None:
        self.weights = replace(self.weights, **changes)  # type: ignore[arg-type]

    # --- one sample ------------------------------------------------------------------------------------
    def sample_bounds(self, faults: NDArray[np.bool_], dt: float) -> SampleBounds:
        """Thrust, sector and rate limits for this sample, intersected; faulted thrusters pinned."""
        v, st = self.vessel, self.state
        u_lo = np.maximum(v.u_min, st.u - v.thrust_rate_max * dt)
        u_hi = np.minimum(v.u_max, st.u + v.thrust_rate_max * dt)
        a_lo = np.maximum(v.alpha_min, st.alpha - v.rate_max * dt)
        a_hi = np.minimum(v.alpha_max, st.alpha + v.rate_max * dt)
        # Magnitude limits take precedence over thrust-rate limits when both cannot hold (a recovered
        # thruster whose u_min > 0 restarts at u_min).
        empty = u_lo > u_hi
        u_lo[empty] = u_hi[empty] = np.clip(st.u[empty], v.u_min[empty], v.u_max[empty])
        # A faulted thruster gives no thrust at once (overriding the thrust-rate limit), azimuth held.
        u_lo[faults] = u_hi[faults] = 0.0
        a_lo[faults] = a_hi[faults] = st.alpha[faults]
        return SampleBounds(u_lo, u_hi, a_lo, a_hi)

    def step(self, tau: Array, faults: Array | None = None, dt: float | None = None) -> Allocation:
        v = self.vessel
        dt = v.sample_time if dt is None else float(dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"step size must be finite and > 0, got {dt}")
        f = np.zeros(v.m, dtype=bool) if faults is None else np.asarray(faults, dtype=bool).reshape(v.m)
        status = Status.OK
        tau = np.array(tau, dtype=float).reshape(3)
        if not (math.isfinite(tau[0]) and math.isfinite(tau[1]) and math.isfinite(tau[2])):
            status |= Status.INPUT_REJECTED
            tau = self.state.tau.copy()
        limit = self._tau_limit
        if np.any(np.abs(tau) > limit):
            status |= Status.INPUT_CLAMPED
            tau = np.clip(tau, -limit, limit)
        if f.all():
            status |= Status.ALL_FAULTED

        bounds = self.sample_bounds(f, dt)
        alpha_prev = alpha_k = self.state.alpha
        lin = self._lin  # at alpha_prev, computed when the previous sample finished
        u_k = np.clip(self.state.u, bounds.u_lo, bounds.u_hi)
        iterations = 0
        solver_status = "not_run"
        for it in range(self.sqp_iterations):
            if it > 0:
                lin = Linearisation.at(v, alpha_k)
            res = sqp_step(v, self.weights, self.backend, tau, lin, u_k, alpha_prev, bounds)
            iterations += res.qp.iterations
            solver_status = res.qp.status
            if not res.qp.ok:
                status |= Status.SOLVER_FALLBACK
                break
            converged = float(np.abs(res.alpha - alpha_k).max()) < 1e-12 and float(
                np.abs(res.u - u_k).max()
            ) < 1e-9 * float(self._tau_bound[0])
            alpha_k, u_k = res.alpha, res.u
            if converged:
                break

        lin = Linearisation.at(v, alpha_k)
        achieved = lin.b @ u_k
        slack = tau - achieved
        if np.any(np.abs(slack) > SATURATION_FRACTION * self._tau_bound):
            status |= Status.SATURATED
        self.state = AllocatorState(lin.alpha, u_k, tau)
        self._lin = lin
        return Allocation(
            u=u_k.copy(),
            alpha=lin.alpha.copy(),
            tau=achieved,
            slack=slack,
            power=power(u_k, v.k),
            det_bbt=lin.det,
            status=status,
            solver_status=solver_status,
            iterations=iterations,
        )
