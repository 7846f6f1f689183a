"""Vessel files: the paper's vessel loads with the paper's numbers; every bad file is a VesselError that
names the file and the offending field."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import make_vessel, paper_dict, write_vessel

from thrustalloc.vessel import Vessel, VesselError, load_vessel, vessel_path


def test_paper_vessel_matches_section_v(paper_vessel: Vessel) -> None:
    """Section V: four azimuths at (+-20, +-5) m, |alpha| <= 25 deg, |d alpha/dt| <= 1 deg/s."""
    v = paper_vessel
    assert v.m == 4
    assert sorted(zip(v.x.tolist(), v.y.tolist(), strict=True)) == [
        (-20.0, -5.0), (-20.0, 5.0), (20.0, -5.0), (20.0, 5.0)
    ]
    assert all(t.kind == "azimuth" for t in v.thrusters)
    np.testing.assert_allclose(v.alpha_min, np.full(4, -25 * math.pi / 180), rtol=1e-15)
    np.testing.assert_allclose(v.alpha_max, np.full(4, 25 * math.pi / 180), rtol=1e-15)
    np.testing.assert_allclose(v.rate_max, np.full(4, math.pi / 180), rtol=1e-15)
    assert np.all(v.u_min <= v.u_max) and np.all(v.k > 0)
    assert np.all((v.alpha_min <= v.alpha_init) & (v.alpha_init <= v.alpha_max))
    assert v.sample_time > 0
    assert len(v.weights.omega) == 4
    assert len({t.name for t in v.thrusters}) == 4


def test_vessel_arrays_read_only(paper_vessel: Vessel) -> None:
    with pytest.raises(ValueError):
        paper_vessel.u_max[0] = 1.0


def test_load_by_name_and_by_path(paper_vessel: Vessel, tmp_path: Path) -> None:
    by_path = load_vessel(vessel_path("paper_4azimuth"))
    assert by_path.name == paper_vessel.name
    copy = write_vessel(tmp_path, paper_dict())
    v = load_vessel(copy)
    assert v.source == str(copy)
    for attr in ("x", "y", "u_min", "u_max", "alpha_min", "alpha_max", "rate_max", "k", "alpha_init"):
        np.testing.assert_array_equal(getattr(v, attr), getattr(paper_vessel, attr))
    assert v.weights == paper_vessel.weights


def test_tau_bound_is_an_upper_bound(paper_vessel: Vessel) -> None:
    """No allowed (u, alpha) produces more than tau_bound on any axis (sampled, with the extreme corners)."""
    v = paper_vessel
    rng = np.random.default_rng(3)
    a = rng.uniform(v.alpha_min, v.alpha_max, (2000, v.m))
    u = rng.choice([0.0, 1.0], (2000, v.m)) * v.u_max
    c, s = np.cos(a), np.sin(a)
    tau = np.stack([(c * u).sum(1), (s * u).sum(1), ((v.x * s - v.y * c) * u).sum(1)], axis=1)
    assert np.all(np.abs(tau) <= v.tau_bound)


# --- bad files -------------------------------------------------------------------------------------------


def _del(*keys: str | int) -> Callable[[dict[str, Any]], None]:
    def edit(d: dict[str, Any]) -> None:
        for k in keys[:-1]:
            d = d[k]  # type: ignore[index]
        del d[keys[-1]]  # type: ignore[arg-type]

    return edit


def _set(value: Any, *keys: str | int) -> Callable[[dict[str, Any]], None]:
    def edit(d: dict[str, Any]) -> None:
        for k in keys[:-1]:
            d = d[k]  # type: ignore[index]
        d[keys[-1]] = value  # type: ignore[index]

    return edit


def _duplicate_names(d: dict[str, Any]) -> None:
    d["thruster"][3]["name"] = d["thruster"][0]["name"]


def _field(name: str) -> str:
    """The field as a whole word: 'x' must not match inside 'x_max'."""
    return re.escape(name) + r"(?![\w\[])"


BAD = {
    # (edit, regex of the field the message must name)
    "missing sample_time": (_del("sample_time"), _field("sample_time")),
    "missing thruster x": (_del("thruster", 1, "x"), _field("thruster[2].x")),
    "missing thruster k": (_del("thruster", 3, "k"), _field("thruster[4].k")),
    "missing weights.rho": (_del("weights", "rho"), _field("weights.rho")),
    "missing weights table": (_del("weights"), _field("weights")),
    "missing thrusters": (_del("thruster"), _field("thruster")),
    "wrong type string": (_set("20", "thruster", 0, "x"), _field("thruster[1].x")),
    "wrong type bool": (_set(True, "thruster", 0, "u_max"), _field("thruster[1].u_max")),
    "wrong type list": (_set([1.0], "sample_time"), _field("sample_time")),
    "wrong type name": (_set(3, "thruster", 2, "name"), _field("thruster[3].name")),
    "Q wrong length": (_set([1.0, 2.0], "weights", "Q"), _field("weights.Q")),
    "omega wrong length": (_set([1.0, 2.0, 3.0], "weights", "omega"), _field("weights.omega")),
    "nan u_max": (_set(math.nan, "thruster", 1, "u_max"), _field("thruster[2].u_max")),
    "inf k": (_set(math.inf, "thruster", 0, "k"), _field("thruster[1].k")),
    "-inf x": (_set(-math.inf, "thruster", 2, "x"), _field("thruster[3].x")),
    "inf sample_time": (_set(math.inf, "sample_time"), _field("sample_time")),
    "nan in Q": (_set([1.0, math.nan, 1.0], "weights", "Q"), r"weights\.Q\b"),
    "nan rho": (_set(math.nan, "weights", "rho"), _field("weights.rho")),
    "negative rho": (_set(-1.0, "weights", "rho"), _field("weights.rho")),
    "zero sample_time": (_set(0.0, "sample_time"), _field("sample_time")),
    "negative rate": (_set(-1.0, "thruster", 0, "rate_max_deg_s"), _field("thruster[1].rate_max_deg_s")),
    "u_min > u_max": (_set(2e5, "thruster", 1, "u_min"), r"thruster\[2\]\.u_(min|max)\b"),
    "alpha_min >= alpha_max": (
        _set(30.0, "thruster", 0, "alpha_min_deg"), r"thruster\[1\]\.alpha_(min|max)_deg\b"
    ),
    "init outside sector": (
        _set(30.0, "thruster", 2, "alpha_init_deg"), _field("thruster[3].alpha_init_deg")
    ),
    "u_init outside limits": (_set(-1.0, "thruster", 0, "u_init"), _field("thruster[1].u_init")),
    "unknown top-level field": (_set(1, "colour"), _field("colour")),
    "unknown thruster field": (_set(2.5, "thruster", 1, "diameter"), _field("thruster[2].diameter")),
    "unknown weights field": (_set(1.0, "weights", "lambda"), _field("weights.lambda")),
    "bad thruster type": (_set("pod", "thruster", 0, "type"), _field("thruster[1].type")),
    "duplicate names": (_duplicate_names, r"thruster(\[\d\])?\.name\b"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_file_names_file_and_field(tmp_path: Path, case: str) -> None:
    edit, fieldname = BAD[case]
    data = paper_dict()
    edit(data)
    path = write_vessel(tmp_path, data, name="bad_vessel.toml")
    with pytest.raises(VesselError) as err:
        load_vessel(path)
    msg = str(err.value)
    assert str(path) in msg
    assert re.search(r"(^|[\s:])" + fieldname, msg), msg


def test_bad_toml_names_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text('name = "x"\nsample_time = 0.1\n[weights\nQ = [1, 2, 3]\n', encoding="utf-8")
    with pytest.raises(VesselError) as err:
        load_vessel(path)
    assert str(path) in str(err.value)
    assert "line 3" in str(err.value)  # where the syntax error is


def test_missing_file_is_vessel_error(tmp_path: Path) -> None:
    path = tmp_path / "does_not_exist.toml"
    with pytest.raises(VesselError) as err:
        load_vessel(path)
    assert str(path) in str(err.value)


def test_vessel_error_is_value_error() -> None:
    """Callers that only know ValueError still catch bad vessel files."""
    assert issubclass(VesselError, ValueError)


# --- fixed thrusters ----------------------------------------------------------------------------------


def _tunnel(**extra: Any) -> dict[str, Any]:
    t: dict[str, Any] = {
        "name": "bow_tunnel", "type": "fixed", "x": 18.0, "y": 0.0, "u_min": -3e4, "u_max": 3e4,
        "alpha_deg": 90.0, "k": 0.02,
    }
    t.update(extra)
    return t


def test_fixed_thruster(tmp_path: Path) -> None:
    data = paper_dict()
    data["thruster"].append(_tunnel())
    data["weights"]["omega"] = 1e4
    v = load_vessel(write_vessel(tmp_path, data))
    assert v.m == 5
    t = v.thrusters[4]
    assert t.kind == "fixed"
    assert t.alpha_min == t.alpha_max == t.alpha_init == pytest.approx(math.pi / 2, rel=1e-15)
    assert t.rate_max == 0.0
    assert (t.u_min, t.u_max) == (-3e4, 3e4)
    assert t.u_init == 0.0  # the admissible thrust nearest zero
    assert len(v.weights.omega) == 5


def test_fixed_thruster_rejects_other_init_angle() -> None:
    data = paper_dict()
    data["thruster"].append(_tunnel(alpha_init_deg=45.0))
    data["weights"]["omega"] = 1e4
    with pytest.raises(VesselError, match=r"thruster\[5\]\.alpha_init_deg"):
        make_vessel(data, source="mem.toml")


def test_fixed_thruster_needs_alpha() -> None:
    data = paper_dict()
    t = _tunnel()
    del t["alpha_deg"]
    data["thruster"].append(t)
    data["weights"]["omega"] = 1e4
    with pytest.raises(VesselError, match=r"mem\.toml: thruster\[5\]\.alpha_deg"):
        make_vessel(data, source="mem.toml")


def test_u_init_defaults_into_limits() -> None:
    """A thruster with u_min > 0 (must always run) starts at u_min, not at an illegal 0."""
    data = paper_dict()
    data["thruster"][0]["u_min"] = 5e3
    v = make_vessel(data)
    assert v.u_init[0] == 5e3
    assert v.u_init[1] == 0.0
