"""Child process of test_fmu_export: every parameter case and random draws against
one plant FMU in one fmpy process; prints one JSON object and ends with os._exit
(pythonfmu 0.7.0's library teardown aborts at interpreter exit now and then, for
its simplest FMU too: see test_the_fmu_survives_hostile_parameters_in_one_process)."""

from __future__ import annotations

import json
import math
import os
import random
import sys

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

BAD_VALUES = (math.nan, -1.0, 0.0, 1e308)
STATUS = {0: "ok", 1: "warning", 2: "discard", 3: "error", 4: "fatal", 5: "pending"}


def main() -> None:
    path, seed = sys.argv[1], int(sys.argv[2])
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    params = [v.name for v in md.modelVariables if v.causality == "parameter"]
    unzipped = extract(path)
    logs: list[tuple[str, str]] = []

    @fmi2CallbackLoggerTYPE
    def logger(env, name, status, category, message):  # noqa: ANN001
        logs.append((STATUS.get(status, str(status)), message.decode("utf-8", "replace")))

    from ctypes import byref

    from fmpy.fmi2 import defaultCallbacks
    from fmpy.logging import addLoggerProxy

    callbacks = fmi2CallbackFunctions()
    callbacks.logger = logger
    callbacks.allocateMemory = defaultCallbacks.allocateMemory
    callbacks.freeMemory = defaultCallbacks.freeMemory
    addLoggerProxy(byref(callbacks))  # formats the variadic message as fmpy's own logger does

    def case(settings: dict[str, float], step: float = 1e-3,
             inputs: dict[str, float] | None = None) -> dict:  # fmt: skip
        logs.clear()
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, instanceName="p",
                        modelIdentifier=md.coSimulation.modelIdentifier)  # fmt: skip
        fmu.instantiate(callbacks=callbacks, loggingOn=True)  # else pythonfmu logs nothing
        statuses = []
        for call in ("setupExperiment", "enterInitializationMode", "set", "exitInitializationMode",
                     "inputs", "doStep", "doStep2"):  # fmt: skip
            try:
                if call == "setupExperiment":
                    fmu.setupExperiment(startTime=0.0)
                elif call == "set":
                    for n, v in settings.items():
                        fmu.setReal([vr[n]], [v])
                elif call == "inputs":
                    for n, v in (inputs or {}).items():
                        fmu.setReal([vr[n]], [v])
                elif call.startswith("doStep"):
                    fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=step)
                else:
                    getattr(fmu, call)()
                statuses.append("ok")
            except Exception as exc:  # fmpy's FMICallException: "... with status N (name)"
                statuses.append(str(exc).rsplit("(", 1)[-1].rstrip(").") or "exception")
        fmu.terminate()
        fmu.freeInstance()
        return {"settings": settings, "step": step, "inputs": inputs or {},
                "statuses": statuses, "logs": list(logs)}  # fmt: skip

    out = [case({p: v}) for p in params for v in BAD_VALUES]
    rng = random.Random(seed)
    for _ in range(100):
        p = rng.choice(params)
        v = rng.choice([rng.uniform(-10, 10), 10 ** rng.uniform(-8, 9), -(10 ** rng.uniform(-3, 6)),
                        rng.choice(BAD_VALUES)])  # fmt: skip
        out.append(case({p: v}))
    out.append(case({}, step=1e9))
    out.append(case({}, step=math.nan))
    out.append(case({}, inputs={"tau_x": 1e308}))
    out.append(case({}, inputs={"u_1": math.nan}))
    out.append(case({}))
    print(json.dumps(out))
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
