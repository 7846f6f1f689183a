"""Vessel definitions: thruster layout, limits, weights and sample time, loaded from TOML and validated.

One representation of a vessel, loaded once. Angles are degrees in the file (what people write) and
radians in memory (what the maths uses). Every error names the file and the field.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

# Vessel files are data in the repository's models/ (the design's layout); installs are editable.
MODELS_DIR = Path(os.environ.get("THRUSTALLOC_MODELS", Path(__file__).resolve().parents[2] / "models"))
PAPER_VESSEL = "paper_4azimuth"


class VesselError(ValueError):
    """A vessel file is missing a field or has a bad value; the message names file and field."""


@dataclass(frozen=True)
class Thruster:
    name: str
    kind: str  # "azimuth" or "fixed" (tunnel thruster, main propeller without rudder)
    x: float  # m, forward
    y: float  # m, starboard
    u_min: float  # N
    u_max: float  # N
    alpha_min: float  # rad
    alpha_max: float  # rad
    rate_max: float  # rad/s azimuth rate limit (0 for fixed)
    k: float  # power coefficient in W = k |u|^{3/2}
    alpha_init: float  # rad
    u_init: float  # N
    thrust_rate_max: float = math.inf  # N/s, optional


@dataclass(frozen=True)
class Weights:
    """Tunable weights of criterion (3). Q is diagonal (surge, sway, yaw), Omega diagonal per thruster."""

    Q: tuple[float, float, float]
    omega: tuple[float, ...]
    rho: float
    epsilon: float
    # Smoothing thrust of the power term's quadratic model (see cost.py): W''(0) is infinite otherwise.
    power_smoothing: float

    def with_rho(self, rho: float) -> Weights:
        return replace(self, rho=rho)


@dataclass(frozen=True)
class Vessel:
    name: str
    description: str
    sample_time: float  # s
    thrusters: tuple[Thruster, ...]
    weights: Weights
    source: str = "<memory>"
    # Derived arrays, computed once; the hot path reads these.
    x: Array = field(init=False, repr=False, compare=False)
    y: Array = field(init=False, repr=False, compare=False)
    u_min: Array = field(init=False, repr=False, compare=False)
    u_max: Array = field(init=False, repr=False, compare=False)
    alpha_min: Array = field(init=False, repr=False, compare=False)
    alpha_max: Array = field(init=False, repr=False, compare=False)
    rate_max: Array = field(init=False, repr=False, compare=False)
    thrust_rate_max: Array = field(init=False, repr=False, compare=False)
    k: Array = field(init=False, repr=False, compare=False)
    alpha_init: Array = field(init=False, repr=False, compare=False)
    u_init: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for attr in (
            "x", "y", "u_min", "u_max", "alpha_min", "alpha_max", "rate_max", "thrust_rate_max", "k",
            "alpha_init", "u_init",
        ):
            arr = np.array([getattr(t, attr) for t in self.thrusters], dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, attr, arr)

    @property
    def m(self) -> int:
        return len(self.thrusters)

    @property
    def tau_bound(self) -> Array:
        """Largest |tau| the thrusters could ever produce per axis; commands beyond a multiple are clamped."""
        umax = np.maximum(np.abs(self.u_min), np.abs(self.u_max))
        arm = np.hypot(self.x, self.y)
        return np.array([umax.sum(), umax.sum(), float((umax * arm).sum())])


# --- loading -------------------------------------------------------------------------------------------


def vessel_path(name_or_path: str | Path | None) -> Path:
    """A vessel file by path, or by name among the packaged models (default: the paper's vessel)."""
    if name_or_path is None:
        name_or_path = PAPER_VESSEL
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return MODELS_DIR / "vessels" / f"{p.name}.toml"


def load_vessel(name_or_path: str | Path | None = None) -> Vessel:
    path = vessel_path(name_or_path)
    return parse_vessel(read_toml(path, "vessel"), source=str(path))


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """A models/ data file as a dict, or VesselError naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise VesselError(f"{path}: cannot read {what} file: {exc.strerror or exc}") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise VesselError(f"{path}: not valid TOML: {exc}") from exc


def parse_vessel(data: dict[str, Any], source: str = "<memory>") -> Vessel:
    ctx = Fields(source)
    name = ctx.string(data, "name")
    description = ctx.string(data, "description", default="")
    sample_time = ctx.number(data, "sample_time", positive=True)
    raw_thrusters = data.get("thruster")
    if not isinstance(raw_thrusters, list) or not raw_thrusters:
        raise ctx.error("thruster", "need at least one [[thruster]] table")
    thrusters = tuple(_parse_thruster(ctx, t, i) for i, t in enumerate(raw_thrusters))
    names = [t.name for t in thrusters]
    if len(set(names)) != len(names):
        raise ctx.error("thruster.name", f"names must be unique, got {names}")
    m = len(thrusters)
    w = data.get("weights")
    if not isinstance(w, dict):
        raise ctx.error("weights", "missing [weights] table")
    q = ctx.number_list(w, "Q", 3, positive=True, prefix="weights.")
    omega_raw = w.get("omega")
    if isinstance(omega_raw, int | float) and not isinstance(omega_raw, bool):
        omega = (ctx.number(w, "omega", positive=True, prefix="weights."),) * m
    else:
        omega = ctx.number_list(w, "omega", m, positive=True, prefix="weights.")
    weights = Weights(
        Q=(q[0], q[1], q[2]),
        omega=omega,
        rho=ctx.number(w, "rho", nonnegative=True, prefix="weights."),
        epsilon=ctx.number(w, "epsilon", positive=True, prefix="weights."),
        power_smoothing=ctx.number(w, "power_smoothing", positive=True, prefix="weights."),
    )
    _check_unknown(ctx, data, {"name", "description", "sample_time", "thruster", "weights"}, "")
    _check_unknown(ctx, w, {"Q", "omega", "rho", "epsilon", "power_smoothing"}, "weights.")
    return Vessel(name, description, sample_time, thrusters, weights, source)


_THRUSTER_KEYS = {
    "name", "type", "x", "y", "u_min", "u_max", "alpha_deg", "alpha_min_deg", "alpha_max_deg",
    "rate_max_deg_s", "k", "alpha_init_deg", "u_init", "thrust_rate_max",
}


def _parse_thruster(ctx: Fields, t: Any, i: int) -> Thruster:
    p = f"thruster[{i + 1}]."
    if not isinstance(t, dict):
        raise ctx.error(p[:-1], "must be a table")
    kind = ctx.string(t, "type", prefix=p)
    if kind not in ("azimuth", "fixed"):
        raise ctx.error(p + "type", f"must be 'azimuth' or 'fixed', got {kind!r}")
    u_min = ctx.number(t, "u_min", prefix=p)
    u_max = ctx.number(t, "u_max", prefix=p)
    if not u_min <= u_max:
        raise ctx.error(p + "u_max", f"must be >= u_min ({u_min}), got {u_max}")
    if kind == "fixed":
        a = ctx.number(t, "alpha_deg", prefix=p)
        amin = amax = a
        rate = 0.0
        ainit = ctx.number(t, "alpha_init_deg", prefix=p, default=a)
        if ainit != a:
            raise ctx.error(p + "alpha_init_deg", f"a fixed thruster points at alpha_deg={a}")
    else:
        amin = ctx.number(t, "alpha_min_deg", prefix=p)
        amax = ctx.number(t, "alpha_max_deg", prefix=p)
        if not amin < amax:
            raise ctx.error(p + "alpha_max_deg", f"must be > alpha_min_deg ({amin}), got {amax}")
        if amax - amin > 360.0:
            raise ctx.error(p + "alpha_max_deg", "sector wider than 360 deg")
        rate = ctx.number(t, "rate_max_deg_s", prefix=p, positive=True)
        ainit = ctx.number(t, "alpha_init_deg", prefix=p, default=0.5 * (amin + amax))
        if not amin <= ainit <= amax:
            raise ctx.error(p + "alpha_init_deg", f"must lie in [{amin}, {amax}], got {ainit}")
    u_init = ctx.number(t, "u_init", prefix=p, default=min(max(0.0, u_min), u_max))
    if not u_min <= u_init <= u_max:
        raise ctx.error(p + "u_init", f"must lie in [{u_min}, {u_max}], got {u_init}")
    _check_unknown(ctx, t, _THRUSTER_KEYS, p)
    return Thruster(
        name=ctx.string(t, "name", prefix=p),
        kind=kind,
        x=ctx.number(t, "x", prefix=p),
        y=ctx.number(t, "y", prefix=p),
        u_min=u_min,
        u_max=u_max,
        alpha_min=math.radians(amin),
        alpha_max=math.radians(amax),
        rate_max=math.radians(rate),
        k=ctx.number(t, "k", prefix=p, positive=True),
        alpha_init=math.radians(ainit),
        u_init=u_init,
        thrust_rate_max=ctx.number(t, "thrust_rate_max", prefix=p, positive=True, default=math.inf),
    )


def _check_unknown(ctx: Fields, table: dict[str, Any], known: set[str], prefix: str) -> None:
    unknown = sorted(set(table) - known)
    if unknown:
        raise ctx.error(prefix + unknown[0], f"unknown field (known: {', '.join(sorted(known))})")


_MISSING = object()


class Fields:
    """Typed field access for one data file: every error names the file and the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def error(self, fieldname: str, msg: str) -> VesselError:
        return VesselError(f"{self.source}: {fieldname}: {msg}")

    def string(self, d: dict[str, Any], key: str, prefix: str = "", default: object = _MISSING) -> str:
        v = d.get(key, default)
        if v is _MISSING:
            raise self.error(prefix + key, "missing")
        if not isinstance(v, str) or (not v and default is _MISSING):
            raise self.error(prefix + key, f"must be a non-empty string, got {v!r}")
        return v

    def number(
        self,
        d: dict[str, Any],
        key: str,
        prefix: str = "",
        default: object = _MISSING,
        positive: bool = False,
        nonnegative: bool = False,
    ) -> float:
        v = d.get(key, default)
        if v is _MISSING:
            raise self.error(prefix + key, "missing")
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.error(prefix + key, f"must be a number, got {v!r}")
        f = float(v)
        if math.isnan(f) or (math.isinf(f) and v is not default):
            raise self.error(prefix + key, f"must be finite, got {v!r}")
        if positive and not f > 0:
            raise self.error(prefix + key, f"must be > 0, got {v!r}")
        if nonnegative and not f >= 0:
            raise self.error(prefix + key, f"must be >= 0, got {v!r}")
        return f

    def number_list(
        self, d: dict[str, Any], key: str, n: int, prefix: str = "", positive: bool = False
    ) -> tuple[float, ...]:
        v = d.get(key, _MISSING)
        if v is _MISSING:
            raise self.error(prefix + key, "missing")
        if not isinstance(v, list) or len(v) != n:
            raise self.error(prefix + key, f"must be a list of {n} numbers, got {v!r}")
        return tuple(
            self.number({f"{key}[{i}]": x}, f"{key}[{i}]", prefix=prefix, positive=positive)
            for i, x in enumerate(v)
        )
