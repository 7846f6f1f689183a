"""Assemble a gateway from its configuration: stepper (FMU), DBC codec, limits check, bus, traffic log."""

from __future__ import annotations

import logging
from typing import Any

import can

from .bus import BusLink
from .codec import Codec
from .config import ConfigError, GatewayConfig, check_files
from .gateway import Gateway, make_limits
from .stepper import FmuStepper, LibraryStepper, Stepper

log = logging.getLogger("thrustalloc_gateway")


def make_stepper(cfg: GatewayConfig) -> Stepper:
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


def build_gateway(cfg: GatewayConfig, bus_cfg: dict[str, Any]) -> Gateway:
    check_files(cfg)
    stepper = make_stepper(cfg)
    try:
        codec = Codec.load(cfg.dbc, stepper.m)
        limits = make_limits(stepper, codec)
        traffic_log = can.Logger(str(cfg.log_file)) if cfg.log_file is not None else None
    except Exception:
        stepper.close()
        raise
    return Gateway(cfg, stepper, codec, limits, BusLink(bus_cfg), stepper.dt, traffic_log)
