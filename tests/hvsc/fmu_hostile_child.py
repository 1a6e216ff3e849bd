"""Child process of test_fmu_export: every parameter case, 100 hypothesis draws and
hostile steps and inputs against one plant FMU in one fmpy process. After each
case's seven calls an instance that answered fmi2Error is reset and run once
more (it must work). Prints one JSON object and exits normally."""

from __future__ import annotations

import json
import math
import sys

import hypothesis
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from hypothesis import strategies as st

BAD_VALUES = (math.nan, -1.0, 0.0, 1e308)
STATUS = {0: "ok", 1: "warning", 2: "discard", 3: "error", 4: "fatal", 5: "pending"}


def main() -> None:
    path = sys.argv[1]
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
                    if not inputs:
                        statuses.append("none")  # no call
                        continue
                    for n, v in inputs.items():
                        fmu.setReal([vr[n]], [v])
                elif call.startswith("doStep"):
                    fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=step)
                else:
                    getattr(fmu, call)()
                statuses.append("ok")
            except Exception as exc:  # fmpy's FMICallException: "... with status N (name)"
                statuses.append(str(exc).rsplit("(", 1)[-1].rstrip(").") or "exception")
        first_logs = list(logs)
        after_reset = []
        if "error" in statuses:  # FMI 2.0: after fmi2Error only fmi2Reset / fmi2FreeInstance
            for call in ("reset", "setupExperiment", "enterInitializationMode",
                         "exitInitializationMode", "doStep"):  # fmt: skip
                try:
                    if call == "setupExperiment":
                        fmu.setupExperiment(startTime=0.0)
                    elif call == "doStep":
                        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
                    else:
                        getattr(fmu, call)()
                    after_reset.append("ok")
                except Exception as exc:
                    after_reset.append(str(exc).rsplit("(", 1)[-1].rstrip(").") or "exception")
        fmu.terminate()
        fmu.freeInstance()
        return {"settings": settings, "step": step, "inputs": inputs or {},
                "statuses": statuses, "logs": first_logs, "after_reset": after_reset}  # fmt: skip

    out = [case({p: v}) for p in params for v in BAD_VALUES]
    random_cases: list[dict] = []

    @hypothesis.settings(max_examples=100, derandomize=True, database=None, deadline=None,
                         phases=[hypothesis.Phase.generate],
                         suppress_health_check=list(hypothesis.HealthCheck))  # fmt: skip
    @hypothesis.given(p=st.sampled_from(params), v=st.one_of(
        st.floats(), st.sampled_from(BAD_VALUES), st.floats(-10, 10),
        st.floats(1e-8, 1e9), st.floats(-1e6, -1e-3)))  # fmt: skip
    def draw(p: str, v: float) -> None:
        if len(random_cases) < 100:
            random_cases.append(case({p: v}))

    draw()
    out += random_cases
    out.append(case({}, step=1e9))
    out.append(case({}, step=math.nan))
    out.append(case({}, inputs={"tau_x": 1e308}))
    out.append(case({}, inputs={"u_1": math.nan}))
    out.append(case({}))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
