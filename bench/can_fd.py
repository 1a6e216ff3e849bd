"""Benchmark: CAN FD against classic CAN (``[hil] bus``, docs/can_fd.md).

Prints the configured bus load of the cyclic traffic (four drives, the
master's heartbeat and audit) for classic CAN at 500 Hz and 1 kHz and CAN FD
(1 Mbit/s arbitration, 5 Mbit/s data) at 1 kHz; then the default scenario in
lockstep (python-can virtual bus, no run log) over classic CAN at 500 Hz and
over CAN FD at 1 kHz: tracking (RMS error per axis), measured bus load, the
frames the master did not take, and the real-time factor of each (wall
clock, and CPU time of the process, which a shared machine disturbs less).
Headline last: the FD bus load at 1 kHz.

Run: python bench/can_fd.py [--duration S]
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from controller.base import REFERENCE  # noqa: E402
from engine.hil_params import HilParams  # noqa: E402
from engine.scenario import load_scenario  # noqa: E402
from hil.run import configured_load, run_lockstep, with_rate  # noqa: E402
from plant.state import STATE  # noqa: E402

DATA_BITRATE = 5e6


def lockstep(sc, hil: HilParams, name: str) -> None:  # type: ignore[no-untyped-def]
    sc = with_rate(sc, hil.rate_hz)
    run_lockstep(dataclasses.replace(sc, duration_s=0.05), hil, show_progress=False)  # warm-up
    t0, c0 = time.perf_counter(), time.process_time()
    r = run_lockstep(sc, hil, show_progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    s = r.summary()
    e = r.run.rows.x[:, STATE.slice("q")] - r.run.rows.ref[:, REFERENCE.slice("q")]
    rms = np.degrees(np.sqrt(np.mean(e**2, axis=0)))
    for axis, v in zip(("psi", "theta", "phi"), rms, strict=True):
        print(f"{name}_rms_error_{axis}: {v:.5f} deg")
    print(f"{name}_bus_load_measured: {s['bus_load_measured_pct']:.1f} %")
    bad = sum(v for k, v in s["frames_by_class"].items() if k != "valid")
    print(f"{name}_frames_not_valid: {bad} frames")
    print(f"{name}_sync_to_tpdo_max: {s['sync_to_tpdo_max_us']:.0f} us")
    print(f"{name}_real_time_factor: {sc.duration_s / wall:.1f} x")
    print(f"{name}_cpu_real_time_factor: {sc.duration_s / cpu:.1f} x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=None, help="lockstep run length (s)")
    args = ap.parse_args()
    classic = HilParams()
    fd = HilParams(bus="fd", data_bitrate=DATA_BITRATE, rate_hz=1000.0)
    classic_500 = configured_load(500.0, classic)
    classic_1k = configured_load(1000.0, classic)
    fd_1k = configured_load(1000.0, fd)
    print(f"classic_bus_load_500hz: {100 * classic_500:.1f} %")
    print(f"classic_bus_load_1khz: {100 * classic_1k:.1f} %")
    print(f"fd_bus_load_500hz: {100 * configured_load(500.0, fd):.1f} %")
    sc, _ = load_scenario(None)
    if args.duration:
        sc = dataclasses.replace(sc, duration_s=args.duration)
    lockstep(sc, classic, "classic_500hz")
    lockstep(sc, fd, "fd_1khz")
    print(f"fd_bus_load_1khz: {100 * fd_1k:.1f} %")


if __name__ == "__main__":
    main()
