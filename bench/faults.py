"""Benchmark: the single-drive fault matrix on the default scenario.

Every leg (1-4) fails to each fail-safe (float: bypass open, block: spool
centred) early (t = 2 s) and late (t = 7 s, after the torque step), in
20 s runs (a blocked leg's creep and bleed take tens of seconds to show).
A run is safe when the platform stays within the workspace + 0.5 deg, off
the end stops, the legs in service within [0.5 MPa, relief) and the failed
leg's chambers above twice the vapour pressure (metrics ``safety``).
Prints one line per case and the number of safe cases last.
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses  # noqa: E402

from engine.batch import run_metrics  # noqa: E402
from engine.scenario import FaultConfig, load_scenario  # noqa: E402

TIMES_S = (2.0, 7.0)
DURATION_S = 20.0


def main() -> None:
    sc, _ = load_scenario(None)
    sc = dataclasses.replace(sc, duration_s=DURATION_S)
    safe = 0
    total = 0
    for leg in range(1, 5):
        for valve in ("float", "block"):
            for t in TIMES_S:
                run = dataclasses.replace(sc, fault=FaultConfig(leg, t, valve))
                status, reason, m = run_metrics(run)
                total += 1
                s = m.get("safety", {})
                ok = status == "ok"
                safe += ok
                rms = [m.get(a, {}).get("rms_error_pct_of_amplitude", float("nan"))
                       for a in ("psi", "theta", "phi")]  # fmt: skip
                print(
                    f"fault_leg{leg}_{valve}_at_{t:g}s: {'safe' if ok else 'UNSAFE'} "
                    f"rms {rms[0]:.2f}/{rms[1]:.2f}/{rms[2]:.2f} % "
                    f"beyond_ws {s.get('beyond_workspace_deg', float('nan')):.2f} deg "
                    f"p {m.get('pressures', {}).get('min_mpa', float('nan')):.2f}.."
                    f"{m.get('pressures', {}).get('max_mpa', float('nan')):.2f} MPa "
                    f"in service >= {s.get('active_chamber_min_mpa', float('nan')):.2f} MPa "
                    f"{reason}"
                )
    print(f"safe_fault_cases: {safe} of {total}")


if __name__ == "__main__":
    main()
