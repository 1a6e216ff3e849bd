"""Child process of test_fmu_export: an ordinary fmpy importer that holds four plant
FMU instances at once, steps them, frees them and exits normally (no os._exit).

After each fmi2Instantiate it counts the references to the model module's
namespace that the garbage collector can see, less the dict's reference count
(a constant offset when the count is right). Prints one JSON object:
{"unaccounted": [one per instance], "steps": ...}. pythonfmu's findClass took one
reference too many per instance (issue 24): the figure grew by one per instance,
and at interpreter exit the dict was freed while still in use, so the importer
aborted now and then with "corrupted double-linked list". Its exit status also
shows the second cause of that abort: pythonfmu's library destructor resetting its
static Python state after the exit handlers had freed it (hvsc/fmu/fmi2_error_wrapper.c
releases it first)."""

from __future__ import annotations

import gc
import json
import sys

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

INSTANCES = 4
STEPS = 20


def unaccounted(d: dict) -> int:
    """References the GC finds to ``d`` minus its reference count (``d`` held here)."""
    gc.collect()
    found = sum(sum(1 for x in gc.get_referents(r) if x is d) for r in gc.get_referrers(d))
    return found - (sys.getrefcount(d) - 1)


def main() -> None:
    path = sys.argv[1]
    md = read_model_description(path)
    unzipped = extract(path)
    fmus, unaccounted_refs = [], []
    for i in range(INSTANCES):
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, instanceName=f"p{i}",
                        modelIdentifier=md.coSimulation.modelIdentifier)  # fmt: skip
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmus.append(fmu)
        unaccounted_refs.append(unaccounted(sys.modules["platform_plant"].__dict__))
    steps = 0
    for k in range(STEPS):
        for fmu in fmus:
            fmu.doStep(currentCommunicationPoint=k * 1e-3, communicationStepSize=1e-3)
            steps += 1
    for fmu in fmus:
        fmu.terminate()
        fmu.freeInstance()
    print(json.dumps({"unaccounted": unaccounted_refs, "steps": steps}))


if __name__ == "__main__":
    main()
