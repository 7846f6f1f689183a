"""The FMU in libcosim, the open co-simulation engine of the maritime industry (OSP): through libcosimpy
in this process, connected by OSP-IS variable groups from an OspSystemStructure.xml, and from a
non-Python host (a small C program on libcosim's C API) with libpython preloaded, as FMU.md says."""

from __future__ import annotations

import os
import shutil
import subprocess
import sysconfig
from pathlib import Path

import fmpy
import numpy as np
import pytest

from thrustalloc import Vessel
from thrustalloc.harness import library_allocator

libcosim_execution = pytest.importorskip("libcosimpy.CosimExecution")
from libcosimpy.CosimObserver import CosimObserver  # noqa: E402
from libcosimpy.CosimSlave import CosimLocalSlave  # noqa: E402

CosimExecution = libcosim_execution.CosimExecution
NS_PER_S = 1_000_000_000


def value_references(fmu: Path) -> dict[str, int]:
    return {v.name: v.valueReference for v in fmpy.read_model_description(str(fmu)).modelVariables}


def test_libcosim_steps_two_instances(fmu_path: Path, vessel: Vessel) -> None:
    vr = value_references(fmu_path)
    ex = CosimExecution.from_step_size(int(vessel.sample_time * NS_PER_S))  # nanoseconds
    a = ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmu_path), instance_name="alloc_a"))
    b = ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmu_path), instance_name="alloc_b"))
    cmd = [5e4, 1e4, 2e5]
    for name, value in zip(("tau.X", "tau.Y", "tau.N"), cmd, strict=True):
        ex.real_initial_value(a, vr[name], value)
    cmd_b = [2e4, -5e3, -1e5]
    for name, value in zip(("tau.X", "tau.Y", "tau.N"), cmd_b, strict=True):
        ex.real_initial_value(b, vr[name], value)
    ex.real_initial_value(b, vr["weights.rho"], 1e6)
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    steps = 300
    assert ex.step(steps)
    thrust = [vr[f"thruster[{i + 1}].thrust"] for i in range(vessel.m)]
    azimuth = [vr[f"thruster[{i + 1}].azimuth"] for i in range(vessel.m)]
    u_a = np.array(obs.last_real_values(a, thrust))
    alpha_a = np.array(obs.last_real_values(a, azimuth))
    achieved = np.array(obs.last_real_values(a, [vr["tauAchieved.X"], vr["tauAchieved.Y"], vr["tauAchieved.N"]]))
    assert obs.last_integer_values(a, [vr["status"]]) == [0]
    # libcosim's steps come from an integer-nanosecond clock, the sample time to within rounding, which
    # the allocator's rate limits see: the library's result to that accuracy, not bit for bit.
    alloc = library_allocator(vessel)
    for _ in range(steps):
        ref = alloc.step(np.array(cmd))
    np.testing.assert_allclose(u_a, ref.u, rtol=1e-5, atol=1e-2)
    np.testing.assert_allclose(alpha_a, ref.alpha, rtol=0, atol=1e-7)
    np.testing.assert_allclose(achieved, cmd, rtol=1e-3, atol=1.0)
    assert np.all((vessel.u_min - 1e-9 <= u_a) & (u_a <= vessel.u_max + 1e-9))
    # The second instance, its own weights and command, follows its own library twin, not the first.
    other = library_allocator(vessel, {"weights.rho": 1e6})
    for _ in range(steps):
        ref_b = other.step(np.array(cmd_b))
    u_b = np.array(obs.last_real_values(b, thrust))
    np.testing.assert_allclose(u_b, ref_b.u, rtol=1e-5, atol=1e-2)
    assert np.max(np.abs(u_b - u_a)) > 100.0


SOURCE_FMU_SCRIPT = '''
import ctypes

from pythonfmu import Fmi2Causality, Fmi2Slave, Real

# pythonfmu 0.7's loader drops a reference to this namespace per instantiation (see fmu_build.ENTRY_SOURCE).
ctypes.pythonapi.Py_IncRef(ctypes.py_object(globals()))


class DpCommandSource(Fmi2Slave):
    """A stand-in DP controller: a constant generalised force command (X, Y, N)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.X = 6.0e4
        self.Y = 1.0e4
        self.N = 2.0e5
        for name in ("X", "Y", "N"):
            self.register_variable(Real(name, causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        return True
'''

SOURCE_OSP = """<?xml version="1.0" encoding="utf-8"?>
<OspModelDescription xmlns="https://open-simulation-platform.com/OspModelDescription/1.0.0" version="1.0">
  <VariableGroups>
    <Generic name="force_output">
      <Variable ref="X"/>
      <Variable ref="Y"/>
      <Variable ref="N"/>
    </Generic>
  </VariableGroups>
</OspModelDescription>
"""

SYSTEM_STRUCTURE = """<?xml version="1.0" encoding="utf-8"?>
<OspSystemStructure xmlns="http://opensimulationplatform.com/MSMI/OSPSystemStructure" version="0.1">
  <StartTime>0.0</StartTime>
  <BaseStepSize>{step}</BaseStepSize>
  <Algorithm>fixedStep</Algorithm>
  <Simulators>
    <Simulator name="dp" source="DpCommandSource.fmu"/>
    <Simulator name="alloc" source="{fmu}"/>
  </Simulators>
  <Connections>
    <VariableGroupConnection>
      <VariableGroup simulator="dp" name="force_output"/>
      <VariableGroup simulator="alloc" name="force_command"/>
    </VariableGroupConnection>
  </Connections>
</OspSystemStructure>
"""


@pytest.fixture(scope="module")
def osp_system(fmu_path: Path, vessel: Vessel, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory with the allocator FMU and its OSP-IS file, a command source, and the system."""
    from pythonfmu import FmuBuilder

    d = tmp_path_factory.mktemp("osp")
    shutil.copy(fmu_path, d)
    shutil.copy(fmu_path.parent / f"{fmu_path.stem}_OspModelDescription.xml", d)
    script = d / "thrustalloc_test_dp_source.py"  # unique module name: FMUs share sys.modules
    script.write_text(SOURCE_FMU_SCRIPT, encoding="utf-8")
    FmuBuilder.build_FMU(script, dest=d)
    (d / "DpCommandSource_OspModelDescription.xml").write_text(SOURCE_OSP, encoding="utf-8")
    (d / "OspSystemStructure.xml").write_text(
        SYSTEM_STRUCTURE.format(step=vessel.sample_time, fmu=fmu_path.name), encoding="utf-8")
    return d


def test_osp_system_structure_connects_by_variable_groups(osp_system: Path, fmu_path: Path) -> None:
    ex = CosimExecution.from_osp_config_file(str(osp_system / "OspSystemStructure.xml"))
    slaves = {s.name.decode(): s.index for s in ex.slave_infos()}
    alloc = slaves["alloc"]
    vr = value_references(fmu_path)
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    assert ex.step(400)
    commanded = obs.last_real_values(alloc, [vr["tau.X"], vr["tau.Y"], vr["tau.N"]])
    achieved = obs.last_real_values(alloc, [vr["tauAchieved.X"], vr["tauAchieved.Y"], vr["tauAchieved.N"]])
    assert commanded == [6.0e4, 1.0e4, 2.0e5]  # arrived through the force_command group
    np.testing.assert_allclose(achieved, commanded, rtol=1e-3, atol=1.0)


HOST_C = r"""
/* A non-Python FMI host: libcosim's C API runs an OspSystemStructure.xml and prints real outputs. */
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef struct cosim_execution_s cosim_execution;
typedef struct cosim_observer_s cosim_observer;
typedef struct { char name[1024]; int index; } cosim_slave_info;

cosim_execution* cosim_osp_config_execution_create(const char* path, bool start_defined, int64_t start);
int cosim_execution_get_num_slaves(cosim_execution* e);
int cosim_execution_get_slave_infos(cosim_execution* e, cosim_slave_info* infos, size_t n);
cosim_observer* cosim_last_value_observer_create(void);
int cosim_execution_add_observer(cosim_execution* e, cosim_observer* o);
int cosim_execution_step(cosim_execution* e, int64_t steps);
int cosim_observer_slave_get_real(cosim_observer* o, int slave, const uint32_t* vr, size_t n, double* v);
const char* cosim_last_error_message(void);

int main(int argc, char** argv)
{
    if (argc < 5) { fprintf(stderr, "usage: %s SYSTEM.xml STEPS SIMULATOR VR...\n", argv[0]); return 2; }
    cosim_execution* e = cosim_osp_config_execution_create(argv[1], false, 0);
    if (!e) { fprintf(stderr, "error: %s\n", cosim_last_error_message()); return 1; }
    int n = cosim_execution_get_num_slaves(e), slave = -1;
    cosim_slave_info* infos = calloc((size_t)n, sizeof *infos);
    cosim_execution_get_slave_infos(e, infos, (size_t)n);
    for (int i = 0; i < n; i++) if (strcmp(infos[i].name, argv[3]) == 0) slave = infos[i].index;
    if (slave < 0) { fprintf(stderr, "no simulator %s\n", argv[3]); return 1; }
    cosim_observer* o = cosim_last_value_observer_create();
    cosim_execution_add_observer(e, o);
    if (cosim_execution_step(e, atoll(argv[2])) != 0) {
        fprintf(stderr, "step failed: %s\n", cosim_last_error_message()); return 1;
    }
    size_t nv = (size_t)(argc - 4);
    uint32_t* vr = calloc(nv, sizeof *vr);
    double* v = calloc(nv, sizeof *v);
    for (size_t i = 0; i < nv; i++) vr[i] = (uint32_t)strtoul(argv[4 + i], NULL, 10);
    if (cosim_observer_slave_get_real(o, slave, vr, nv, v) != 0) {
        fprintf(stderr, "read failed: %s\n", cosim_last_error_message()); return 1;
    }
    for (size_t i = 0; i < nv; i++) printf("%.17g\n", v[i]);
    return 0;
}
"""


def libpython() -> Path | None:
    name = sysconfig.get_config_var("LDLIBRARY")
    libdir = sysconfig.get_config_var("LIBDIR")
    if not name or not libdir or not str(name).endswith(".so") and ".so." not in str(name):
        return None
    p = Path(libdir) / str(name)
    return p if p.exists() else None


def site_packages() -> str:
    return sysconfig.get_paths()["purelib"]


@pytest.mark.skipif(shutil.which("gcc") is None or libpython() is None,
                    reason="needs gcc and a shared libpython")
def test_non_python_host_with_preloaded_libpython(osp_system: Path, fmu_path: Path, tmp_path: Path) -> None:
    import libcosimpy

    libdir = Path(libcosimpy.__file__).parent / "libcosimc"
    src = tmp_path / "host.c"
    src.write_text(HOST_C, encoding="utf-8")
    exe = tmp_path / "cosim_host"
    subprocess.run(["gcc", "-O1", "-o", str(exe), str(src), f"-L{libdir}", "-lcosimc", f"-Wl,-rpath,{libdir}"],
                   check=True, capture_output=True, timeout=120)
    vr = value_references(fmu_path)
    refs = [str(vr[n]) for n in ("tau.X", "tauAchieved.X", "tauAchieved.Y", "tauAchieved.N")]
    cmd = [str(exe), str(osp_system / "OspSystemStructure.xml"), "400", "alloc", *refs]
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONPATH", "PYTHONHOME")}
    # Without libpython the FMU's binary cannot even be loaded: the host must provide Python's symbols.
    bare = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert bare.returncode != 0 and "_Py" in bare.stdout + bare.stderr
    # FMU.md's recipe: preload libpython, and put the packages the FMU imports (numpy, daqp) on its path.
    env |= {"LD_PRELOAD": str(libpython()), "PYTHONPATH": site_packages()}
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    values = [float(x) for x in res.stdout.split()[-4:]]
    assert values[0] == 6.0e4
    np.testing.assert_allclose(values[1:], [6.0e4, 1.0e4, 2.0e5], rtol=1e-3, atol=1.0)
