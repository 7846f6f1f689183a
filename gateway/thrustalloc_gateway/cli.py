"""`thrustalloc-gateway`: the thrust-allocation FMU between a DP controller and the thrusters, on CAN."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .codec import Codec
    from .config import GatewayConfig

DESCRIPTION = """\
A long-running gateway: reads the commanded tau (TauCommand, surge/sway/yaw) and the thruster faults
(ThrusterFeedback<i>) from CAN, steps the thrust-allocation FMU once per sample through fmpy, and
writes the setpoints (ThrusterSetpoint<i>: thrust, azimuth) and its status (GatewayStatus, GatewayDiag,
GatewaySlack, GatewayTiming) back. The protocol is models/can/thrustalloc.dbc: 8-byte frames with an
AUTOSAR E2E profile-2 CRC and alive counter.

Safety behaviour: tau older than --tau-timeout-cycles -> safe state (zero thrust, azimuth held,
Active=0, State SAFE_TIMEOUT), resumed by fresh valid frames. Frames with a bad length, CRC, counter,
range, unknown ID and error frames are counted (RejectedFrames) and ignored. Setpoints are clamped to
the FMU's thruster limits right before encoding (ClampEvents counts it if that ever changes a value).
Bus-off or the interface going down: the gateway keeps running in the safe state and reopens the bus
with exponential backoff. SIGINT/SIGTERM: one last zero-thrust cycle (State STOPPING), then exit 0.
"""

EPILOG = """\
bus selection (python-can's own rules, highest first): -i/-c/-b, then CAN_INTERFACE / CAN_CHANNEL /
CAN_BITRATE / CAN_CONFIG, then the python-can config file (--can-config, else ~/.canrc, ~/.can,
/etc/can.conf), then socketcan on vcan0.

examples:
  thrustalloc build-fmu -o build/fmu
  thrustalloc-gateway run --config models/gateway/paper_4azimuth.toml
  thrustalloc-gateway run --fmu build/fmu/ThrustAllocator_paper_4azimuth.fmu -c vcan0 --log traffic.asc
  thrustalloc-gateway encode TauCommand X=100000 N=100000 --count 16    # cansend arguments
  candump -L vcan0 | thrustalloc-gateway decode                         # decode with the DBC
  thrustalloc-gateway bench --json
see gateway/GATEWAY.md for a walk-through.
"""

log = logging.getLogger("thrustalloc_gateway")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("gateway configuration (override the --config file)")
    g.add_argument("--config", metavar="TOML", help="gateway config file (e.g. models/gateway/paper_4azimuth.toml)")
    g.add_argument("--fmu", metavar="FILE", help="allocator FMU built by `thrustalloc build-fmu`")
    g.add_argument("--dbc", metavar="FILE", help="DBC file (default models/can/thrustalloc.dbc)")
    g.add_argument("--vessel", metavar="NAME|TOML", help="vessel; with an FMU it must match the FMU's")
    g.add_argument(
        "--engine",
        choices=("fmu", "library"),
        help="fmu (default, the validated artifact) or library (development without an FMU)",
    )
    g.add_argument(
        "--sample-time",
        type=float,
        metavar="S",
        help="cycle period; engine library only (the FMU runs at its own sample time: a different value is an error)",
    )
    g.add_argument("--tau-timeout-cycles", type=float, metavar="N", help="tau watchdog in cycles (default 3)")
    g.add_argument(
        "--trigger",
        choices=("tau", "fixed"),
        help="tau (default): a fresh tau frame starts the cycle, the clock is the deadline; "
        "fixed: cycles on the clock only",
    )
    g.add_argument("--min-interval", type=float, metavar="FRAC", help="trigger tau: minimum cycle spacing (0.75)")
    g.add_argument("--grace", type=float, metavar="FRAC", help="trigger tau: wait for tau past the period (0.25)")
    g.add_argument(
        "--rt-priority",
        type=float,
        metavar="N",
        help="run under SCHED_FIFO at priority N (1..99; needs CAP_SYS_NICE), default 0: off",
    )
    g.add_argument(
        "--feedback-timeout-cycles",
        type=float,
        metavar="N",
        help="a thruster without feedback this long counts as faulted (default 0: off)",
    )
    g.add_argument(
        "--startup-timeout",
        type=float,
        metavar="S",
        help="at start-up, wait up to S seconds for every thruster's feedback, to start from where the "
        "thrusters are (default 2; 0: do not wait)",
    )
    g.add_argument(
        "--auth",
        choices=("e2e", "secoc"),
        help="e2e (default): classic CAN frames with E2E CRC and counter; secoc: every frame authenticated "
        "(AES-CMAC and freshness, AUTOSAR SecOC style) on CAN FD, see GATEWAY.md",
    )
    g.add_argument("--key-file", metavar="FILE", help="secoc: the bus's key file (mode 0600; see keygen)")
    g.add_argument("--freshness-file", metavar="FILE", help="secoc: freshness state file (created if missing)")
    g.add_argument("--key-check", metavar="ID:KCV", help="secoc: refuse a key file with another key (keygen prints it)")
    g.add_argument("--log", dest="log_file", metavar="FILE", help="python-can traffic log (.asc, .blf, .log, .csv)")


def _add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("CAN bus (python-can)")
    g.add_argument("-i", "--interface", help="python-can interface (default socketcan)")
    g.add_argument("-c", "--channel", help="channel (default vcan0)")
    g.add_argument("-b", "--bitrate", type=int, help="bitrate, for interfaces that set it")
    g.add_argument("--can-config", metavar="FILE", help="python-can config file")
    g.add_argument("--can-context", metavar="SECTION", help="section of the python-can config file")


def _config(args: argparse.Namespace) -> GatewayConfig:
    from .config import load_config

    cfg = load_config(args.config)
    return cfg.with_overrides(
        fmu=args.fmu,
        dbc=args.dbc,
        vessel=args.vessel,
        engine=args.engine,
        sample_time=args.sample_time,
        tau_timeout_cycles=args.tau_timeout_cycles,
        trigger=args.trigger,
        min_interval=args.min_interval,
        grace=args.grace,
        realtime_priority=args.rt_priority,
        feedback_timeout_cycles=args.feedback_timeout_cycles,
        feedback_startup_timeout=args.startup_timeout,
        auth=args.auth,
        key_file=args.key_file,
        freshness_file=args.freshness_file,
        key_check=args.key_check,
        log_file=args.log_file,
    )


def _bus_cfg(args: argparse.Namespace) -> dict[str, object]:
    from .bus import resolve_bus_config

    return resolve_bus_config(args.interface, args.channel, args.bitrate, args.can_config, args.can_context)


def cmd_run(args: argparse.Namespace) -> int:
    """`run`: build the gateway and run it until SIGINT/SIGTERM (or --duration); optionally write its stats as JSON.
    Exit status 0."""
    from .app import build_gateway

    gw = build_gateway(_config(args), _bus_cfg(args))

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        gw.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    stats = gw.run(duration=args.duration)
    if args.stats_json:
        Path(args.stats_json).write_text(json.dumps(stats.as_dict(), indent=2) + "\n")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    """`check`: load everything `run` would (files, allocator, DBC, limits, keys) and open the bus once, printing what
    was found; exit status 0 if the bus opened, 1 if not."""
    from .app import make_authenticator, make_stepper
    from .codec import Codec
    from .config import check_files
    from .gateway import make_limits

    cfg = _config(args)
    check_files(cfg)
    st = make_stepper(cfg)
    try:
        codec = Codec.load(cfg.dbc, st.m, n_buses=len(st.bus_power_default))
        lim = make_limits(st, codec)
        print(f"{st.description}: {st.m} thrusters, {1 / st.dt:g} Hz")
        for i in range(st.m):
            print(
                f"  thruster {i + 1}: thrust [{lim.u_lo[i]:g}, {lim.u_hi[i]:g}] N, azimuth "
                f"[{lim.a_lo[i]:.4f}, {lim.a_hi[i]:.4f}] rad -> DBC {codec.setpoints[i].msg.name}: ok"
            )
        print(f"DBC {cfg.dbc}: ok")
        if make_authenticator(cfg, codec, start=False) is not None:
            print(f"authenticated mode (secoc): key file {cfg.key_file} and freshness file {cfg.freshness_file}: ok")
    finally:
        st.close()
    return _check_bus(_bus_cfg(args), cfg.auth == "secoc")


def _check_bus(bus_cfg: dict[str, Any], auth: bool = False) -> int:
    """Open the bus once and say whether it works (`run` would retry it for ever)."""
    import can

    from .bus import describe

    kwargs = {k: v for k, v in bus_cfg.items() if v is not None}
    if auth:
        kwargs["fd"] = True
    try:
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        print(f"thrustalloc-gateway: error: bus {describe(bus_cfg)}: cannot open: {exc}", file=sys.stderr)
        return 1
    bus.shutdown()
    print(f"bus {describe(bus_cfg)}: opened ok")
    return 0


def cmd_keygen(args: argparse.Namespace) -> int:
    """`keygen`: write a new AES-128 key file (mode 0600) and print its key check value. Exit status 0."""
    from .secoc import write_key_file

    kcv = write_key_file(args.file, args.key_id)
    print(f"{args.file}: new AES-128 key {args.key_id} (mode 0600); copy it to every node of the bus")
    print(f"key check (not secret; security.key_check / --key-check): {args.key_id}:{kcv}")
    return 0


def _codec(dbc: str | None, m: int = 8) -> Codec:
    from . import dbc as proto
    from .codec import Codec
    from .config import DEFAULT_DBC

    return Codec.load(dbc or DEFAULT_DBC, min(m, proto.MAX_THRUSTERS))


def cmd_encode(args: argparse.Namespace) -> int:
    """`encode`: print frames of one message with these signal values, in candump format. Exit status 0."""
    from .tools import encode_frames

    codec = _codec(args.dbc, 1)
    for line in encode_frames(codec, args.message, args.signals, args.counter, args.count):
        print(line)
    return 0


def cmd_decode(args: argparse.Namespace) -> int:
    """`decode`: describe every frame of candump text (files, or stdin) against the DBC. Exit status 0."""
    from .tools import describe_frame, parse_candump

    codec = _codec(args.dbc, 1)
    streams = [open(f, encoding="utf-8") for f in args.files] if args.files else [sys.stdin]  # noqa: SIM115
    try:
        for s in streams:
            for item in parse_candump(s):
                if isinstance(item, str):
                    if item.strip() and args.verbose:
                        print(f"# {item}")
                    continue
                print(describe_frame(codec, item), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        for s in streams:
            if s is not sys.stdin:
                s.close()
    return 0


def cmd_gen_dbc(args: argparse.Namespace) -> int:
    """`gen-dbc`: write the protocol's DBC for this many thrusters and buses and these scales ("-": stdout), its data
    IDs from the protocol's table (dbc.DATA_IDS). Exit status 0."""
    from . import dbc as proto

    s = proto.Scales(thrust_range=args.thrust_range, azimuth_range=args.azimuth_range)
    text = proto.generate(args.thrusters, s, args.buses)
    if args.output == "-":
        sys.stdout.write(text)
    else:
        Path(args.output).write_text(text)
    return 0


# What the gateway imports from the `gateway` install extra (pyproject.toml), top-level module names.
GATEWAY_EXTRA = ("can", "cantools", "cryptography", "fmpy", "pythonfmu")


def main(argv: list[str] | None = None) -> int:
    """Run the `thrustalloc-gateway` command: parse argv (default sys.argv[1:]), run the chosen subcommand, return its
    exit status (2 with one line naming the install extra if a dependency of the gateway is not installed)."""
    try:
        return _main(argv)
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in GATEWAY_EXTRA:
            raise  # not a missing optional dependency: a bug, with its traceback
        print(f"thrustalloc-gateway: error: needs {exc.name}, which is not installed: "
              "pip install 'thrustalloc[gateway]'", file=sys.stderr)
        return 2


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(
        prog="thrustalloc-gateway",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: every frame)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "run",
        help="run the gateway until SIGINT/SIGTERM",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_config_args(p)
    _add_bus_args(p)
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (tests, benchmarks)")
    p.add_argument("--stats-json", metavar="FILE", help="write the counters as JSON on exit")
    p.set_defaults(run=cmd_run)

    p = sub.add_parser("check", help="validate config, FMU and DBC (vessel limits), and open the bus once")
    _add_config_args(p)
    _add_bus_args(p)
    p.set_defaults(run=cmd_check)

    p = sub.add_parser(
        "encode",
        help="encode a DBC message (CRC and counter included) as cansend arguments",
        description="Print ID#DATA for `cansend`, e.g. `encode TauCommand X=100000 N=50000`. "
        "Unset signals are 0. With --count, consecutive alive counters (wrapping at 16).",
    )
    p.add_argument("message", help="message name, e.g. TauCommand, ThrusterFeedback2")
    p.add_argument("signals", nargs="*", metavar="SIGNAL=VALUE", help="physical values (N, N.m, rad)")
    p.add_argument("--counter", type=int, default=0, help="first alive counter (default 0)")
    p.add_argument("--count", type=int, default=1, help="number of frames (default 1)")
    p.add_argument("--dbc", help="DBC file (default models/can/thrustalloc.dbc)")
    p.set_defaults(run=cmd_encode)

    p = sub.add_parser(
        "decode",
        help="decode candump output (default, -t or -L format) with the DBC",
        description="Read candump lines from files or stdin, e.g. `candump -L vcan0 | "
        "thrustalloc-gateway decode`, and print each frame's signals and CRC check.",
    )
    p.add_argument("files", nargs="*", help="candump output files (default stdin)")
    p.add_argument("--dbc", help="DBC file (default models/can/thrustalloc.dbc)")
    p.set_defaults(run=cmd_decode)

    p = sub.add_parser(
        "keygen",
        help="create a key file for the authenticated mode (secoc)",
        description="Write a new random AES-128 key, marked tx, to FILE (mode 0600; never overwrites) and print "
        "its non-secret check value for security.key_check.",
    )
    p.add_argument("file", help="key file to create")
    p.add_argument("--key-id", type=int, default=1, help="key ID 0..255 (default 1)")
    p.set_defaults(run=cmd_keygen)

    p = sub.add_parser("gen-dbc", help="write the protocol's DBC (e.g. with wider ranges for another vessel)")
    p.add_argument("-o", "--output", default="-", help="output file (default stdout)")
    p.add_argument("--thrusters", type=int, default=8, help="per-thruster messages (default 8, the maximum)")
    p.add_argument("--buses", type=int, default=4, help="per-bus messages (default 4, the maximum)")
    p.add_argument("--thrust-range", type=float, default=320000.0, help="|thrust| range in N (10 N/bit)")
    p.add_argument("--azimuth-range", type=float, default=3.2, help="|azimuth| range in rad (1e-4 rad/bit)")
    p.set_defaults(run=cmd_gen_dbc)

    from . import bench

    p = sub.add_parser(
        "bench", help=bench.__doc__.splitlines()[0] if bench.__doc__ else None, description=bench.__doc__
    )
    bench.add_arguments(p)
    p.set_defaults(run=bench.run)

    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for a command that re-runs itself (bench)
    level = logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, stream=sys.stderr, format="thrustalloc-gateway: %(levelname)s: %(message)s")
    # python-can logs every socket it opens at INFO; its warnings still show.
    logging.getLogger("can").setLevel(logging.DEBUG if args.verbose > 1 else logging.WARNING)
    from .codec import DbcError
    from .config import ConfigError
    from .netns import NetnsError
    from .stepper import StepperError

    try:
        return int(args.run(args) or 0)
    except (ConfigError, DbcError, StepperError, NetnsError, ValueError) as exc:
        print(f"thrustalloc-gateway: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0
    except KeyboardInterrupt:  # before the loop's own handler is installed (FMU loading)
        return 130


if __name__ == "__main__":
    sys.exit(main())
