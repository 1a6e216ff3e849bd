"""Benchmark: the operating envelope of the default machine.

1. The default sines at 3 Hz on every axis (10 s): the load-time flow
   margin (engine.envelope) and what the run does with it: the lowest
   chamber, cycles with a chamber below 0.5 MPa and at vapour pressure,
   cycles with a valve command at its limit.
   Without the reference governor (``sines_3hz_*``) and with it
   (``governed_3hz_*``: its smallest time scale, the time it governed and
   the tracking error against the governed reference).
2. A start at rest 1.5 / -1.0 / 2.0 deg off the reference
   (``initial_pose_deg``): the lowest chamber and the saturated allocations.
3. The default run with and without the governor: identical rows or not.

Prints one ``name: value unit`` line per figure, the governed 3 Hz run's
lowest chamber last.
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses  # noqa: E402

import numpy as np  # noqa: E402

from controller.base import REFERENCE, D  # noqa: E402
from controller.governor import GOVERNOR_ROW  # noqa: E402
from engine.closed_loop import reference_samples, run_closed_loop  # noqa: E402
from engine.envelope import leg_demands  # noqa: E402
from engine.mcap_log import LogBlock  # noqa: E402
from engine.scenario import load_scenario  # noqa: E402
from plant.state import STATE, S  # noqa: E402

OFF_START_DEG = (1.5, -1.0, 2.0)


def chamber_figures(name: str, rows: LogBlock, vapour_pa: float) -> float:
    p = rows.x[:, S.pa : S.pb + 4]
    print(f"{name}_min_chamber: {p.min() / 1e6:.3f} MPa")
    print(f"{name}_cycles_below_0.5_mpa: {int(np.sum((p < 0.5e6).any(axis=1)))} cycles")
    print(f"{name}_vapour_cycles: {int(np.sum((p <= vapour_pa).any(axis=1)))} cycles")
    return float(p.min() / 1e6)


def main() -> None:
    sc, _ = load_scenario(None)
    vapour = sc.plant.cylinder.vapour_pressure_pa

    off = dataclasses.replace(sc, initial_pose_deg=OFF_START_DEG)
    r = run_closed_loop(off, show_progress=False)
    chamber_figures("off_reference_start", r.rows, vapour)
    sat = int(np.sum(r.rows.diag[:, D.status] == 1))
    print(f"off_reference_start_saturated_allocations: {sat} cycles")

    fast = dataclasses.replace(
        sc, reference=dataclasses.replace(sc.reference, frequency_hz=(3.0, 3.0, 3.0))
    )
    t, ref = reference_samples(fast)
    margin = min(d.flow_margin for d in leg_demands(fast, t, ref))
    print(f"sines_3hz_flow_margin_min: {margin:.2f} (available / needed)")
    lowest = 0.0
    for name, on in (("sines_3hz", False), ("governed_3hz", True)):
        run = dataclasses.replace(fast, governor=dataclasses.replace(fast.governor, enabled=on))
        r = run_closed_loop(run, show_progress=False)
        valve = np.abs(r.rows.diag[:, D.u : D.u + 4]) >= 1.0
        print(f"{name}_valve_at_limit: {100.0 * valve.any(axis=1).mean():.2f} % of cycles")
        e = np.degrees(np.abs(r.rows.x[:, STATE.slice("q")] - r.rows.ref[:, REFERENCE.slice("q")]))
        print(f"{name}_max_error: {e.max():.3f} deg")
        rms = 100 * np.sqrt(np.mean(e**2, axis=0)) / np.asarray(sc.reference.amplitude_deg)
        print(f"{name}_rms_error: {rms[0]:.3f}/{rms[1]:.3f}/{rms[2]:.3f} % of amplitude")
        s = r.rows.governor[:, GOVERNOR_ROW.at.scale]
        print(f"{name}_min_time_scale: {s.min():.3f}")
        print(f"{name}_time_governed: {np.count_nonzero(s < 1.0) * run.period_s:.2f} s")
        lag = t[-1] - r.rows.governor[-1, GOVERNOR_ROW.at.t_ref]
        print(f"{name}_reference_lag_at_end: {lag:.2f} s")
        lowest = chamber_figures(name, r.rows, vapour)
    on = run_closed_loop(sc, show_progress=False).rows
    off_sc = dataclasses.replace(sc, governor=dataclasses.replace(sc.governor, enabled=False))
    off_rows = run_closed_loop(off_sc, show_progress=False).rows
    same = all(np.array_equal(getattr(on, f), getattr(off_rows, f)) for f in ("x", "ref", "u"))
    print(f"default_run_identical_with_governor: {'yes' if same else 'no'}")
    print(f"governed_3hz_lowest_chamber: {lowest:.3f} MPa")


if __name__ == "__main__":
    main()
