"""`hvsc hil`: the scenario with the controller behind CAN, and `hvsc vcan`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from engine.log_process import BackgroundRunLog, LogWriterError
from engine.mcap_log import LogFormatError, read_run
from engine.scenario import default_scenario_path, load_scenario
from engine.signals import RunStopped
from hvsc.outputs import controller_choice, out_folder, prepare_out, write_text_atomic
from hvsc.report import write_report
from hvsc.run_cmd import print_summary, run_metadata
from plant.model import SimulationError


def add_parsers(sub: argparse._SubParsersAction) -> None:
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
    h.set_defaults(func=run_hil)

    v = sub.add_parser(
        "vcan",
        help="run a command inside a small Linux VM where vcan0 is up",
        description="Boot a QEMU (TCG) virtual machine that mounts this machine's root "
        "read-only, brings up vcan0, runs COMMAND in the current directory and returns its "
        "exit status and output. Installs what it needs on first use (root).",
    )
    v.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARGS...]")
    v.add_argument("--memory", default="1024M")
    v.add_argument("--timeout", type=float, default=1800.0, help="seconds before the VM is killed")
    v.set_defaults(func=run_vcan)


def _fail(msg: str, status: int = 2) -> int:
    print(f"hvsc hil: error: {msg}", file=sys.stderr)
    return status


def run_hil(args: argparse.Namespace) -> int:
    from controller.base import D_MODE, MODE_HOLD
    from engine.hil_params import HilParams
    from hil.buses import BusSpecError, check_bus_spec
    from hil.framelog import write_candump
    from hil.link import StartupError
    from hil.protocol import bus_load
    from hil.run import LOAD_WARNING, run_lockstep, with_rate
    from plant.config import ParameterError

    scenario, base_dir = load_scenario(args.scenario)
    for warning in scenario.warnings():
        print(f"hvsc hil: warning: {warning}", file=sys.stderr)
    source = args.scenario or default_scenario_path()
    hil: HilParams = scenario.hil
    rate = hil.rate_hz if args.rate is None else args.rate
    if args.rate is not None:
        try:
            hil = dataclasses.replace(hil, rate_hz=rate)
        except ParameterError as exc:
            return _fail(f"--rate {args.rate:g}: {exc.message}")
    if args.duration is not None and not (0 < args.duration <= 3600):
        return _fail(f"--duration {args.duration:g}: must be in (0, 3600] s")
    try:
        check_bus_spec(args.bus)
    except BusSpecError as exc:
        return _fail(f"--bus {args.bus!r}: {exc}")
    scenario = with_rate(scenario, rate)
    if args.duration is not None:
        scenario = dataclasses.replace(scenario, duration_s=args.duration)
    load = bus_load(rate, hil.bitrate)
    print(
        f"bus load of this configuration: {100 * load:.1f} % of {hil.bitrate / 1e6:g} Mbit/s "
        f"at {rate:g} Hz"
    )
    if load > 1.0 and not (args.allow_overload or hil.allow_overload):
        return _fail(
            f"the cyclic traffic at {rate:g} Hz needs {100 * load:.0f} % of the "
            f"{hil.bitrate / 1e6:g} Mbit/s bus: lower --rate, or pass --allow-overload to "
            "see what an overloaded bus does"
        )
    if load > LOAD_WARNING:
        print(
            f"hvsc hil: warning: bus load {100 * load:.0f} % exceeds {100 * LOAD_WARNING:.0f} %: "
            "frames will be late or lost",
            file=sys.stderr,
        )
    out = prepare_out(args.out)
    from engine.closed_loop import make_controller

    controller = make_controller(scenario, args.controller)
    log = BackgroundRunLog(out / "run.mcap", scenario.log.chunk_size_bytes)
    error = None
    summary: dict[str, object] = {}
    channel = args.bus.partition(":")[2] or ("hvsc" if args.bus.startswith("virtual") else "can0")
    final_mode = None
    stop: RunStopped | None = None
    try:
        for name, data in run_metadata(scenario, source, controller).items():
            log.add_metadata(name, data)
        log.add_metadata("hil", {"bus": args.bus, "mode": args.mode, "rate_hz": str(rate)})
        try:
            if args.mode == "lockstep":
                res = run_lockstep(
                    scenario,
                    hil,
                    args.bus,
                    kind=args.controller,
                    log=log,
                    base_dir=str(base_dir),
                    show_progress=not args.no_progress,
                )
                summary = res.summary()
                records = res.segment.arbiter.records
                final_mode = int(res.run.rows.diag[-1, D_MODE])
            else:
                from hil.realtime import run_realtime

                rt = run_realtime(
                    scenario,
                    hil,
                    args.bus,
                    kind=args.controller,
                    log=log,
                    base_dir=str(base_dir),
                    out_dir=out,
                    scenario_file=Path(source),
                )
                summary = rt.summary()
                records = rt.records
                final_mode = rt.final_mode
        except (SimulationError, StartupError, LogWriterError) as exc:
            error = str(exc)
        except RunStopped as exc:
            stop = exc
            error = str(exc)
        else:
            summary["candump_frames"] = write_candump(
                records, out / "frames.log", channel, log.epoch_ns / 1e9
            )
        if summary:
            log.add_metadata("hil_summary", {"json": json.dumps(summary, default=float)})
    finally:
        try:
            log.close()
        except LogWriterError as exc:
            error = error or str(exc)
    write_text_atomic(out / "hil.json", json.dumps(summary, indent=2, default=float) + "\n")
    try:
        metrics = write_report([read_run(out / "run.mcap")], out)
    except (LogFormatError, OSError) as exc:
        return _fail(f"{error or ''} {exc}".strip(), 1)
    print_summary(metrics)
    for key in (
        "bus_load_measured_pct",
        "sync_to_tpdo_median_us",
        "sync_to_tpdo_p99_us",
        "sync_to_tpdo_max_us",
        "jitter_median_us",
        "jitter_p99_us",
        "jitter_max_us",
        "overruns",
    ):
        if key in summary:
            print(f"  {key}: {float(summary[key]):.1f}")  # type: ignore[arg-type]
    if "frames_by_class" in summary:
        classes: dict[str, int] = summary["frames_by_class"]  # type: ignore[assignment]
        listed = ", ".join(f"{k} {v}" for k, v in classes.items())
        print(f"  frames received by the master: {listed}")
    print(
        f"wrote {out / 'run.mcap'}, {out / 'frames.log'}, {out / 'hil.json'}, "
        f"{out / 'report.md'} and plots in {out}/"
    )
    if stop is not None:
        print(f"hvsc hil: {error}: the log and report cover the run up to then", file=sys.stderr)
        return stop.exit_status
    if error:
        return _fail(error, 1)
    lost = summary.get("unrecovered_drives") or []
    if final_mode == MODE_HOLD:
        return _fail("the controller ended in safe hold (see events in hil.json)", 1)
    if lost:
        return _fail(f"drive(s) {lost} lost and not recovered (see events in hil.json)", 1)
    return 0


def run_vcan(args: argparse.Namespace) -> int:
    from hil.vm import VmError, run_in_vm

    cmd = list(args.command)
    if cmd and cmd[0] == "--":
        cmd = cmd[1:]
    if not cmd:
        raise SystemExit("hvsc vcan: error: give a command after --, e.g. hvsc vcan -- ip link")
    try:
        return run_in_vm(cmd, memory=args.memory, timeout_s=args.timeout)
    except VmError as exc:
        print(f"hvsc vcan: error: {exc}", file=sys.stderr)
        return 3
