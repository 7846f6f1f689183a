"""The gateway on python-can's udp_multicast, inside a network namespace of its own (netns.py): the
datagrams stay on this machine. Each test re-runs itself under `unshare -n` and asserts there."""

from __future__ import annotations

import socket
import sys
import threading
from collections.abc import Callable
from typing import Any

import can
import pytest

from thrustalloc.vessel import load_vessel
from thrustalloc_gateway import netns
from thrustalloc_gateway.bus import BusLink
from thrustalloc_gateway.codec import Codec
from thrustalloc_gateway.config import DEFAULT_DBC, GatewayConfig
from thrustalloc_gateway.dbc import GatewayState
from thrustalloc_gateway.gateway import Gateway, make_limits
from thrustalloc_gateway.simulated_nodes import SimulatedNodes
from thrustalloc_gateway.stepper import LibraryStepper

GROUP, PORT = "239.74.163.9", 43117


def in_netns(test: Callable[[], None]) -> Callable[[], None]:
    """Run the test's body inside a private network namespace (re-running pytest on it there)."""

    def wrapper() -> None:
        if netns.in_private_netns():
            test()
            return
        why = netns.probe()
        if why is not None:
            pytest.skip(f"no private network namespace here: {why}")
        node = f"{__file__}::{test.__name__}"
        res = netns.run_in_private_netns([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", node],
                                         capture_output=True)
        out = res.stdout.decode(errors="replace")
        assert res.returncode == 0, out[-4000:]
        assert " passed" in out and "skipped" not in out, out[-2000:]

    wrapper.__name__ = test.__name__
    wrapper.__doc__ = test.__doc__
    return wrapper


@in_netns
def test_an_undecodable_datagram_is_a_rejected_frame_not_a_bus_failure() -> None:
    """One datagram python-can cannot unpack used to close and reopen the bus (~0.2 s without setpoints):
    it is counted as a rejected frame, and the cycles go on."""
    v = load_vessel()
    st = LibraryStepper(v, 0.05)
    codec = Codec.load(DEFAULT_DBC, st.m)
    cfg: dict[str, Any] = {"interface": "udp_multicast", "channel": GROUP, "port": PORT}
    gw = Gateway(GatewayConfig(engine="library", feedback_startup_timeout=0.0), st, codec, make_limits(st, codec),
                 BusLink(cfg), 0.05)
    bus = can.Bus(**cfg)
    th = threading.Thread(target=gw.run, daemon=True)
    th.start()
    try:
        peer = SimulatedNodes(bus, Codec.load(DEFAULT_DBC, st.m))
        peer.wait_status(5.0)
        for _ in range(4):
            peer.send_tau(50000.0, 0.0, 0.0)
            peer.pump(0.05)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"\x00not a python-can datagram", (GROUP, PORT))
        n0 = peer.snap.status_count
        for _ in range(40):  # five cycles after the datagram (six tau periods, unloaded; more on a loaded machine)
            peer.send_tau(50000.0, 0.0, 0.0)
            peer.pump(0.05)
            if peer.snap.status_count - n0 >= 5:
                break
        assert gw.stats.rejected["undecodable"] == 1
        assert gw.stats.bus_failures == 0 and gw.stats.bus_recoveries == 0
        assert peer.snap.status_count - n0 >= 5 and peer.snap.status["State"] == GatewayState.RUNNING
    finally:
        gw.stop()
        th.join(5.0)
        bus.shutdown()


@in_netns
def test_the_namespace_has_only_the_loopback() -> None:
    """What the benchmark relies on: inside, nothing but lo, so multicast cannot leave the machine."""
    assert [name for _, name in socket.if_nameindex()] == ["lo"]
