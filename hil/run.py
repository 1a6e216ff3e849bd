"""HIL runs: the scenario's closed loop with the controller behind CAN.

* lockstep: simulation time drives everything in one process (python-can
  ``virtual`` bus, or a real SocketCAN channel); deterministic; the bus
  model arbitrates, times and faults every frame.
* realtime: see hil.realtime.
"""

from __future__ import annotations

import dataclasses
import gc
from dataclasses import dataclass
from typing import Any

import numpy as np

from engine.closed_loop import (
    RunResult,
    load_kernels,
    loop_delay_added,
    make_controller,
    run_closed_loop,
)
from engine.hil_params import HilParams
from engine.scenario import Scenario
from engine.signals import RunStopped
from hil import protocol as p
from hil.framelog import FrameLog
from hil.lockstep import LockstepSegment
from hil.machine import Machine
from plant.config import ParameterError

LOAD_WARNING = 0.70


@dataclass
class HilResult:
    run: RunResult
    segment: LockstepSegment
    bus_load_config: float
    bus_load_measured: float
    info: dict[int, dict[str, Any]]

    def summary(self) -> dict[str, Any]:
        return segment_summary(self.segment, self.bus_load_config, self.bus_load_measured)


def segment_summary(
    seg: LockstepSegment, load_config: float, load_measured: float
) -> dict[str, Any]:
    """hil.json of a lockstep run (also of one stopped early)."""
    # No TPDO came back (every drive silent): no latency, not 0 us.
    lat = np.array(seg.link.stats.sync_to_tpdo_s) * 1e6
    none = lat.size == 0
    out: dict[str, Any] = {
        "bus": "fd" if seg.fd else "classic",
        "bus_load_configured_pct": 100 * load_config,
        "bus_load_measured_pct": 100 * load_measured,
        "overloaded": load_config > 1.0 or "overrun" in seg.arbiter.counts,
        "sync_to_tpdo_median_us": None if none else float(np.median(lat)),
        "sync_to_tpdo_p99_us": None if none else float(np.percentile(lat, 99)),
        "sync_to_tpdo_max_us": None if none else float(lat.max()),
        "cycles_with_tpdo": int(lat.size),
        "frames": len(seg.arbiter.records),
        "fault_counts": dict(seg.arbiter.counts),
        "malformed_at_controller": seg.link.stats.malformed_frames,
        "implausible_at_controller": seg.link.stats.implausible_frames,
        "unknown_at_controller": seg.link.stats.unknown_frames,
        "screened_at_drives": dict(seg.drive_screen.counts),
        "malformed_at_drives": seg.drive_screen.counts.get("malformed", 0)
        + sum(d.malformed for d in seg.drives),
    }
    out.update(seg.link.summary())
    return out


def configured_load(rate_hz: float, hil: HilParams) -> float:
    """Bus load of the cyclic traffic at ``rate_hz`` on the ``[hil]`` bus
    (classic, or CAN FD with its data bit rate)."""
    return p.configured_bus_load(
        rate_hz, hil.bitrate, fd=hil.bus == "fd", data_bitrate=hil.data_bitrate
    )


def with_rate(scenario: Scenario, rate_hz: float) -> Scenario:
    """The scenario with its control cycle at ``rate_hz`` (Hz): over CAN the
    cycle is the SYNC rate of ``[hil] rate_hz``, not the scenario's period_s."""
    period = 1.0 / rate_hz
    return dataclasses.replace(scenario, period_s=period)


def check_loop_over_can(scenario: Scenario) -> None:
    """Refuse, before any start-up, what a CAN loop (lockstep or real time)
    cannot give: a sensor latency, or less than its cycle of command latency.

    A sensor latency is checked first, on the scenario as loaded (its value
    need not be whole periods of the bus rate). The drives sample at SYNC,
    and the master's checks of the readings against its setpoints assume
    fresh readings (with one, measured in lockstep, it rejects some and
    holds the last), so such a loop would not be the direct link's.

    Raises
    ------
    ParameterError
        naming ``plant.sensors.latency_s`` or ``computation_delay``.
    """
    if scenario.plant.sensors.latency_s > 0.0:
        raise ParameterError(
            "plant.sensors.latency_s",
            f"{scenario.plant.sensors.latency_s:g} s: a sensor latency is a direct-link "
            "parameter (over CAN the drives sample at SYNC); set it to 0 for hvsc hil",
        )
    loop_delay_added(scenario, p.SETPOINT_DELAY_CYCLES)


def run_lockstep(
    scenario: Scenario,
    hil: HilParams,
    bus_spec: str = "virtual",
    *,
    kind: str | None = None,
    log: Any = None,
    base_dir: str | None = None,
    show_progress: bool = True,
    live: Any = None,
    in_process: bool | None = None,
) -> HilResult:
    """The scenario's closed loop with every exchange over CAN in simulation
    time, at ``hil.rate_hz`` (a command line's ``--rate`` is applied to
    ``hil`` before, in hvsc.hil_cmd); ``live`` (hvsc.live) serves it live;
    ``in_process``: see hil.lockstep (default: over ``virtual``)."""
    check_loop_over_can(scenario)  # the bus's own cycle: LockstepSegment.command_delay_cycles
    scenario = with_rate(scenario, hil.rate_hz)
    controller = make_controller(scenario, kind)
    machine = Machine.for_scenario(scenario, base_dir, kind)
    if not bus_spec.startswith("virtual"):
        load_kernels(scenario, kind, base_dir)  # before the sockets open (see load_kernels)
    seg = LockstepSegment(
        bus_spec,
        machine,
        scenario.plant,
        hil,
        seed=scenario.seed,
        fault=scenario.fault,
        period_s=scenario.period_s,
        in_process=in_process,
    )
    load_cfg = configured_load(1.0 / scenario.period_s, hil)
    info: dict[int, dict[str, Any]] = {}
    try:
        info = seg.start()
        # What start-up built (four object dictionaries, the plant, the
        # controller) lives as long as the run: out of the cyclic collector's
        # sight, so that its full collections walk only what the run makes
        # (measured: 15-25 % of a lockstep run's CPU time).
        gc.freeze()
        if log is not None:
            log = FrameLog(log, seg.arbiter.records)
        if live is not None:
            live.watch_frames(seg.arbiter.records)  # the raw frames, live
        result = run_closed_loop(
            scenario,
            controller,
            log=log,
            link=seg,
            base_dir=base_dir,
            show_progress=show_progress,
            live=live,
        )
        if log is not None:
            log.flush_frames()
    except RunStopped as exc:
        # The frames so far are the run's too: into the log, and with the
        # exception to whoever writes frames.log and hil.json.
        if isinstance(log, FrameLog):
            log.flush_frames()
        summary = segment_summary(seg, load_cfg, seg.arbiter.load(seg.clock_t))
        summary["stopped_at_s"] = seg.clock_t
        exc.hil_summary, exc.hil_records = summary, seg.arbiter.records  # type: ignore[attr-defined]
        raise
    finally:
        gc.unfreeze()
        seg.shutdown()
    return HilResult(result, seg, load_cfg, seg.arbiter.load(scenario.duration_s), info)
