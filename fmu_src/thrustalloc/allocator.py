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

from .qp import DEFAULT_BACKEND, QPProblem, make_backend
from .sqp import SampleBounds, SqpStep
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


_SATURATED, _CLAMPED, _REJECTED = int(Status.SATURATED), int(Status.INPUT_CLAMPED), int(Status.INPUT_REJECTED)
_FALLBACK, _ALL_FAULTED = int(Status.SOLVER_FALLBACK), int(Status.ALL_FAULTED)
_STATUS = [Status(i) for i in range(32)]  # every combination, looked up rather than constructed


@dataclass(slots=True)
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


@dataclass(slots=True)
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
        self._sqp = SqpStep(vessel, check_weights(weights or vessel.weights, vessel.m), self.backend)
        self.sqp_iterations = sqp_iterations
        self._m = v.m
        # z = (u, alpha) as one list of floats: limits, rates and the recovery act on it element-wise.
        self._z_min = np.concatenate([v.u_min, v.alpha_min]).tolist()
        self._z_max = np.concatenate([v.u_max, v.alpha_max]).tolist()
        self._z_rate = np.concatenate([v.thrust_rate_max, v.rate_max]).tolist()
        self._thrust_rate_limited = bool(np.isfinite(v.thrust_rate_max).any())
        self._rate_dt: tuple[float, list[float]] = (-1.0, self._z_rate)
        self._k = v.k.tolist()
        tau_bound = v.tau_bound
        self._tau_limit = (TAU_CLAMP_FACTOR * tau_bound).tolist()
        self._saturation = (SATURATION_FRACTION * tau_bound).tolist()
        self.reset()

    # --- state -----------------------------------------------------------------------------------------
    def reset(self, alpha: ArrayLike | None = None, u: ArrayLike | None = None) -> None:
        v = self.vessel
        a = v.alpha_init if alpha is None else np.asarray(alpha, float).reshape(v.m)
        uu = v.u_init if u is None else np.asarray(u, float).reshape(v.m)
        z = np.minimum(np.maximum(np.concatenate([uu, a]), self._z_min), self._z_max)
        self._set(z.tolist(), [0.0, 0.0, 0.0])

    def _set(self, z: list[float], tau: list[float]) -> None:
        self._z = z
        self._tau = tau
        # Derived from alpha alone, so restoring a state restores it bit for bit.
        self._lin = self._sqp.layout.linearise(z[self._m :])

    @property
    def state(self) -> AllocatorState:
        m = self._m
        return AllocatorState(np.array(self._z[m:]), np.array(self._z[:m]), np.array(self._tau))

    def get_state(self) -> AllocatorState:
        return self.state

    def set_state(self, state: AllocatorState) -> None:
        m = self._m
        if state.alpha.shape != (m,) or state.u.shape != (m,) or state.tau.shape != (3,):
            raise ValueError(f"state is for {state.alpha.size} thrusters, vessel has {m}")
        v = self.vessel
        for name, value, lo, hi in (("alpha", state.alpha, v.alpha_min, v.alpha_max), ("u", state.u, v.u_min, v.u_max)):
            # A faulted thruster may sit at u = 0 outside [u_min, u_max]; anything else is not a state of ours.
            ok = np.isfinite(value) & (((value >= lo - 1e-9) & (value <= hi + 1e-9)) | ((value == 0) & (name == "u")))
            if not ok.all():
                raise ValueError(f"state.{name}[{int(np.argmin(ok))}] = {value[np.argmin(ok)]} is outside its limits")
        if not np.isfinite(state.tau).all():
            raise ValueError("state.tau is not finite")
        self._set(np.concatenate([state.u, state.alpha]).astype(float).tolist(), state.tau.astype(float).tolist())

    @property
    def weights(self) -> Weights:
        return self._sqp.weights

    @weights.setter
    def weights(self, weights: Weights) -> None:
        self._sqp.set_weights(check_weights(weights, self._m))

    def set_weights(self, **changes: float | tuple[float, ...]) -> None:
        self.weights = replace(self.weights, **changes)  # type: ignore[arg-type]

    # --- one sample ------------------------------------------------------------------------------------
    def _bounds(self, faults: list[bool] | None, dt: float) -> SampleBounds:
        """Thrust, sector and rate limits for this sample, intersected; faulted thrusters pinned."""
        if self._rate_dt[0] != dt:
            self._rate_dt = (dt, [r * dt for r in self._z_rate])
        z, rate, m = self._z, self._rate_dt[1], self._m
        lo = [zmin if zmin > zi - r else zi - r for zmin, zi, r in zip(self._z_min, z, rate, strict=False)]
        hi = [zmax if zmax < zi + r else zi + r for zmax, zi, r in zip(self._z_max, z, rate, strict=False)]
        # Is the previous z inside? The azimuths always are (in sector, and within one rate step of
        # themselves); a thrust may not be, e.g. 0 below u_min > 0 just after a fault cleared.
        inside = True
        for i in range(m):
            if not lo[i] <= z[i] <= hi[i]:
                inside = False
                break
        if self._thrust_rate_limited:
            for i in range(m):
                if lo[i] > hi[i]:
                    # Magnitude limits take precedence over thrust-rate limits when both cannot hold (a
                    # recovered thruster whose u_min > 0 restarts at u_min).
                    lo[i] = hi[i] = min(max(z[i], self._z_min[i]), self._z_max[i])
                    inside = False
        if faults is not None and any(faults):
            for i, faulted in enumerate(faults):
                if faulted:
                    # A faulted thruster gives no thrust at once (overriding the thrust-rate limit) and
                    # holds its azimuth.
                    lo[i] = hi[i] = 0.0
                    lo[m + i] = hi[m + i] = z[m + i]
            inside = False
        return SampleBounds(lo, hi, inside)

    def _command(self, tau: ArrayLike) -> tuple[list[float], int]:
        """The command this sample acts on: non-finite rejected (last accepted kept), absurd clamped."""
        status = 0  # Status bits as a plain int on the hot path (IntFlag arithmetic costs ~1 us a step)
        arr = tau if isinstance(tau, np.ndarray) and tau.dtype == np.float64 else np.asarray(tau, float)
        t = arr.reshape(3).tolist()
        isfinite = math.isfinite
        if not (isfinite(t[0]) and isfinite(t[1]) and isfinite(t[2])):
            status |= _REJECTED
            t = list(self._tau)
        lx, ly, ln = self._tau_limit
        if abs(t[0]) > lx or abs(t[1]) > ly or abs(t[2]) > ln:
            status |= _CLAMPED
            t = [min(max(x, -lim), lim) for x, lim in zip(t, self._tau_limit, strict=False)]
        return t, status

    def qp(self, tau: ArrayLike, faults: ArrayLike | None = None, dt: float | None = None) -> tuple[QPProblem, Array]:
        """The (scaled) QP the next step would solve first, and its scaling: for tests and benchmarks."""
        t, _ = self._command(tau)
        f = None if faults is None else np.asarray(faults, dtype=bool).reshape(self._m).tolist()
        bounds = self._bounds(f, self.vessel.sample_time if dt is None else float(dt))
        z_k = self._z if bounds.contain_state else _clip(self._z, bounds)
        problem, scaling = self._sqp.build(t, self._lin, z_k, self._z[self._m :], bounds)
        return problem, np.array(scaling)

    def step(self, tau: ArrayLike, faults: ArrayLike | None = None, dt: float | None = None) -> Allocation:
        m = self._m
        dt = self.vessel.sample_time if dt is None else float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"step size must be finite and > 0, got {dt}")
        f = None if faults is None else np.asarray(faults, dtype=bool).reshape(m).tolist()
        t, status = self._command(tau)
        if f is not None and all(f):
            status |= _ALL_FAULTED

        bounds = self._bounds(f, dt)
        alpha_prev = self._z[m:]
        lin = self._lin  # at alpha_prev, computed when the previous sample finished
        z_k = self._z if bounds.contain_state else _clip(self._z, bounds)
        iterations = 0
        solver_status = "not_run"
        for it in range(self.sqp_iterations):
            if it > 0:
                lin = self._sqp.layout.linearise(z_k[m:])
            res = self._sqp(t, lin, z_k, alpha_prev, bounds)
            iterations += res.qp.iterations
            solver_status = res.qp.status
            if not res.qp.ok:
                status |= _FALLBACK
                break
            if self.sqp_iterations > 1:
                moved = max(abs(a - b) for a, b in zip(res.z, z_k, strict=False))
                z_k = res.z
                if moved < 1e-12 * max(self._z_max):
                    break
            else:
                z_k = res.z

        u, alpha = z_k[:m], z_k[m:]
        lin = self._sqp.layout.linearise(alpha)
        ax = ay = an = power = 0.0
        for (b0, b1, b2), ui, k in zip(lin.b, u, self._k, strict=False):
            ax += b0 * ui
            ay += b1 * ui
            an += b2 * ui
            au = abs(ui)
            power += k * au * math.sqrt(au)  # W = k |u|^{3/2}, as cost.power
        slack = [t[0] - ax, t[1] - ay, t[2] - an]
        lx, ly, ln = self._saturation
        if abs(slack[0]) > lx or abs(slack[1]) > ly or abs(slack[2]) > ln:
            status |= _SATURATED
        self._z, self._tau, self._lin = z_k, t, lin
        return Allocation(
            u=np.array(u),
            alpha=np.array(alpha),
            tau=np.array([ax, ay, an]),
            slack=np.array(slack),
            power=power,
            det_bbt=lin.det,
            status=_STATUS[status],
            solver_status=solver_status,
            iterations=iterations,
        )


def check_weights(w: Weights, m: int) -> Weights:
    """The weights of criterion (3) for m thrusters, or ValueError naming what is wrong."""
    if len(w.Q) != 3 or len(w.omega) != m:
        raise ValueError(f"weights need 3 Q and {m} omega entries, got {len(w.Q)} Q and {len(w.omega)} omega")
    for name, values, positive in (
        ("Q", w.Q, True), ("omega", w.omega, True), ("rho", (w.rho,), False),
        ("epsilon", (w.epsilon,), True), ("power_smoothing", (w.power_smoothing,), True),
    ):
        for x in values:
            if not (math.isfinite(x) and (x > 0 if positive else x >= 0)):
                raise ValueError(f"weights.{name} must be finite and {'> 0' if positive else '>= 0'}, got {x}")
    return w


def _clip(z: list[float], bounds: SampleBounds) -> list[float]:
    return [min(max(zi, lo), hi) for zi, lo, hi in zip(z, bounds.lo, bounds.hi, strict=True)]
