"""Child process of test_pythonfmu_guard: the Python API user's way of running a
controller FMU built with plain pythonfmu. It makes and frees four instances, one
after another, through controller.fmu.FmuController, and exits normally (no
os._exit, unlike hvsc's command line).

After each instance it prints the references the garbage collector finds to the
model module's namespace less the namespace's reference count (a constant when no
reference is lost), one JSON list: pythonfmu's findClass loses one per instance."""

from __future__ import annotations

import gc
import json
import sys

from controller.fmu import FmuController

INSTANCES = 4


def found_less_counted(module_name: str) -> int:
    d = sys.modules[module_name].__dict__
    gc.collect()
    found = sum(sum(1 for x in gc.get_referents(r) if x is d) for r in gc.get_referrers(d))
    return found - sys.getrefcount(d)


def main() -> None:
    controller = FmuController(sys.argv[1], 1e-3)
    figures = []
    for _ in range(INSTANCES):
        controller.initial_state()
        controller.close()
        figures.append(found_less_counted(sys.argv[2]))
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
