"""Assemble a gateway from its configuration: stepper (FMU), DBC codec, limits check, bus, traffic log."""

from __future__ import annotations

import logging
from typing import Any

import can

from .bus import BusLink
from .codec import Codec
from .config import ConfigError, GatewayConfig, check_files
from .gateway import Gateway, make_limits
from .secoc import Authenticator, FreshnessStore, load_keys
from .stepper import FmuStepper, LibraryStepper, Stepper

log = logging.getLogger("thrustalloc_gateway")


def make_stepper(cfg: GatewayConfig) -> Stepper:
    """The allocator the config asks for: the FMU (engine "fmu") or the library in-process ("library"). ConfigError if
    the config's vessel is not the one the FMU was built for."""
    from thrustalloc.vessel import load_vessel

    if cfg.engine == "library":
        return LibraryStepper(load_vessel(cfg.vessel), cfg.sample_time)
    assert cfg.fmu is not None
    st = FmuStepper(cfg.fmu, dt=cfg.sample_time)
    if cfg.vessel is not None and st.vessel_file is not None:
        want, got = load_vessel(cfg.vessel).name, load_vessel(st.vessel_file).name
        if want != got:
            st.close()
            raise ConfigError(f"{cfg.source}: vessel: {want!r}, but the FMU {cfg.fmu} was built for {got!r}")
    return st


def make_authenticator(cfg: GatewayConfig, codec: Codec, start: bool = True) -> Authenticator | None:
    """The secoc mode's Authenticator for every ID of the protocol (None in the e2e mode); a missing or
    wrong key file, or a corrupt freshness file, is a one-line SecOCError. start=False (check): nothing
    is written."""
    if cfg.auth != "secoc":
        return None
    assert cfg.key_file is not None and cfg.freshness_file is not None
    expect = None
    if cfg.key_check is not None:
        kid, _, kcv = cfg.key_check.partition(":")
        expect = {int(kid): kcv.lower()}
    keys = load_keys(cfg.key_file, expect)
    # Every ID of the protocol, each with its data ID from the DBC (the E2E one, dbc.DATA_IDS).
    auth = Authenticator(keys, codec.data_ids, store=FreshnessStore(cfg.freshness_file))
    if start:
        auth.start_tx(codec.tx_ids)  # the leases' one durable write, now rather than in the first cycle
    return auth


def build_gateway(cfg: GatewayConfig, bus_cfg: dict[str, Any]) -> Gateway:
    """A ready-to-run Gateway from the config and the python-can bus settings: files checked, allocator, DBC, limits and
    (secoc mode) authenticator loaded; the allocator is closed again if any of that fails."""
    check_files(cfg)
    stepper = make_stepper(cfg)
    try:
        codec = Codec.load(cfg.dbc, stepper.m, n_buses=len(stepper.bus_power_default))
        limits = make_limits(stepper, codec)
        auth = make_authenticator(cfg, codec)
        if auth is not None:
            bus_cfg = {**bus_cfg, "fd": True}  # secured frames are 24-byte CAN FD frames
        traffic_log = can.Logger(str(cfg.log_file)) if cfg.log_file is not None else None
    except Exception:
        stepper.close()
        raise
    return Gateway(cfg, stepper, codec, limits, BusLink(bus_cfg), stepper.dt, traffic_log, auth=auth)
