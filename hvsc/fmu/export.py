"""Build the plant FMU with pythonfmu and check it with fmpy.

pythonfmu writes the model description from the slave class; FMI units are
not part of its API, so they are added afterwards (UnitDefinitions and a
``unit`` on every variable that has one) and the archive is rewritten. The
result must pass ``fmpy.validation.validate_fmu`` or the export fails.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import typing
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

from hvsc.outputs import write_atomic
from plant.params import PlantConfig

SCRIPT = Path(__file__).with_name("platform_plant.py")
WRAPPER = Path(__file__).with_name("fmi2_error_wrapper.c")
INNER_NAME = "libpythonfmu-export.so"
"""pythonfmu's library inside the FMU, beside the wrapper that loads it."""
PLANT_PACKAGE = Path(__file__).resolve().parents[2] / "plant"

#: SI base-unit exponents (and factor) of every unit the FMU uses (FMI 2.0 BaseUnit).
BASE_UNITS: dict[str, dict[str, str]] = {
    "rad": {"rad": "1"}, "rad/s": {"rad": "1", "s": "-1"}, "m": {"m": "1"},
    "Pa": {"kg": "1", "m": "-1", "s": "-2"}, "N.m": {"kg": "1", "m": "2", "s": "-2"},
    "N": {"kg": "1", "m": "1", "s": "-2"}, "N.s/m": {"kg": "1", "s": "-1"}, "kg": {"kg": "1"},
    "s": {"s": "1"}, "Hz": {"s": "-1"},
    "l/min": {"m": "3", "s": "-1", "factor": f"{1e-3 / 60:.17g}"},
}  # fmt: skip


class FmuExportError(RuntimeError):
    """The FMU could not be built or did not validate."""


def export_plant_fmu(
    config: PlantConfig, dest: Path, *, without_wrapper: bool = False
) -> list[str]:
    """Write the plant FMU to ``dest``; returns fmpy's validation problems (empty).

    The FMU's fmi2Error answers need its C wrapper (:func:`_build_wrapper`).
    Where it cannot be built (no C compiler, not Linux x86_64) the export
    fails with :class:`FmuExportError` before anything is written, unless
    ``without_wrapper``: then it writes an FMU with pythonfmu's library
    alone, which ends its instance with fmi2Fatal on a bad parameter and can
    abort its importer at exit, and says so on stderr."""
    from pythonfmu.builder import FmuBuilder

    from hvsc.fmu.platform_plant import CONFIG_ENV, UNITS

    missing = _wrapper_missing()
    if missing and not without_wrapper:
        raise FmuExportError(
            f"{missing}: the FMU's fmi2Error wrapper ({WRAPPER.name}) cannot be built, and "
            "without it a bad parameter ends the instance with fmi2Fatal; install gcc or set "
            "CC, or pass --without-wrapper to export it anyway"
        )
    if missing:
        print(
            f"hvsc fmu export: warning: {missing}, so the FMU is built without its fmi2Error "
            f"wrapper ({WRAPPER.name}): bad parameters end its instance with fmi2Fatal",
            file=sys.stderr,
        )
    with tempfile.TemporaryDirectory(prefix="hvsc-fmu-") as tmp:
        cfg = Path(tmp) / "plant_config.json"
        cfg.write_text(json.dumps(dataclasses.asdict(config), indent=1))
        code = Path(tmp) / "code" / "plant"  # the FMU carries the plant it runs
        code.mkdir(parents=True)
        for src in PLANT_PACKAGE.glob("*.py"):
            shutil.copy2(src, code / src.name)
        old = os.environ.get(CONFIG_ENV)
        os.environ[CONFIG_ENV] = str(cfg)
        try:
            built = FmuBuilder.build_FMU(SCRIPT, dest=tmp, project_files=[cfg, code])
        finally:
            if old is None:
                os.environ.pop(CONFIG_ENV, None)
            else:
                os.environ[CONFIG_ENV] = old
        _add_units(Path(built), dest, UNITS, config.simulation.step_s)
    from fmpy.validation import validate_fmu

    problems = validate_fmu(str(dest))
    if problems:
        dest.unlink(missing_ok=True)
        raise FmuExportError(f"{dest}: fmpy validation failed: {'; '.join(problems)}")
    return problems


def _add_units(src: Path, dest: Path, units: dict[str, str], step_s: float) -> None:
    with zipfile.ZipFile(src) as zin:
        root = ET.fromstring(zin.read("modelDescription.xml"))
        wrapper = _build_wrapper(root, src.parent)
        names = sorted(set(units.values()))
        defs = ET.Element("UnitDefinitions")
        for n in names:
            ET.SubElement(ET.SubElement(defs, "Unit", {"name": n}), "BaseUnit", BASE_UNITS[n])
        children = list(root)
        at = next(i for i, c in enumerate(children) if c.tag == "CoSimulation") + 1
        root.insert(at, defs)
        _add_initial_unknowns(root)
        limits = _limits()
        for var in root.iter("ScalarVariable"):
            unit = units.get(var.get("name", ""))
            real = var.find("Real")
            if unit and real is not None:
                real.set("unit", unit)
            lo_hi = limits.get(var.get("name", ""))
            if lo_hi and real is not None:
                real.set("min", f"{lo_hi[0]:.17g}")
                real.set("max", f"{lo_hi[1]:.17g}")
        exp = root.find("DefaultExperiment")
        if exp is None:  # the schema's place: before VendorAnnotations / ModelVariables
            exp = ET.Element("DefaultExperiment")
            tags = [c.tag for c in root]
            root.insert(min(tags.index(t) for t in ("VendorAnnotations", "ModelVariables")
                            if t in tags), exp)  # fmt: skip
        exp.set("stepSize", f"{max(step_s, 1e-3):.16g}")
        xml = ET.tostring(root, encoding="utf-8", xml_declaration=True)

        def write(tmp: Path) -> None:
            with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
                for item in zin.infolist():
                    data = xml if item.filename == "modelDescription.xml" else zin.read(item)
                    if wrapper and item.filename == wrapper[0]:  # pythonfmu's, renamed
                        zout.writestr(item, wrapper[1])
                        item = zipfile.ZipInfo(f"binaries/linux64/{INNER_NAME}", item.date_time)
                        item.compress_type, item.external_attr = zipfile.ZIP_DEFLATED, 0o755 << 16
                    zout.writestr(item, data)

        write_atomic(dest, write)  # a full disk: no half-written FMU under either name


def _compiler() -> str | None:
    """The C compiler the wrapper is built with: ``$CC``, else cc or gcc."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    return cc if cc and shutil.which(cc) else None


def _wrapper_missing() -> str:
    """Why the wrapper cannot be built here ("" when it can)."""
    if not (sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64")):
        return f"not Linux x86_64 ({sys.platform} {platform.machine()})"
    if _compiler() is None:
        return f"no C compiler ({os.environ.get('CC') or 'cc'} not found)"
    return ""


def _build_wrapper(root: ET.Element, tmp: Path) -> tuple[str, bytes] | None:
    """Compile fmi2_error_wrapper.c for this FMU: (the member it replaces, its bytes).

    Compiled here, not shipped prebuilt: 290 lines of C99 need only a C compiler,
    and a binary in the package would be an unreviewable blob. None when it
    cannot be built here (:func:`_wrapper_missing`; the export was asked to
    go on without it): the FMU then carries pythonfmu's library alone."""
    from hvsc.fmu.platform_plant import STATUS_VARIABLE

    cc = _compiler()
    if _wrapper_missing() or cc is None:
        return None
    model = root.find("CoSimulation")
    status = next(v for v in root.iter("ScalarVariable") if v.get("name") == STATUS_VARIABLE)
    out = tmp / "wrapper.so"
    cmd = [cc, "-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall",
           f"-DSTATUS_VR={int(status.get('valueReference', ''))}",
           f'-DINNER_NAME="{INNER_NAME}"', str(WRAPPER), "-o", str(out),
           "-ldl", "-lpthread"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        first = (proc.stderr.strip().splitlines() or ["(no message)"])[0]
        raise FmuExportError(f"{WRAPPER}: {cc} failed: {first}")
    assert model is not None
    return f"binaries/linux64/{model.get('modelIdentifier')}.so", out.read_bytes()


def _limits() -> dict[str, tuple[float, float]]:
    """min/max of the inputs and of each parameter (its field's physical Range)."""
    from hvsc.fmu.platform_plant import INPUT_RANGES, PARAMETERS

    classes = {f.name: f.type for f in dataclasses.fields(PlantConfig)}
    out = dict(INPUT_RANGES)
    for name, keys, _index, _unit, _why in PARAMETERS:
        cls = typing.get_type_hints(PlantConfig)[keys[0]] if keys[0] in classes else None
        r = getattr(cls, "RANGES", {}).get(keys[1])
        if r is not None:
            out[name] = (float(r.lo), float(r.hi))
    return out


#: What each output depends on at initialisation: the pose it starts at holds the payload,
#: so angles and pistons follow the initial angles, and pressures also the payload and
#: hydraulics (Plant.equilibrium). Angular velocities start at zero (no dependency).
INIT_DEPENDS = {
    "piston": ("psi_0", "theta_0", "phi_0"),
    "pressure": ("psi_0", "theta_0", "phi_0", "payload_mass_kg", "payload_com_x_m",
                 "payload_com_y_m", "payload_com_z_m", "supply_pressure_pa",
                 "rated_flow_l_per_min"),
}  # fmt: skip


def _init_dependencies(name: str) -> tuple[str, ...]:
    if name in ("psi", "theta", "phi"):
        return (f"{name}_0",)
    if name.startswith("x_"):
        return INIT_DEPENDS["piston"]
    if name.startswith("p_"):
        return INIT_DEPENDS["pressure"]
    return ()


def _add_initial_unknowns(root: ET.Element) -> None:
    """Outputs computed at initialisation (initial="calculated") are initial
    unknowns (FMI 2.0 section 2.2.8), with the parameters they follow from;
    pythonfmu lists none."""
    variables = list(root.iter("ScalarVariable"))
    index = {v.get("name"): i + 1 for i, v in enumerate(variables)}
    outputs = [v.get("name", "") for v in variables if v.get("causality") == "output"]
    structure = root.find("ModelStructure")
    if structure is None or not outputs:
        return
    old = structure.find("InitialUnknowns")
    if old is not None:
        structure.remove(old)
    unknowns = ET.Element("InitialUnknowns")
    for name in outputs:
        deps = " ".join(str(i) for i in sorted(index[d] for d in _init_dependencies(name)))
        ET.SubElement(unknowns, "Unknown", {"index": str(index[name]), "dependencies": deps})
    tags = [c.tag for c in structure]
    structure.insert(tags.index("Derivatives") + 1 if "Derivatives" in tags else
                     tags.index("Outputs") + 1 if "Outputs" in tags else 0, unknowns)  # fmt: skip
