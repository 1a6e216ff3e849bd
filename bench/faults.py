"""Benchmark: the single-drive fault matrix on the default scenario.

Every leg (1-4) fails to each fail-safe (float: bypass open, block: spool
centred) early (t = 2 s) and late (t = 7 s, after the torque step), in
20 s runs (a blocked leg's creep and bleed take tens of seconds to show).
A run is safe when the platform stays within the workspace + 0.5 deg, off
the end stops, the legs in service within [0.5 MPa, relief) and the failed
leg's chambers above twice the vapour pressure (metrics ``safety``).

Each case runs twice: over the direct link (the controller learns of the
fault ``[fault] diagnosis_delay_s`` after it) and over the lockstep CAN bus
(hil.run.run_lockstep on the virtual bus, at ``[hil] rate_hz``: the master
learns of it from the drive's status word or EMCY, as a real one would).
The CAN runs are as long as the direct ones (20 s): a blocked leg's bleed
needs them, and a lockstep run costs about 10 s here.

``--load-holding``: the drives are built with load-holding (pilot-operated
check) valves, which a "block" closes (``[fault] load_holding``): the
blocked cylinder is cut off from its valve and creeps only through the
piston. Either way the bench prints the creep of leg 1 blocked at 2 s, at
20 s, without and with them (``--creep-only``: just those two lines;
``--null-leakage 0.3``: with servo valves that leak 0.3 L/min at null;
``--vented``: the block also vents the valve's lines to tank, so the
closed checks stay shut, ``[cylinder] check_lines_vented``).
Prints one line per case and link, the creep, the CAN count, the direct
count last.
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from engine.batch import run_metrics, scenario_metadata, unsafe_reason  # noqa: E402
from engine.closed_loop import run_closed_loop  # noqa: E402
from engine.mcap_log import run_in_memory  # noqa: E402
from engine.metrics import compute_metrics  # noqa: E402
from engine.scenario import FaultConfig, Scenario, load_scenario  # noqa: E402
from hil.run import run_lockstep  # noqa: E402
from plant.config import ParameterError  # noqa: E402
from plant.model import SimulationError  # noqa: E402

TIMES_S = (2.0, 7.0)
DURATION_S = 20.0


def run_can(run: Scenario) -> tuple[str, str, dict[str, Any]]:
    """(status, reason, metrics) of a lockstep CAN run, as run_metrics gives them."""
    try:
        result = run_lockstep(run, run.hil, "virtual", show_progress=False)
    except SimulationError as exc:
        return "diverged", str(exc), {}
    m = compute_metrics(run_in_memory(result.run.rows, scenario_metadata(run, "vsc")))
    if m.get("safety", {}).get("safe", True):
        return "ok", "", m
    return "unsafe", unsafe_reason(m), m


def line(name: str, status: str, reason: str, m: dict[str, Any]) -> str:
    s = m.get("safety", {})
    rms = [m.get(a, {}).get("rms_error_pct_of_amplitude", float("nan"))
           for a in ("psi", "theta", "phi")]  # fmt: skip
    nan = float("nan")
    return (
        f"{name}: {'safe' if status == 'ok' else 'UNSAFE'} "
        f"rms {rms[0]:.2f}/{rms[1]:.2f}/{rms[2]:.2f} % "
        f"beyond_ws {s.get('beyond_workspace_deg', nan):.2f} deg "
        f"p {m.get('pressures', {}).get('min_mpa', nan):.2f}.."
        f"{m.get('pressures', {}).get('max_mpa', nan):.2f} MPa "
        f"in service >= {s.get('active_chamber_min_mpa', nan):.2f} MPa "
        f"{reason}"
    )


CREEP_LEG, CREEP_AT_S = 1, 2.0


def creep_mm(sc: Scenario, load_holding: bool) -> float:
    """Piston travel (mm) of leg 1 from its block at 2 s to the end of the run."""
    fault = FaultConfig(CREEP_LEG, CREEP_AT_S, "block", load_holding=load_holding)
    rows = run_closed_loop(dataclasses.replace(sc, fault=fault), show_progress=False).rows
    k = int(np.searchsorted(rows.t, CREEP_AT_S))
    return float(rows.legs[-1, CREEP_LEG - 1] - rows.legs[k, CREEP_LEG - 1]) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--load-holding",
        action="store_true",
        help="drives with load-holding valves (their block closes them)",
    )
    ap.add_argument("--creep-only", action="store_true", help="only the blocked leg's creep")
    ap.add_argument(
        "--null-leakage",
        type=float,
        default=None,
        metavar="L_PER_MIN",
        help="the servo valves' null leakage ([cylinder] null_leakage_l_per_min)",
    )
    ap.add_argument(
        "--vented",
        action="store_true",
        help="the block also vents the valve lines to tank ([cylinder] check_lines_vented)",
    )
    args = ap.parse_args()
    sc, _ = load_scenario(None)
    sc = dataclasses.replace(sc, duration_s=DURATION_S)
    cyl = sc.plant.cylinder
    if args.null_leakage is not None:
        try:
            cyl = dataclasses.replace(cyl, null_leakage_l_per_min=args.null_leakage)
        except ParameterError as exc:
            ap.error(f"--null-leakage: {exc}")
    cyl = dataclasses.replace(cyl, check_lines_vented=args.vented)
    sc = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, cylinder=cyl))
    creep = (creep_mm(sc, False), creep_mm(sc, True))
    creep_name = f"blocked_leg{CREEP_LEG}_creep_at_{DURATION_S:g}s"
    if args.creep_only:
        print(f"{creep_name}_load_holding: {creep[1]:.4f} mm")
        print(f"{creep_name}: {creep[0]:.4f} mm")
        return
    safe = {"direct": 0, "can": 0}
    total = 0
    for leg in range(1, 5):
        for valve in ("float", "block"):
            for t in TIMES_S:
                fault = FaultConfig(leg, t, valve, load_holding=args.load_holding)
                run = dataclasses.replace(sc, fault=fault)
                total += 1
                name = f"fault_leg{leg}_{valve}_at_{t:g}s"
                for link, result in (("direct", run_metrics(run)), ("can", run_can(run))):
                    status, reason, m = result
                    safe[link] += status == "ok"
                    print(line(name if link == "direct" else f"{name}_can", status, reason, m))
    print(f"{creep_name}: {creep[0]:.4f} mm")
    print(f"{creep_name}_load_holding: {creep[1]:.4f} mm")
    print(f"safe_fault_cases_can: {safe['can']} of {total}")
    print(f"safe_fault_cases: {safe['direct']} of {total}")


if __name__ == "__main__":
    main()
