"""The CAN bus the way python-can users configure it, and its lifecycle (open, fail, reopen with backoff).

Precedence, highest first: command line, environment (CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE,
CAN_CONFIG), python-can config file (--can-config, else ~/.canrc, ~/.can, /etc/can.conf), and finally
socketcan on vcan0.
"""

from __future__ import annotations

import errno
import logging
import time
from typing import Any

import can
from can.util import load_config, load_environment_config, load_file_config

log = logging.getLogger("thrustalloc_gateway")

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "vcan0"
# errno values of a transient send failure (transmit queue full: nobody acknowledging): count, carry on.
# Anything else (ENETDOWN, ENODEV, a closed socket...) means the link is broken: reopen it.
TRANSIENT_ERRNOS = {errno.ENOBUFS, errno.EAGAIN}


def resolve_bus_config(
    interface: str | None = None,
    channel: str | None = None,
    bitrate: int | None = None,
    config_file: str | None = None,
    context: str | None = None,
) -> dict[str, Any]:
    given: dict[str, Any] = {
        k: v for k, v in (("interface", interface), ("channel", channel), ("bitrate", bitrate)) if v is not None
    }
    merged = dict(given)
    # Same sources and order as can.util.load_config; done here so a missing interface falls back to our
    # default instead of raising.
    for src in (
        load_environment_config(context) if context else {},
        load_environment_config(),
        load_file_config(config_file, context) if context else {},
        load_file_config(config_file),
    ):
        for k, v in src.items():
            merged.setdefault(k, v)
    if "bustype" in merged:
        merged.setdefault("interface", merged.pop("bustype"))
    merged.setdefault("interface", DEFAULT_INTERFACE)
    merged.setdefault("channel", DEFAULT_CHANNEL)
    return dict(load_config(path=config_file, config=merged, context=context))


def describe(cfg: dict[str, Any]) -> str:
    extra = f" @ {cfg['bitrate']} bit/s" if cfg.get("bitrate") else ""
    return f"{cfg.get('interface')}:{cfg.get('channel')}{extra}"


def is_bus_down(exc: BaseException) -> bool:
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    if code in TRANSIENT_ERRNOS:
        return False
    cause = exc.__cause__
    return cause is None or cause is exc or is_bus_down(cause)


class BusLink:
    """Owns the python-can bus: open, close on failure, reopen with exponential backoff."""

    def __init__(self, cfg: dict[str, Any], backoff_min: float = 0.1, backoff_max: float = 5.0) -> None:
        self.cfg = cfg
        self.bus: can.BusABC | None = None
        self.backoff_min = backoff_min
        self.backoff_max = backoff_max
        self.backoff = backoff_min
        self.retry_at = 0.0
        self.failures = 0
        self.last_error = ""

    def open(self) -> bool:
        """Try to open now; False (and a later retry time) on failure."""
        kwargs = {k: v for k, v in self.cfg.items() if v is not None}
        # No receive filters: unknown IDs and error frames (python-can's socketcan enables those) are
        # counted, and a bus-off error frame triggers a reopen.
        try:
            self.bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            self._failed(f"cannot open {describe(self.cfg)}: {exc}")
            return False
        return True

    def ensure(self, now: float) -> bool:
        if self.bus is not None:
            return True
        if now < self.retry_at:
            return False
        return self.open()

    def fail(self, reason: str) -> None:
        self.close()
        self._failed(reason)

    def _failed(self, reason: str) -> None:
        self.failures += 1
        if reason != self.last_error or self.failures == 1:
            log.warning("bus %s: %s; retrying in %.1f s", describe(self.cfg), reason, self.backoff)
        self.last_error = reason
        self.retry_at = time.monotonic() + self.backoff
        self.backoff = min(self.backoff * 2.0, self.backoff_max)

    def healthy(self) -> None:
        """A frame went out: the link works, so the next failure starts the backoff afresh."""
        self.backoff = self.backoff_min
        self.last_error = ""

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:  # closing a broken socket must not stop the gateway
                log.debug("bus shutdown: %s", exc)
            self.bus = None
