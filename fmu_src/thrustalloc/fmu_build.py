"""Build the FMI 2.0 co-simulation FMU (pythonfmu) of a vessel file, with its OSP interface specification.

    thrustalloc build-fmu [VESSEL_FILE] [-o DIR]

The modelDescription is generated here from the vessel (pythonfmu 0.7 writes no units, no
InitialUnknowns, and takes start values from attributes); the archive is assembled here too, so that
building is deterministic: sorted entries, fixed timestamps, and a GUID that is a hash of the content.
pythonfmu supplies the FMI binary and its Python package, both shipped inside the FMU.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import io
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree as ET

from .fmu_slave import VESSEL_RESOURCE, Var, interface, model_name
from .vessel import MODELS_DIR, Vessel, VesselError, load_vessel, vessel_path

ENTRY_MODULE = "thrustalloc_fmu"  # unique: pythonfmu FMUs share one interpreter's sys.modules
OSP_NS = "https://open-simulation-platform.com/OspModelDescription/1.0.0"
_GUID_PLACEHOLDER = "{00000000-0000-0000-0000-000000000000}"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # the zip format's epoch: no build time in the archive

# SI base-unit exponents of every unit the interface uses (None: not expressible with integer exponents).
UNITS: dict[str, dict[str, int] | None] = {
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "m": {"m": 1},
    "m2": {"m": 2},
    "rad": {"rad": 1},
    "rad/s": {"s": -1, "rad": 1},
    "W": {"kg": 1, "m": 2, "s": -3},
    "W.m2": {"kg": 1, "m": 4, "s": -3},
    "W/N2": {"kg": -1, "s": 1},
    "W/(N.m)2": {"kg": -1, "m": -2, "s": 1},
    "W/rad2": {"kg": 1, "m": 2, "s": -3, "rad": -2},
    "W/N1.5": None,  # kg^-1/2 m^1/2: FMI base units take integer exponents only
}
DEG = 57.29577951308232  # FMI display value = factor * value
DISPLAY_UNITS: dict[str, tuple[str, float]] = {"rad": ("deg", DEG), "rad/s": ("deg/s", DEG)}
LOG_CATEGORIES = {
    "logStatusWarning": "Bad inputs (non-finite or clamped command, all thrusters faulted), thruster faults",
    "logStatusDiscard": "Refused steps",
    "logStatusError": "Refused settings (invalid weights, fixed parameters after initialization), "
    "allocator failures",
    "logStatusFatal": "Invalid fixed parameters at initialization",
    "logAll": "Everything, including step-size changes, saturation and recovery",
}


def _version() -> str:
    try:
        return importlib.metadata.version("thrustalloc")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


def _num(x: float | int | bool) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, int):
        return str(x)
    return repr(float(x))  # shortest repr that round-trips exactly


# --- modelDescription.xml ------------------------------------------------------------------------------


def model_description_element(vessel: Vessel, guid: str = _GUID_PLACEHOLDER) -> ET.Element:
    variables = interface(vessel)
    name = model_name(vessel)
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0",
        "modelName": name,
        "guid": guid,
        "description": f"Thrust allocation (SQP with singularity avoidance, Johansen-Fossen-Berge) for "
        f"{vessel.name}: {vessel.description}",
        "author": "thrustalloc",
        "version": _version(),
        "license": "MIT",
        "generationTool": f"thrustalloc build-fmu (pythonfmu {importlib.metadata.version('pythonfmu')})",
        "variableNamingConvention": "structured",
        "numberOfEventIndicators": "0",
    })
    ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": name,
        # The FMU runs on the host's Python interpreter (see FMU.md).
        "needsExecutionTool": "true",
        # Rate limits are scaled by the actual step size (Allocator.step(dt=...)).
        "canHandleVariableCommunicationStepSize": "true",
        "canInterpolateInputs": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false",
        "canNotUseMemoryManagementFunctions": "true",
        "canGetAndSetFMUstate": "true",
        "canSerializeFMUstate": "true",
        "providesDirectionalDerivative": "false",
    })
    units = ET.SubElement(root, "UnitDefinitions")
    for uname in sorted({v.unit for v in variables if v.unit}):
        u = ET.SubElement(units, "Unit", {"name": uname})
        base = UNITS[uname]
        if base is not None:
            ET.SubElement(u, "BaseUnit", {k: str(e) for k, e in base.items()})
        if uname in DISPLAY_UNITS:
            dname, factor = DISPLAY_UNITS[uname]
            ET.SubElement(u, "DisplayUnit", {"name": dname, "factor": _num(factor)})
    cats = ET.SubElement(root, "LogCategories")
    for cname, text in LOG_CATEGORIES.items():
        ET.SubElement(cats, "Category", {"name": cname, "description": text})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0.0", "stepSize": _num(vessel.sample_time)})
    mv = ET.SubElement(root, "ModelVariables")
    for vr, var in enumerate(variables):
        mv.append(_scalar_variable(vr, var))
    ms = ET.SubElement(root, "ModelStructure")
    index = {v.name: i + 1 for i, v in enumerate(variables)}
    outputs = [i + 1 for i, v in enumerate(variables) if v.causality == "output"]
    # Outputs are computed in doStep from the inputs of the step's start: no direct feedthrough.
    out_el = ET.SubElement(ms, "Outputs")
    for k in outputs:
        ET.SubElement(out_el, "Unknown", {"index": str(k), "dependencies": ""})
    init_el = ET.SubElement(ms, "InitialUnknowns")
    for k in outputs:
        deps = sorted(index[d] for d in variables[k - 1].initial_deps)
        ET.SubElement(init_el, "Unknown", {"index": str(k), "dependencies": " ".join(map(str, deps))})
    ET.indent(root)
    return root


def _scalar_variable(vr: int, var: Var) -> ET.Element:
    attrs = {"name": var.name, "valueReference": str(vr), "description": var.description,
             "causality": var.causality, "variability": var.variability}
    if var.causality == "output":
        attrs["initial"] = "calculated"
    sv = ET.Element("ScalarVariable", attrs)
    type_attrs: dict[str, str] = {}
    if var.unit:
        type_attrs["unit"] = var.unit
    if var.display_unit:
        type_attrs["displayUnit"] = var.display_unit
    if var.start is not None:
        type_attrs["start"] = _num(var.start)
    ET.SubElement(sv, var.kind, type_attrs)
    return sv


def model_description(vessel: Vessel, guid: str = _GUID_PLACEHOLDER) -> bytes:
    root = model_description_element(vessel, guid)
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


# --- OSP interface specification -----------------------------------------------------------------------


def osp_model_description(vessel: Vessel) -> bytes:
    """`<modelName>_OspModelDescription.xml`: variable groups libcosim connects by name."""
    variables = {v.name: v for v in interface(vessel)}
    ET.register_namespace("", OSP_NS)
    root = ET.Element(f"{{{OSP_NS}}}OspModelDescription", {"version": "1.0"})
    units = ET.SubElement(root, f"{{{OSP_NS}}}UnitDefinitions")
    for uname in ("N", "N.m", "rad"):
        u = ET.SubElement(units, f"{{{OSP_NS}}}Unit", {"name": uname})
        base = UNITS[uname]
        assert base is not None
        ET.SubElement(u, f"{{{OSP_NS}}}BaseUnit", {k: str(e) for k, e in base.items()})
    groups = ET.SubElement(root, f"{{{OSP_NS}}}VariableGroups")

    def group(kind: str, name: str, refs: list[str]) -> None:
        g = ET.SubElement(groups, f"{{{OSP_NS}}}{kind}", {"name": name})
        for r in refs:
            attrs = {"ref": r}
            if variables[r].unit:
                attrs["unit"] = str(variables[r].unit)
            ET.SubElement(g, f"{{{OSP_NS}}}Variable", attrs)

    m = vessel.m
    # Force command (X, Y in N and N in N.m): mixed units, hence Generic rather than Force/Torque.
    group("Generic", "force_command", ["tau.X", "tau.Y", "tau.N"])
    group("Generic", "thruster_commands",
          [f"thruster[{i + 1}].{q}" for i in range(m) for q in ("thrust", "azimuth")])
    for i in range(m):
        p = f"thruster[{i + 1}]."
        group("Generic", f"thruster_{i + 1}_command", [p + "thrust", p + "azimuth"])
    group("Generic", "thruster_faults", [f"thruster[{i + 1}].fault" for i in range(m)])
    group("Generic", "force_achieved", ["tauAchieved.X", "tauAchieved.Y", "tauAchieved.N"])
    # The same signals in OSP-IS's typed groups, for peers that declare Force/Torque/angle groups.
    group("Force", "force_command_surge_sway", ["tau.X", "tau.Y"])
    group("Torque", "force_command_yaw", ["tau.N"])
    for i in range(m):
        group("Force", f"thruster_{i + 1}_thrust", [f"thruster[{i + 1}].thrust"])
        group("AngularDisplacement", f"thruster_{i + 1}_azimuth", [f"thruster[{i + 1}].azimuth"])
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"


def osp_file_name(vessel: Vessel) -> str:
    return f"{model_name(vessel)}_OspModelDescription.xml"


# --- the archive ---------------------------------------------------------------------------------------


ENTRY_SOURCE = b'''"""Entry module of the thrust-allocation FMU (written by `thrustalloc build-fmu`).

pythonfmu's loader picks the class deriving deepest from Fmi2Slave defined in this file; the adapter
itself is thrustalloc.fmu_slave.ThrustAllocatorSlave.
"""

import ctypes as _ctypes

from thrustalloc.fmu_slave import ThrustAllocatorSlave as _Adapter

# pythonfmu 0.7's loader executes this file in this module's namespace once per instantiation and then
# releases a reference to the namespace it never took (PyModule_GetDict is borrowed): after a few
# instances the namespace is freed ("module has no attribute"). Take that reference here, once per run.
_ctypes.pythonapi.Py_IncRef(_ctypes.py_object(globals()))


class ThrustAllocator(_Adapter):
    pass
'''


@dataclass(frozen=True)
class BuildResult:
    fmu: Path
    osp: Path
    guid: str


def _package_files(root: Path, arc_prefix: str, patterns: tuple[str, ...]) -> dict[str, bytes]:
    files: dict[str, bytes] = {}
    for pattern in patterns:
        for f in root.glob(pattern):
            if f.is_file() and "__pycache__" not in f.parts:
                files[f"{arc_prefix}/{f.relative_to(root).as_posix()}"] = f.read_bytes()
    return files


def fmu_contents(vessel_file: str | Path | None = None) -> tuple[Vessel, dict[str, bytes], str]:
    """Every archive entry (name -> bytes) and the GUID; deterministic in the inputs."""
    import pythonfmu

    import thrustalloc

    path = vessel_path(vessel_file)
    vessel = load_vessel(path)
    name = model_name(vessel)
    files: dict[str, bytes] = {
        f"resources/{VESSEL_RESOURCE}": path.read_bytes(),
        "resources/slavemodule.txt": ENTRY_MODULE.encode(),
        f"resources/{ENTRY_MODULE}.py": ENTRY_SOURCE,
    }
    # The library ships inside the FMU; its dependencies (numpy, daqp) come from the host's Python.
    lib = Path(thrustalloc.__file__).parent
    files.update(_package_files(lib, "resources/thrustalloc", ("**/*.py", "py.typed")))
    # pythonfmu's runtime (as its own builder does: the top-level modules only).
    files.update(_package_files(Path(pythonfmu.__file__).parent, "resources/pythonfmu", ("*.py",)))
    binaries = Path(pythonfmu.__file__).parent / "resources" / "binaries"
    for platform, suffix in (("linux64", ".so"), ("win64", ".dll"), ("darwin64", ".dylib")):
        for lib in sorted((binaries / platform).glob(f"*{suffix}")):
            files[f"binaries/{platform}/{name}{suffix}"] = lib.read_bytes()
    # Inside the FMU too (FMI 2.0.4 `extra/`, reverse domain name); libcosim reads the copy next to it.
    files[f"extra/com.opensimulationplatform/{osp_file_name(vessel)}"] = osp_model_description(vessel)
    h = hashlib.sha256()
    h.update(model_description(vessel))
    for arc in sorted(files):
        h.update(arc.encode() + b"\0" + hashlib.sha256(files[arc]).digest())
    guid = content_guid(h.digest())
    files["modelDescription.xml"] = model_description(vessel, guid)
    return vessel, files, guid


def content_guid(digest: bytes) -> str:
    """A name-based (version 5) UUID of a content hash: no randomness, changes with any input."""
    return "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"thrustalloc-fmu:{digest.hex()}")) + "}"


def _zip_bytes(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for arc in sorted(files):
            info = zipfile.ZipInfo(arc, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.create_system = 3  # unix, whatever the build host: the mode bits below are unix bits
            mode = 0o755 if arc.startswith("binaries/") else 0o644
            info.external_attr = (0o100000 | mode) << 16
            zf.writestr(info, files[arc], compresslevel=9)
    return buf.getvalue()


def build_fmu(vessel_file: str | Path | None = None, out_dir: str | Path = ".") -> BuildResult:
    """Write `<modelName>.fmu` and `<modelName>_OspModelDescription.xml` into out_dir."""
    vessel, files, guid = fmu_contents(vessel_file)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fmu = out / f"{model_name(vessel)}.fmu"
    fmu.write_bytes(_zip_bytes(files))
    osp = out / osp_file_name(vessel)
    osp.write_bytes(osp_model_description(vessel))
    return BuildResult(fmu, osp, guid)


# --- command line --------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("vessel_file", nargs="?", default=None,
                        help="vessel TOML file or name in models/vessels (default: the paper's vessel)")
    parser.add_argument("-o", "--output", default=".", help="output directory (default: current)")
    parser.add_argument("--all", action="store_true", help="one FMU per vessel file in models/vessels")
    parser.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    if args.all and args.vessel_file:
        raise SystemExit("build-fmu: give a vessel file or --all, not both")
    files = sorted((MODELS_DIR / "vessels").glob("*.toml")) if args.all else [args.vessel_file]
    for f in files:
        try:
            print(build_fmu(f, args.output).fmu)
        except VesselError as exc:
            # The message names file and field; a traceback would only hide it.
            raise SystemExit(f"thrustalloc build-fmu: error: {exc}") from None
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="thrustalloc build-fmu", description=__doc__)
    add_arguments(p)
    a = p.parse_args()
    raise SystemExit(a.run(a))
