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
import tempfile
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

from plant.params import PlantConfig

SCRIPT = Path(__file__).with_name("platform_plant.py")


class FmuExportError(RuntimeError):
    """The FMU could not be built or did not validate."""


def export_plant_fmu(config: PlantConfig, dest: Path) -> list[str]:
    """Write the plant FMU to ``dest``; returns fmpy's validation problems (empty)."""
    from pythonfmu.builder import FmuBuilder

    from hvsc.fmu.platform_plant import CONFIG_ENV, UNITS

    with tempfile.TemporaryDirectory(prefix="hvsc-fmu-") as tmp:
        cfg = Path(tmp) / "plant_config.json"
        cfg.write_text(json.dumps(dataclasses.asdict(config), indent=1))
        old = os.environ.get(CONFIG_ENV)
        os.environ[CONFIG_ENV] = str(cfg)
        try:
            built = FmuBuilder.build_FMU(SCRIPT, dest=tmp, project_files=[cfg])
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
        names = sorted(set(units.values()))
        defs = ET.Element("UnitDefinitions")
        for n in names:
            ET.SubElement(defs, "Unit", {"name": n})
        children = list(root)
        at = next(i for i, c in enumerate(children) if c.tag == "CoSimulation") + 1
        root.insert(at, defs)
        _add_initial_unknowns(root)
        for var in root.iter("ScalarVariable"):
            unit = units.get(var.get("name", ""))
            real = var.find("Real")
            if unit and real is not None:
                real.set("unit", unit)
        exp = root.find("DefaultExperiment")
        if exp is None:  # the schema's place: before VendorAnnotations / ModelVariables
            exp = ET.Element("DefaultExperiment")
            tags = [c.tag for c in root]
            root.insert(min(tags.index(t) for t in ("VendorAnnotations", "ModelVariables")
                            if t in tags), exp)  # fmt: skip
        exp.set("stepSize", f"{max(step_s, 1e-3):.16g}")
        xml = ET.tostring(root, encoding="utf-8", xml_declaration=True)
        tmp = dest.with_name(f".{dest.name}.tmp")
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
            for item in zin.infolist():
                data = xml if item.filename == "modelDescription.xml" else zin.read(item)
                zout.writestr(item, data)
    os.replace(tmp, dest)


def _add_initial_unknowns(root: ET.Element) -> None:
    """Outputs computed at initialisation (initial="calculated") are initial
    unknowns (FMI 2.0 section 2.2.8); pythonfmu does not list them."""
    variables = list(root.iter("ScalarVariable"))
    outputs = [i + 1 for i, v in enumerate(variables) if v.get("causality") == "output"]
    structure = root.find("ModelStructure")
    if structure is None or not outputs or structure.find("InitialUnknowns") is not None:
        return
    unknowns = ET.Element("InitialUnknowns")
    for index in outputs:
        ET.SubElement(unknowns, "Unknown", {"index": str(index), "dependencies": ""})
    tags = [c.tag for c in structure]
    structure.insert(tags.index("Derivatives") + 1 if "Derivatives" in tags else
                     tags.index("Outputs") + 1 if "Outputs" in tags else 0, unknowns)  # fmt: skip
