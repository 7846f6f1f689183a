"""Smoke test of the Linux SocketCAN stack on vcan0: python-can and can-utils.

Needs a kernel with vcan. On a host without it, run through the VM helper::

    python tests/vcan_vm.py -- python -m pytest -m vcan

In CI (env CI set) a missing vcan0 is a failure, not a skip, so the CAN path can
never silently go untested.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import time
import types
from pathlib import Path
from typing import NoReturn

import can
import pytest

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
HINT = "run it through `python tests/vcan_vm.py -- python -m pytest -m vcan`"


def _load_vcan_vm() -> types.ModuleType:
    path = Path(__file__).with_name("vcan_vm.py")
    spec = importlib.util.spec_from_file_location("thrustalloc_tests_vcan_vm", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


_vcan_vm = _load_vcan_vm()


def vcan_ready(channel: str) -> bool:
    return bool(_vcan_vm.vcan_ready(channel))


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _unavailable(msg: str) -> NoReturn:
    if _in_ci():
        pytest.fail(f"{msg} (CI is set, so this is a failure; {HINT})", pytrace=False)
    pytest.skip(f"{msg}; {HINT}")


def require_vcan0() -> str:
    """vcan0, or skip (fail when CI is set) with a hint how to run this test."""
    if not vcan_ready(CHANNEL):
        in_vm = os.environ.get("THRUSTALLOC_IN_VCAN_VM") == "1"
        _unavailable(f"{CHANNEL} is not available (no up vcan interface{' even in the VM' if in_vm else ''})")
    return CHANNEL


def require_can_utils() -> str:
    channel = require_vcan0()
    if not (shutil.which("cansend") and shutil.which("candump")):
        _unavailable("can-utils (cansend/candump) not installed: apt-get install can-utils")
    return channel


def test_python_can_round_trip() -> None:
    channel = require_vcan0()
    with (
        can.Bus(interface="socketcan", channel=channel) as a,
        can.Bus(interface="socketcan", channel=channel) as b,
    ):
        _round_trip(a, b)


def _round_trip(a: can.BusABC, b: can.BusABC) -> None:
    sent = [
        can.Message(arbitration_id=0x123, data=bytes([1, 2, 3, 4]), is_extended_id=False),
        can.Message(arbitration_id=0x18FF50E5, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
    ]
    for msg in sent:
        a.send(msg)
        got = b.recv(timeout=2.0)
        assert got is not None, f"no frame received for {msg}"
        assert got.arbitration_id == msg.arbitration_id
        assert got.is_extended_id == msg.is_extended_id
        assert bytes(got.data) == bytes(msg.data)
        assert got.channel == CHANNEL
    # and the other direction
    b.send(can.Message(arbitration_id=0x321, data=b"\xca\xfe", is_extended_id=False))
    back = a.recv(timeout=2.0)
    assert back is not None and back.arbitration_id == 0x321 and bytes(back.data) == b"\xca\xfe"


def test_can_utils_interop() -> None:
    channel = require_can_utils()
    # cansend -> python-can
    with can.Bus(interface="socketcan", channel=channel) as bus:
        subprocess.run(["cansend", channel, "1ABCDE0F#DEADBEEF"], check=True, timeout=10)
        got = bus.recv(timeout=2.0)
        assert got is not None, "python-can did not receive the frame sent by cansend"
        assert got.is_extended_id and got.arbitration_id == 0x1ABCDE0F
        assert bytes(got.data) == bytes.fromhex("DEADBEEF")

        # python-can -> candump. candump must have bound its socket before the frame
        # is sent, so keep sending until it has captured one (-n 1) and exited.
        dump = subprocess.Popen(
            ["candump", "-L", "-n", "1", channel], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            deadline = time.monotonic() + 10.0
            while dump.poll() is None and time.monotonic() < deadline:
                bus.send(can.Message(arbitration_id=0x456, data=b"\x11\x22\x33", is_extended_id=False))
                time.sleep(0.1)
            out, err = dump.communicate(timeout=5)
        finally:
            if dump.poll() is None:
                dump.kill()
                dump.wait()
    assert dump.returncode == 0, f"candump failed: {err}"
    # -L log format: "(1700000000.123456) vcan0 456#112233"
    assert re.search(rf"\) {channel} 456#112233\s*$", out.strip()), out
