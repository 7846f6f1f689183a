"""The other side of the gateway: a DP controller sending tau and thrusters sending feedback, reading back
setpoints and status. Used by the tests and the benchmark; real frames on a real python-can bus."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np
from numpy.typing import NDArray

from .codec import Codec

StatusPred = Callable[[dict[str, float]], bool]


@dataclass
class Snapshot:
    """The newest decoded frame of every gateway message, with receipt times."""

    setpoints: dict[int, dict[str, float]] = field(default_factory=dict)  # thruster index (0-based) -> values
    status: dict[str, float] = field(default_factory=dict)
    diag: dict[str, float] = field(default_factory=dict)
    slack: dict[str, float] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)
    setpoint_time: dict[int, float] = field(default_factory=dict)
    status_count: int = 0
    bad_crc: int = 0


class Peer:
    def __init__(self, bus: can.BusABC, codec: Codec) -> None:
        self.bus = bus
        self.codec = codec
        self.tau_counter = 0
        self.fb_counter = [0] * codec.m
        self.snap = Snapshot()
        self._sp_index = {sp.frame_id: i for i, sp in enumerate(codec.setpoints)}

    # --- DP controller / thrusters -------------------------------------------------------------------
    def tau_frame(self, x: float, y: float, n: float, counter: int | None = None) -> can.Message:
        c = self.tau_counter if counter is None else counter
        if counter is None:
            self.tau_counter = (self.tau_counter + 1) & 0xF
        data = self.codec.tau.encode({"X": x, "Y": y, "N": n}, c)
        return can.Message(arbitration_id=self.codec.tau.frame_id, data=data, is_extended_id=False)

    def send_tau(self, x: float, y: float, n: float) -> float:
        self.bus.send(self.tau_frame(x, y, n))
        return time.time()

    def send_feedback(self, i: int, fault: bool) -> None:
        fb = self.codec.feedback[i]
        data = fb.encode({"Fault": 1 if fault else 0, "ThrustActual": 0.0, "AzimuthActual": 0.0}, self.fb_counter[i])
        self.fb_counter[i] = (self.fb_counter[i] + 1) & 0xF
        self.bus.send(can.Message(arbitration_id=fb.frame_id, data=data, is_extended_id=False))

    # --- reading back ----------------------------------------------------------------------------------
    def absorb(self, msg: can.Message) -> str | None:
        """Decode one gateway frame into the snapshot; its message name, or None if not ours."""
        fid = msg.arbitration_id
        if msg.is_error_frame or fid not in self.codec.tx_ids:
            return None
        name, vals, ok = self.codec.decode_any(fid, bytes(msg.data))
        if not ok:
            self.snap.bad_crc += 1
            return name
        s = self.snap
        if fid in self._sp_index:
            i = self._sp_index[fid]
            s.setpoints[i] = vals
            s.setpoint_time[i] = float(msg.timestamp)
        elif fid == self.codec.status.frame_id:
            s.status = vals
            s.status_count += 1
        elif fid == self.codec.diag.frame_id:
            s.diag = vals
        elif fid == self.codec.slack.frame_id:
            s.slack = vals
        elif fid == self.codec.timing.frame_id:
            s.timing = vals
        return name

    def pump(self, duration: float) -> None:
        """Read frames for `duration` seconds."""
        end = time.monotonic() + duration
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is not None:
                self.absorb(msg)

    def wait_status(self, timeout: float, pred: Callable[[dict[str, float]], bool] | None = None) -> dict[str, float]:
        """Wait for the next GatewayStatus frame (for which pred(status) is true, if given)."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            is_status = msg is not None and self.absorb(msg) == "GatewayStatus"
            if is_status and (pred is None or pred(self.snap.status)):
                return self.snap.status
        raise TimeoutError(f"no matching GatewayStatus within {timeout} s (last: {self.snap.status})")

    def thrusts_azimuths(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        m = self.codec.m
        u = np.array([self.snap.setpoints[i]["Thrust"] for i in range(m)])
        a = np.array([self.snap.setpoints[i]["Azimuth"] for i in range(m)])
        return u, a


def achieved_tau(
    u: NDArray[np.float64], alpha: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64]
) -> NDArray[np.float64]:
    """B(alpha) u of decoded setpoints: what the thrusters will produce."""
    from thrustalloc.effectiveness import effectiveness

    return np.asarray(effectiveness(alpha, x, y) @ u, dtype=float)


def quantisation_bound(
    codec: Codec, u: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Worst-case |B(alpha) u| error per axis from rounding thrust and azimuth to the DBC's resolution."""
    du = np.array([sp.resolution("Thrust") for sp in codec.setpoints]) / 2
    da = np.array([sp.resolution("Azimuth") for sp in codec.setpoints]) / 2
    arm = np.hypot(x, y)
    force = du + np.abs(u) * da  # |d(u e(alpha))| <= du + |u| da
    return np.array([force.sum(), force.sum(), float((arm * force).sum())])
