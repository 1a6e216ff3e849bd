"""Benchmark: real time at 1 kHz over SocketCAN, cyclictest's way.

The controller (this process) and the drive side (its own process) talk
over ``vcan0`` at --rate Hz (default 1000; classic CAN, which vcan carries
without a bit rate: the model's bus-load check, 137 % of 1 Mbit/s at 1 kHz,
does not apply to it, so it is not asked; ``--fd``: the CAN FD mapping,
``[hil] bus = "fd"``, vcan0 with mtu 72, 45 % of 1/5 Mbit/s at 1 kHz). Printed: how late each cycle
started against its absolute schedule (p50/p99/max, us: cyclictest's
latency), overruns per minute (a cycle whose TPDOs were not all in, or whose
work ended after the next cycle was due), SYNC-to-last-TPDO; beside them, in
the same run and machine, the plain timer: a loop sleeping until each 1 ms
deadline and doing nothing else (time.sleep to the deadline, as
clock_nanosleep would), which bounds what any loop here can hold.

Where the kernel has no vcan0 (this host), the benchmark runs itself inside
the SocketCAN VM (hvsc.vm: kernels compiled on the host first); in the VM,
or wherever vcan0 exists, it runs directly. ``--bus virtual`` runs it on
python-can's virtual bus (threads) instead.
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import argparse  # noqa: E402
import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import io  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

VCAN = Path("/sys/class/net/vcan0")


def plain_timer_late_us(period_s: float, seconds: float) -> np.ndarray:
    """A 1/period loop that only sleeps until each absolute deadline: how late it woke (us)."""
    n = max(1, int(seconds / period_s))
    start = time.perf_counter() + 0.01
    late = np.zeros(n)
    for k in range(n):
        t = start + k * period_s
        left = t - time.perf_counter()
        if left > 0:
            time.sleep(left)
        late[k] = time.perf_counter() - t
    return np.maximum(late, 0.0) * 1e6


def run_here(rate_hz: float, seconds: float, bus: str, fd: bool = False) -> None:
    from engine.scenario import load_scenario
    from hil.realtime import run_realtime

    with tempfile.TemporaryDirectory() as tmp:
        scen = Path(tmp) / "rt.toml"
        scen.write_text(f"duration_s = {seconds}\n" + ('[hil]\nbus = "fd"\n' if fd else ""))
        sc, base = load_scenario(scen)
        sc = dataclasses.replace(sc, period_s=1.0 / rate_hz)
        timer = plain_timer_late_us(1.0 / rate_hz, seconds)
        r = run_realtime(sc, dataclasses.replace(sc.hil, rate_hz=rate_hz), bus,
                         base_dir=str(base), out_dir=Path(tmp), scenario_file=scen)  # fmt: skip
    s = r.summary()
    run_min = s["cycles"] / rate_hz / 60.0
    print(f"bus: {bus} ({'CAN FD' if fd else 'classic'}) at {rate_hz:g} Hz for {seconds:g} s")
    print(f"timer_latency_p50: {np.percentile(timer, 50):.0f} us")
    print(f"timer_latency_p99: {np.percentile(timer, 99):.0f} us")
    print(f"timer_latency_max: {timer.max():.0f} us")
    print(f"timer_late_over_period_per_min: {(timer > 1e6 / rate_hz).sum() / run_min:.0f} /min")
    print(f"realtime_cycles: {s['cycles']} cycles")
    tpdo = [s[f"sync_to_tpdo_{q}_us"] for q in ("median", "p99", "max")]
    for q, v in zip(("p50", "p99", "max"), tpdo, strict=True):
        print(f"realtime_sync_to_tpdo_{q}: " + ("none" if v is None else f"{v:.0f} us"))
    print(f"realtime_schedule_slips: {s['schedule_slips']} stalls")
    print(f"realtime_overruns_per_min: {s['overruns_per_min']:.0f} /min")
    print(f"realtime_cycle_latency_p50: {s['cycle_latency_p50_us']:.0f} us")
    print(f"realtime_cycle_latency_max: {s['cycle_latency_max_us']:.0f} us")
    print(f"realtime_cycle_latency_p99: {s['cycle_latency_p99_us']:.0f} us")


def run_in_the_vm(argv: list[str], rate_hz: float, seconds: float) -> int:
    """The benchmark inside the VM; meanwhile this (the real) host's own
    plain timer at the same rate, for as long as the VM runs (its boot
    included): the host's timer under the same load, the emulator's among it."""
    import threading

    from hvsc.vm.kernels import compile_for_vm
    from hvsc.vm.run import run_in_vm

    print("no vcan0 on this kernel: running the benchmark inside the SocketCAN VM", flush=True)
    compile_for_vm()
    done = threading.Event()
    host: list[np.ndarray] = []

    def host_timer() -> None:
        while not done.is_set():
            host.append(plain_timer_late_us(1.0 / rate_hz, min(seconds, 1.0)))

    th = threading.Thread(target=host_timer, daemon=True)
    th.start()
    out = io.StringIO()  # the VM's lines, to print the host's before the headline
    try:
        with contextlib.redirect_stdout(out):
            rc = run_in_vm([sys.executable, os.path.abspath(__file__), *argv])
    finally:
        done.set()
        th.join()
    lines = out.getvalue().splitlines()
    print("\n".join(lines[:-1]))
    late = np.concatenate(host)
    print(f"host_timer_latency_p50: {np.percentile(late, 50):.0f} us")
    print(f"host_timer_latency_p99: {np.percentile(late, 99):.0f} us")
    print(f"host_timer_latency_max: {late.max():.0f} us")
    print("\n".join(lines[-1:]), flush=True)
    return rc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate, Hz")
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each run, s")
    ap.add_argument("--bus", default="socketcan:vcan0", help="socketcan:vcan0 or virtual")
    ap.add_argument("--fd", action="store_true", help='CAN FD ([hil] bus = "fd")')
    args = ap.parse_args()
    if args.bus.startswith("socketcan") and not VCAN.exists():
        return run_in_the_vm(sys.argv[1:], args.rate, args.seconds)
    run_here(args.rate, args.seconds, args.bus, args.fd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
