"""A controller from another tool: an FMI 2.0 co-simulation FMU, stepped by fmpy.

It sits behind the same interface as the VSC and the baselines
(:class:`controller.base.SampledController`), so the closed loop, the CAN
link, faults, logs and reports do not know the difference. Each control
cycle the FMU's inputs are set from the drive readings and the reference,
``fmi2DoStep(t_k, T)`` is called, and its outputs u_1..u_4 are the valve
commands of cycle k.

FMU variables (the names hvsc gives; a mapping file renames them):

=================  ======  =========================================
inputs             unit    meaning
=================  ======  =========================================
x_1 .. x_4         m       measured piston positions from mid-stroke
p_A_1 .. p_A_4     Pa      measured cap-side chamber pressures
p_B_1 .. p_B_4     Pa      measured rod-side chamber pressures
health_1 .. 4      1       1 drive up, 0 dropped (passive), -1 locked
psi_d, theta_d,    rad     reference angles
phi_d
psi_dot_d, ...     rad/s   reference rates
psi_ddot_d, ...    rad/s2  reference accelerations
=================  ======  =========================================

Outputs: u_1 .. u_4, valve commands (-1..1, clipped). An FMU need not read
every input, but each of its inputs must be one of these (or mapped to
one), and it must have all four outputs.

Mapping file (TOML, every table optional)::

    [inputs]            # hvsc name = FMU variable name
    x_1 = "pos[1]"
    [outputs]
    u_1 = "valve[1]"
    [parameters]        # FMU parameter = value, set before initialisation
    kp = 3.0e5

The FMU keeps its own state (an FMU's state is opaque); a new instance is
made by every :meth:`initial_state`, so every run starts fresh.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from controller import pythonfmu_guard
from controller.base import D, SampledController
from controller.estimator import E_SIZE
from plant.config import ConfigError, read_toml
from plant.model import SimulationError
from plant.types import F64

AXES = ("psi", "theta", "phi")
#: hvsc input name -> (source vector, index): "meas" (12,), "health" (4,), "ref" (9,).
INPUTS: dict[str, tuple[str, int]] = {
    **{f"x_{i + 1}": ("meas", i) for i in range(4)},
    **{f"p_A_{i + 1}": ("meas", 4 + i) for i in range(4)},
    **{f"p_B_{i + 1}": ("meas", 8 + i) for i in range(4)},
    **{f"health_{i + 1}": ("health", i) for i in range(4)},
    **{f"{a}_d": ("ref", k) for k, a in enumerate(AXES)},
    **{f"{a}_dot_d": ("ref", 3 + k) for k, a in enumerate(AXES)},
    **{f"{a}_ddot_d": ("ref", 6 + k) for k, a in enumerate(AXES)},
}
OUTPUTS = tuple(f"u_{i}" for i in range(1, 5))
LIBRARY_LOADED = False
"""Whether this process has loaded an FMU's binary (hvsc.cli then exits past its teardown)."""


class ControllerStepError(SimulationError):
    """The controller FMU failed a step: the run stops there (the log keeps what ran)."""


class FmuController(SampledController):
    """An FMI 2.0 co-simulation FMU as a sampled controller."""

    name = "fmu"

    def __init__(self, path: str | Path, period_s: float, mapping: str | Path | None = None):
        super().__init__(period_s)
        self.path = Path(path)
        self._where = str(self.path)
        self._md = _model_description(self.path)
        self._mapping = _read_mapping(mapping)
        self._in, self._out, self._params = self._bind()
        self.name = f"fmu:{self.path.name}"
        self._unzipped: str | None = None
        self._fmu: Any = None
        self._step = 0

    # -- checks before the run ------------------------------------------------
    def _bind(self) -> tuple[list[tuple[int, str, int]], list[int], list[tuple[int, float]]]:
        md = self._md
        by_name = {v.name: v for v in md.modelVariables}
        rename_in = self._mapping.get("inputs", {})
        rename_out = self._mapping.get("outputs", {})
        fmu_to_hvsc = {fmu_name: ours for ours, fmu_name in rename_in.items()}
        inputs = []
        for v in md.modelVariables:
            if v.causality != "input":
                continue
            ours = fmu_to_hvsc.get(v.name, v.name)
            if ours not in INPUTS:
                raise ConfigError(
                    self._where,
                    v.name,
                    "an FMU input hvsc has no signal for "
                    f"(known: {', '.join(INPUTS)}; rename it in a mapping file)",
                )
            if v.type != "Real":
                raise ConfigError(self._where, v.name, f"input of type {v.type}, not Real")
            vec, idx = INPUTS[ours]
            inputs.append((v.valueReference, vec, idx))
        outputs = []
        missing = []
        for ours in OUTPUTS:
            fmu_name = rename_out.get(ours, ours)
            v = by_name.get(fmu_name)
            if v is None or v.causality != "output" or v.type != "Real":
                missing.append(fmu_name)
            else:
                outputs.append(v.valueReference)
        if missing:
            raise ConfigError(self._where, ", ".join(missing),
                              "missing: the FMU needs Real outputs u_1..u_4 (the valve "
                              "commands), or a mapping file that names its own")  # fmt: skip
        params = []
        for name, value in self._mapping.get("parameters", {}).items():
            v = by_name.get(name)
            if v is None or v.causality != "parameter" or v.type != "Real":
                raise ConfigError(self._where, name, "not a Real parameter of the FMU")
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ConfigError(self._where, name, f"must be a finite number, got {value!r}")
            params.append((v.valueReference, float(value)))
        return inputs, outputs, params

    # -- the controller interface ---------------------------------------------
    def initial_state(self, q0: F64 | None = None) -> F64:
        """A fresh FMU instance, initialised at t = 0 (the state vector itself is unused)."""
        from fmpy.fmi2 import FMU2Slave

        self.close()
        self._unzipped = tempfile.mkdtemp(prefix="hvsc-fmu-")
        from fmpy import extract

        extract(str(self.path), self._unzipped)
        global LIBRARY_LOADED
        LIBRARY_LOADED = True
        cs = self._md.coSimulation
        fmu = FMU2Slave(guid=self._md.guid, unzipDirectory=self._unzipped,
                        modelIdentifier=cs.modelIdentifier, instanceName="controller")  # fmt: skip
        try:
            fmu.instantiate()
            pythonfmu_guard.after_instantiate(self._unzipped, fmu.dll._name)
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            for vr, value in self._params:
                fmu.setReal([vr], [value])
            fmu.exitInitializationMode()
        except Exception as exc:  # fmpy raises FMICallException, OSError, ...
            raise ConfigError(self._where, "", f"the FMU failed to initialise: {exc}") from None
        self._fmu = fmu
        self._step = 0
        return np.zeros(E_SIZE)

    def step(self, state: F64, meas: F64, ref: F64, health: F64, u_out: F64, diag: F64) -> None:
        sources = {"meas": meas, "health": health, "ref": ref}
        vrs = [vr for vr, _, _ in self._in]
        values = [float(sources[vec][i]) for _, vec, i in self._in]
        t = self._step * self.period_s
        try:
            if vrs:
                self._fmu.setReal(vrs, values)
            self._fmu.doStep(currentCommunicationPoint=t, communicationStepSize=self.period_s)
            u = self._fmu.getReal(self._out)
        except Exception as exc:
            raise ControllerStepError(
                f"controller FMU {self.path.name}: step at t = {t:.6f} s failed ({exc})"
            ) from None
        self._step += 1
        for i in range(4):
            v = float(u[i])
            if not math.isfinite(v):
                raise ControllerStepError(
                    f"controller FMU {self.path.name}: output u_{i + 1} = {v} at t = {t:.6f} s"
                )
            u_out[i] = min(1.0, max(-1.0, v)) if health[i] > 0.0 else 0.0
        diag[:] = 0.0
        diag[D.u : D.u + 4] = u_out
        diag[D.mode] = 0.0
        diag[D.status] = 0.0

    def describe(self) -> dict[str, object]:
        return {**super().describe(), "fmu": str(self.path),
                "model_name": self._md.modelName, "mapping": self._mapping}  # fmt: skip

    def close(self) -> None:
        if getattr(self, "_fmu", None) is not None:
            try:
                self._fmu.terminate()
                self._fmu.freeInstance()
            except Exception:  # noqa: BLE001 - a broken FMU must not mask the run's result
                pass
            self._fmu = None
        unzipped = getattr(self, "_unzipped", None)
        if unzipped:
            shutil.rmtree(unzipped, ignore_errors=True)
            self._unzipped = None

    def __del__(self) -> None:
        self.close()


MAX_FMU_MEMBERS = 10_000
"""Files an FMU archive may hold (binaries for a few platforms, sources, resources)."""
MAX_FMU_UNCOMPRESSED_BYTES = 256 * 2**20
"""What an FMU may unpack to, in all (it is extracted to a temporary folder per run)."""
MAX_MODEL_DESCRIPTION_BYTES = 16 * 2**20
"""modelDescription.xml, read into memory whole."""


def check_archive(path: Path) -> None:
    """Refuse an FMU whose archive is too large to unpack (a zip bomb, a 1 GiB
    resource) from its central directory alone, before a byte is inflated.
    zipfile never inflates a member beyond the size the directory declares."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            members = z.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise ConfigError(str(path), "", f"not a valid FMU ({_one_line(exc)})") from None
    if len(members) > MAX_FMU_MEMBERS:
        raise ConfigError(
            str(path), "", f"{len(members)} files in the archive, more than {MAX_FMU_MEMBERS}"
        )
    total = sum(m.file_size for m in members)
    if total > MAX_FMU_UNCOMPRESSED_BYTES:
        big = max(members, key=lambda m: m.file_size)
        raise ConfigError(
            str(path), "",
            f"unpacks to {total} bytes, more than {MAX_FMU_UNCOMPRESSED_BYTES} (largest: "
            f"{big.filename}, {big.file_size} bytes)",
        )  # fmt: skip
    md = [m for m in members if m.filename == "modelDescription.xml"]
    if md and md[0].file_size > MAX_MODEL_DESCRIPTION_BYTES:
        raise ConfigError(
            str(path), "modelDescription.xml",
            f"{md[0].file_size} bytes, more than {MAX_MODEL_DESCRIPTION_BYTES}",
        )  # fmt: skip


def _fmi_version(path: Path) -> str:
    """The fmiVersion attribute, read before fmpy validates against the FMI 2.0 schema
    (so that an FMI 1.0 or 3.0 FMU is named as such, not as a schema error)."""
    import zipfile
    from xml.etree import ElementTree as ET

    try:
        with zipfile.ZipFile(path) as z:
            root = ET.fromstring(z.read("modelDescription.xml"))
    except (zipfile.BadZipFile, KeyError, ET.ParseError, OSError) as exc:
        raise ConfigError(str(path), "", f"not a valid FMU ({_one_line(exc)})") from None
    return root.get("fmiVersion", "?")


def _one_line(exc: BaseException) -> str:
    text = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return text[:300] or type(exc).__name__


def _model_description(path: Path) -> Any:
    from fmpy import read_model_description

    if not path.is_file():
        raise ConfigError(str(path), "", "controller FMU not found")
    check_archive(path)
    version = _fmi_version(path)
    if version != "2.0":
        raise ConfigError(str(path), "fmiVersion", f"{version}: only FMI 2.0 is supported")
    try:
        md = read_model_description(str(path), validate=True)
    except Exception as exc:  # schema errors, inconsistent variables
        raise ConfigError(str(path), "", f"not a valid FMU ({_one_line(exc)})") from None
    if md.coSimulation is None:
        raise ConfigError(str(path), "", "a model-exchange FMU: hvsc steps co-simulation FMUs")
    return md


def _read_mapping(path: str | Path | None) -> dict[str, dict[str, Any]]:
    if path is None:
        return {}
    data = read_toml(path)
    for key, table in data.items():
        if key not in ("inputs", "outputs", "parameters"):
            raise ConfigError(str(path), key, "unknown table (inputs, outputs, parameters)")
        if not isinstance(table, dict):
            raise ConfigError(str(path), key, f"must be a table ([{key}] with name = value "
                              f"lines), got {type(table).__name__} {table!r:.40}")  # fmt: skip
    for table, known in (("inputs", INPUTS), ("outputs", OUTPUTS)):
        for ours, theirs in data.get(table, {}).items():
            if ours not in known:
                raise ConfigError(str(path), f"{table}.{ours}", f"not an hvsc {table[:-1]} name")
            if not isinstance(theirs, str):
                raise ConfigError(str(path), f"{table}.{ours}", "must be the FMU variable name")
    return data
