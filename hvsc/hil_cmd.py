"""`hvsc hil`: the scenario with the controller behind CAN, and `hvsc vcan`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from engine.log_process import BackgroundRunLog, LogWriterError
from engine.mcap_log import LogFormatError, read_run
from engine.scenario import default_scenario_path, load_scenario
from engine.scene import SceneSpec
from engine.signals import RunStopped
from hvsc.live import LiveError, add_live_arguments, start_live
from hvsc.outputs import (
    WriteError,
    controller_choice,
    one_line,
    out_folder,
    prepare_out,
    print_error,
    print_warning,
    write_text_atomic,
)
from hvsc.report import write_report
from hvsc.run_cmd import (
    print_summary,
    report_failure,
    run_metadata,
    stopped_status,
    verdict_status,
)
from plant.model import SimulationError


def add_parser(sub: argparse._SubParsersAction) -> None:
    h = sub.add_parser(
        "hil",
        help="run a scenario with the controller talking CANopen to emulated drives",
        description="Run a scenario over CAN: lockstep (simulation time, deterministic) or "
        "realtime (wall clock). Writes the same log and report as hvsc run, plus the raw "
        "frames (/can/frames in the MCAP and DIR/frames.log in candump format) and "
        "DIR/hil.json (bus load, SYNC-to-TPDO latency, jitter, faults).",
    )
    h.add_argument("scenario", nargs="?", type=Path, help="scenario TOML (default: embedded)")
    h.add_argument("--bus", default="virtual", help="virtual[:NAME] or socketcan:CHANNEL")
    h.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    h.add_argument("--rate", type=float, help="control cycle in Hz (default: [hil] rate_hz)")
    h.add_argument("--duration", type=float, help="override the scenario's duration (s)")
    h.add_argument(
        "--controller",
        type=controller_choice,
        metavar="{vsc,pd,pid,fmu:PATH[,MAPPING]}",
        help="override the scenario's controller; fmu:PATH steps a co-simulation FMU",
    )
    h.add_argument("--out", type=out_folder, default=Path("out/hil"))
    h.add_argument("--no-progress", action="store_true")
    h.add_argument(
        "--allow-overload",
        action="store_true",
        help="run even when the cyclic traffic exceeds what the bus can carry",
    )
    add_live_arguments(h)
    h.set_defaults(func=run_hil)


PROG = "hvsc hil"


def _fail(msg: str, status: int = 2) -> int:
    print_error(PROG, msg)
    return status


@dataclass
class _HilPlan:
    """What a checked ``hvsc hil`` command line asks for."""

    scenario: Any
    hil: Any
    rate_hz: float
    base_dir: Path
    source: Path


def _plan(args: argparse.Namespace) -> _HilPlan | int:
    """The scenario at the asked rate and duration, or the exit status of a
    one-line error (flags out of range, a bus that cannot work, an overload)."""
    from engine.hil_params import HilParams
    from hil.buses import BusSpecError, check_bus_spec, check_fd_bus_spec
    from hil.run import LOAD_WARNING, check_loop_over_can, configured_load, with_rate
    from plant.config import ParameterError

    scenario, base_dir = load_scenario(args.scenario)
    try:  # both modes, before the output folder or any start-up
        check_loop_over_can(scenario)
    except ParameterError as exc:
        return _fail(str(exc))
    if args.mode == "realtime":  # no fault a real-time run would not apply (hil.injector)
        from hil.injector import check_realtime_faults

        try:
            check_realtime_faults(scenario.hil.faults)
        except ParameterError as exc:
            return _fail(f"{Path(args.scenario or default_scenario_path())}: {exc}")
    for warning in scenario.warnings():
        print_warning(PROG, warning)
    hil: HilParams = scenario.hil
    rate = hil.rate_hz if args.rate is None else args.rate
    if args.rate is not None:
        try:
            hil = dataclasses.replace(hil, rate_hz=rate)
        except ParameterError as exc:
            return _fail(f"--rate {args.rate:g}: {exc.message}")
    if args.live is not None and args.mode == "realtime" and args.live_fast:
        return _fail("--live-fast: a real-time run is paced by its own clock")
    if args.duration is not None and not (0 < args.duration <= 3600):
        return _fail(f"--duration {args.duration:g}: must be in (0, 3600] s")
    try:
        check_bus_spec(args.bus)
        if hil.bus == "fd":
            check_fd_bus_spec(args.bus)
    except BusSpecError as exc:
        return _fail(f"--bus {args.bus!r}: {exc}")
    scenario = with_rate(scenario, rate)
    if args.duration is not None:
        scenario = dataclasses.replace(scenario, duration_s=args.duration)
    load = configured_load(rate, hil)
    bus = f"{hil.bitrate / 1e6:g} Mbit/s"
    if hil.bus == "fd":
        bus = f"CAN FD {hil.bitrate / 1e6:g}/{hil.data_bitrate / 1e6:g} Mbit/s"
    print(f"bus load of this configuration: {100 * load:.1f} % of {bus} at {rate:g} Hz")
    if load > 1.0 and not (args.allow_overload or hil.allow_overload):
        return _fail(
            f"the cyclic traffic at {rate:g} Hz needs {100 * load:.0f} % of the "
            f"{bus} bus: lower --rate, or pass --allow-overload to "
            "see what an overloaded bus does"
        )
    if load > LOAD_WARNING:
        print(
            f"hvsc hil: warning: bus load {100 * load:.0f} % exceeds {100 * LOAD_WARNING:.0f} %: "
            "frames will be late or lost",
            file=sys.stderr,
        )
    source = Path(args.scenario or default_scenario_path())
    return _HilPlan(scenario, hil, rate, Path(base_dir), source)


@dataclass
class _HilOutcome:
    summary: dict[str, Any] = field(default_factory=dict)
    records: list[Any] = field(default_factory=list)
    final_mode: int | None = None
    error: str | None = None
    stop: RunStopped | None = None
    log_error: LogWriterError | None = None
    failed: list[WriteError] = field(default_factory=list)
    """Files of the run the disk refused (the real-time drive process's log)."""


def _note_final_hold(summary: dict[str, Any], mode: Any, period_s: float) -> None:
    """An event for the safe hold the run ends in (the exit message names it):
    when the controller entered it for good, whatever the reason."""
    import numpy as np

    from controller.base import MODE_HOLD

    if len(mode) == 0 or mode[-1] != MODE_HOLD:
        return
    other = np.flatnonzero(mode != MODE_HOLD)
    k = int(other[-1]) + 1 if other.size else 0
    summary.setdefault("events", []).append(
        {"t": k * period_s, "node": 0, "what": "controller in safe hold to the end of the run"}
    )


def _run_on_bus(args: argparse.Namespace, plan: _HilPlan, log: Any, out: Path) -> _HilOutcome:
    """The lockstep or real-time run; a failed or stopped run is an outcome."""
    from controller.base import D
    from hil.drive_side import DriveProcessError
    from hil.link import StartupError
    from hil.run import run_lockstep

    res = _HilOutcome()
    view = None
    try:
        if args.mode == "lockstep":
            view = start_live(args.live, plan.scenario, log, args.live_fast, PROG, hil=True)
            lock = run_lockstep(plan.scenario, plan.hil, args.bus, kind=args.controller, log=log,
                                base_dir=str(plan.base_dir),
                                show_progress=not args.no_progress and view is None,
                                live=view)  # fmt: skip
            res.summary, res.records = lock.summary(), lock.segment.arbiter.records
            mode = lock.run.rows.diag[:, D.mode]
            res.final_mode = int(mode[-1])
            _note_final_hold(res.summary, mode, plan.scenario.period_s)
        else:
            from engine.closed_loop import EVENTS_SCHEMA, EVENTS_TOPIC
            from hil.realtime import run_realtime

            view = start_live(args.live, plan.scenario, log, False, PROG, hil=True)
            rt = run_realtime(plan.scenario, plan.hil, args.bus, kind=args.controller, log=log,
                              base_dir=str(plan.base_dir), out_dir=out,
                              scenario_file=plan.source, live=view)  # fmt: skip
            if view is not None:  # the run logs at its end: its live changes too
                log.add_channel(EVENTS_TOPIC, EVENTS_SCHEMA)
                log.write_messages(view.take_events(float("inf")))
            res.summary, res.records, res.final_mode = rt.summary(), rt.records, rt.final_mode
            res.failed = rt.write_errors
    except LogWriterError as exc:
        res.error, res.log_error = str(exc), exc
    except DriveProcessError as exc:  # no plant history; the master's verdict is still written
        res.error = str(exc)
        res.summary = getattr(exc, "hil_summary", res.summary)
        res.records = getattr(exc, "hil_records", res.records)
        res.failed = getattr(exc, "write_errors", res.failed)
    except (SimulationError, StartupError, LiveError) as exc:
        res.error = str(exc)
    except RunStopped as exc:
        res.stop, res.error = exc, str(exc)
        # A lockstep run hands over its frames and figures so far.
        res.summary = getattr(exc, "hil_summary", res.summary)
        res.records = getattr(exc, "hil_records", res.records)
    finally:
        if view is not None:
            view.close()
    return res


SUMMARY_FIGURES = (
    "bus_load_measured_pct", "sync_to_tpdo_median_us", "sync_to_tpdo_p99_us",
    "sync_to_tpdo_max_us", "jitter_median_us", "jitter_p99_us", "jitter_max_us", "overruns",
)  # fmt: skip


def _print_bus_summary(summary: dict[str, Any]) -> None:
    for key in SUMMARY_FIGURES:
        if key in summary:
            value = summary[key]  # None: nothing to measure (no TPDO came back)
            print(f"  {key}: {'none' if value is None else f'{float(value):.1f}'}")
    if "frames_by_class" in summary:
        listed = ", ".join(f"{k} {v}" for k, v in summary["frames_by_class"].items())
        print(f"  frames received by the master: {listed}")


def _exit_status(res: _HilOutcome, metrics: dict[str, Any]) -> int:
    """As ``hvsc run``: a stopped run its signal's status, a failed one 1, a
    run its own safety section calls unsafe 1 (with the reason); then what
    only a bus can do: a safe hold to the end, a drive lost for good."""
    from controller.base import MODE_HOLD

    if res.stop is not None:
        print(f"{PROG}: {res.error}: the log and report cover the run up to then",
              file=sys.stderr)  # fmt: skip
        return res.stop.exit_status
    if res.error:
        return _fail(res.error, 1)
    if verdict_status(metrics, PROG):
        return 1
    if res.final_mode == MODE_HOLD:
        return _fail("the controller ended in safe hold (see events in hil.json)", 1)
    lost = res.summary.get("unrecovered_drives") or []
    if lost:
        return _fail(f"drive(s) {lost} lost and not recovered (see events in hil.json)", 1)
    return 0


def run_hil(args: argparse.Namespace) -> int:
    from engine.closed_loop import make_controller
    from hil.framelog import write_candump

    plan = _plan(args)
    if isinstance(plan, int):
        return plan
    out = prepare_out(args.out)
    controller = make_controller(plan.scenario, args.controller)
    log = BackgroundRunLog(out / "run.mcap", plan.scenario.log.chunk_size_bytes)
    channel = args.bus.partition(":")[2] or ("hvsc" if args.bus.startswith("virtual") else "can0")
    res = _HilOutcome()
    log_error: LogWriterError | None = None
    failed: list[WriteError] = []  # files a full disk kept out; the rest is still written
    try:
        for name, data in run_metadata(plan.scenario, plan.source, controller).items():
            log.add_metadata(name, data)
        log.add_metadata("hil", {"bus": args.bus, "mode": args.mode, "rate_hz": str(plan.rate_hz)})
        log.add_scene(SceneSpec.from_scenario(plan.scenario))
        res = _run_on_bus(args, plan, log, out)
        log_error = res.log_error
        failed += res.failed
        if res.error is None or res.records:
            try:
                res.summary["candump_frames"] = write_candump(
                    res.records, out / "frames.log", channel, log.epoch_ns / 1e9
                )
            except WriteError as exc:
                failed.append(exc)
        if res.summary:
            log.add_metadata("hil_summary", {"json": json.dumps(res.summary, default=float)})
    except LogWriterError as exc:  # the log failed before the run: the run cannot be logged
        res.error, log_error = res.error or str(exc), log_error or exc
    finally:
        try:
            log.close()
        except LogWriterError as exc:
            res.error, log_error = res.error or str(exc), log_error or exc
    try:
        write_text_atomic(out / "hil.json", json.dumps(res.summary, indent=2, default=float) + "\n")
    except WriteError as exc:
        failed.append(exc)
    try:
        metrics = write_report([read_run(out / "run.mcap")], out)
    except (LogFormatError, OSError) as exc:
        if log_error is not None or failed:  # the disk's failures in their order, each once
            return _fail(report_failure(log_error, res.error, exc, *failed), 1)
        return _fail(one_line(res.error, exc), stopped_status(res.stop, None))
    print_summary(metrics)
    _print_bus_summary(res.summary)
    if log_error is not None or failed:
        return _fail(one_line(log_error, *failed) + " (the report covers what was written)", 1)
    frames = f"{out / 'frames.log'}, " if "candump_frames" in res.summary else ""
    report = f"{out / 'hil.json'}, {out / 'report.md'} and plots in {out}/"
    print(f"wrote {out / 'run.mcap'}, {frames}{report}")
    return _exit_status(res, metrics)
