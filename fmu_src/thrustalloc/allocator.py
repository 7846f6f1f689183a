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
from numpy.typing import ArrayLike, NDArray

from .cost import power
from .qp import DEFAULT_BACKEND, make_backend
from .sqp import Linearisation, SampleBounds, SqpStep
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
        values = np.concatenate([self.alpha, self.u, self.tau]).astype("<f8")
        return struct.pack("<4sI", b"TAS1", self.alpha.size) + values.tobytes()

    @classmethod
    def from_bytes(cls, data: bytes) -> AllocatorState:
        if len(data) < 8:
            raise ValueError(f"not a thrust-allocator state: {len(data)} bytes")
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
        self.vessel = v = vessel
        self.backend_name = backend
        self.backend = make_backend(backend)
        self._sqp = SqpStep(vessel, weights or vessel.weights, self.backend)
        self.sqp_iterations = sqp_iterations
        m = v.m
        # z = (u, alpha): one vector for limits, rates and the recovery, so each is one operation.
        self._z_min = np.concatenate([v.u_min, v.alpha_min])
        self._z_max = np.concatenate([v.u_max, v.alpha_max])
        self._z_rate = np.concatenate([v.thrust_rate_max, v.rate_max])
        self._thrust_rate_limited = bool(np.isfinite(v.thrust_rate_max).any())
        self._rate_dt: tuple[float, Array] = (-1.0, self._z_rate)
        tau_bound = v.tau_bound
        self._tau_limit = (TAU_CLAMP_FACTOR * tau_bound).tolist()
        self._saturation = (SATURATION_FRACTION * tau_bound).tolist()
        self._m = m
        self.reset()

    # --- state -----------------------------------------------------------------------------------------
    def reset(self, alpha: ArrayLike | None = None, u: ArrayLike | None = None) -> None:
        v = self.vessel
        a = v.alpha_init if alpha is None else np.asarray(alpha, float)
        uu = v.u_init if u is None else np.asarray(u, float)
        self._set(np.minimum(np.maximum(np.concatenate([uu, a]), self._z_min), self._z_max), np.zeros(3))

    def _set(self, z: Array, tau: Array) -> None:
        self._z = z
        self._tau = tau
        # Derived from alpha alone, so restoring a state restores it bit for bit.
        self._lin = Linearisation.at(self._sqp.columns, z[self._m :])

    @property
    def state(self) -> AllocatorState:
        m = self._m
        return AllocatorState(self._z[m:].copy(), self._z[:m].copy(), self._tau.copy())

    def get_state(self) -> AllocatorState:
        return self.state

    def set_state(self, state: AllocatorState) -> None:
        m = self._m
        if state.alpha.shape != (m,) or state.u.shape != (m,) or state.tau.shape != (3,):
            raise ValueError(f"state is for {state.alpha.size} thrusters, vessel has {m}")
        self._set(np.concatenate([state.u, state.alpha]).astype(float), state.tau.astype(float))

    @property
    def weights(self) -> Weights:
        return self._sqp.weights

    @weights.setter
    def weights(self, weights: Weights) -> None:
        if len(weights.omega) != self._m:
            raise ValueError(f"omega needs {self._m} entries, got {len(weights.omega)}")
        self._sqp.set_weights(weights)

    def set_weights(self, **changes: float | tuple[float, ...]) -> None:
        self.weights = replace(self.weights, **changes)  # type: ignore[arg-type]

    # --- one sample ------------------------------------------------------------------------------------
    def sample_bounds(self, faults: NDArray[np.bool_] | None, dt: float) -> SampleBounds:
        """Thrust, sector and rate limits for this sample, intersected; faulted thrusters pinned."""
        if self._rate_dt[0] != dt:
            self._rate_dt = (dt, self._z_rate * dt)
        z, rate, m = self._z, self._rate_dt[1], self._m
        lo = np.maximum(self._z_min, z - rate)
        hi = np.minimum(self._z_max, z + rate)
        if self._thrust_rate_limited:
            # Magnitude limits take precedence over thrust-rate limits when both cannot hold (a recovered
            # thruster whose u_min > 0 restarts at u_min).
            empty = np.flatnonzero(lo[:m] > hi[:m])
            lo[empty] = hi[empty] = np.minimum(np.maximum(z[empty], self._z_min[empty]), self._z_max[empty])
        if faults is not None and np.count_nonzero(faults):
            # A faulted thruster gives no thrust at once (overriding the thrust-rate limit), azimuth held.
            idx = np.flatnonzero(faults)
            lo[idx] = hi[idx] = 0.0
            lo[idx + m] = hi[idx + m] = z[idx + m]
        return SampleBounds(lo, hi)

    def step(self, tau: ArrayLike, faults: ArrayLike | None = None, dt: float | None = None) -> Allocation:
        v, m = self.vessel, self._m
        dt = v.sample_time if dt is None else float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"step size must be finite and > 0, got {dt}")
        f = None if faults is None else np.asarray(faults, dtype=bool).reshape(m)
        status = Status.OK
        t = np.array(tau, dtype=float).reshape(3)
        tx, ty, tn = t.tolist()
        if not (math.isfinite(tx) and math.isfinite(ty) and math.isfinite(tn)):
            status |= Status.INPUT_REJECTED
            t = self._tau.copy()
            tx, ty, tn = t.tolist()
        lx, ly, ln = self._tau_limit
        if abs(tx) > lx or abs(ty) > ly or abs(tn) > ln:
            status |= Status.INPUT_CLAMPED
            t = np.array([min(max(tx, -lx), lx), min(max(ty, -ly), ly), min(max(tn, -ln), ln)])
        if f is not None and np.count_nonzero(f) == m:
            status |= Status.ALL_FAULTED

        bounds = self.sample_bounds(f, dt)
        alpha_prev = self._z[m:]
        lin = self._lin  # at alpha_prev, computed when the previous sample finished
        z_k = np.minimum(np.maximum(self._z, bounds.lo), bounds.hi)
        iterations = 0
        solver_status = "not_run"
        for it in range(self.sqp_iterations):
            if it > 0:
                lin = Linearisation.at(self._sqp.columns, z_k[m:])
            res = self._sqp(t, lin, z_k, alpha_prev, bounds)
            iterations += res.qp.iterations
            solver_status = res.qp.status
            if not res.qp.ok:
                status |= Status.SOLVER_FALLBACK
                break
            moved = self.sqp_iterations > 1 and float(np.abs(res.z - z_k).max())
            z_k = res.z
            if self.sqp_iterations > 1 and moved < 1e-12 * float(self._z_max.max()):
                break

        u, alpha = z_k[:m], z_k[m:]
        lin = Linearisation.at(self._sqp.columns, alpha)
        achieved = lin.b @ u
        slack = t - achieved
        sx, sy, sn = slack.tolist()
        lx, ly, ln = self._saturation
        if abs(sx) > lx or abs(sy) > ly or abs(sn) > ln:
            status |= Status.SATURATED
        self._z, self._tau, self._lin = z_k, t, lin
        return Allocation(
            u=u.copy(),
            alpha=alpha.copy(),
            tau=achieved,
            slack=slack,
            power=power(u, v.k),
            det_bbt=lin.det,
            status=status,
            solver_status=solver_status,
            iterations=iterations,
        )
