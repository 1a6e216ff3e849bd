"""`hvsc run` and `hvsc report`."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from engine.closed_loop import make_controller, run_closed_loop
from engine.envelope import scenario_envelope_warnings
from engine.log_process import BackgroundRunLog, LogWriterError
from engine.mcap_log import LogFormatError, read_run, recover_run
from engine.metrics import AXES
from engine.scenario import Scenario, default_scenario_path, load_scenario
from engine.scene import SceneSpec
from engine.signals import RunStopped
from hvsc import __version__
from hvsc.live import LiveError, add_live_arguments, start_live
from hvsc.outputs import (
    cannot_write,
    controller_choice,
    one_line,
    out_folder,
    prepare_out,
    print_error,
    print_warning,
)
from hvsc.report import write_report
from plant.model import SimulationError

RUN, REPORT = "hvsc run", "hvsc report"
"""The commands' names in their messages (argparse's prog of each)."""


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run a closed-loop scenario; write the MCAP log and its report",
        description="Run a scenario (default: the embedded one: sines on all axes, payload "
        "30 %% heavier than nominal, 500 N m torque step at 6 s) and write DIR/run.mcap, "
        "DIR/metrics.json, DIR/report.md, DIR/report.html and PNG plots.",
    )
    p.add_argument("scenario", nargs="?", type=Path, help="scenario TOML (default: embedded)")
    p.add_argument(
        "--controller",
        type=controller_choice,
        metavar="{vsc,pd,pid,fmu:PATH[,MAPPING]}",
        help="override the scenario's controller; fmu:PATH steps a co-simulation FMU",
    )
    p.add_argument("--out", type=out_folder, default=Path("out/run"), help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-margins",
        action="store_true",
        help="leave the closed-loop stability margins out of the report (they take seconds)",
    )
    add_live_arguments(p)
    p.set_defaults(func=run)

    r = sub.add_parser(
        "report",
        help="recompute metrics and plots from one or more run logs",
        description="Read run logs (MCAP) and write metrics.json, report.md, report.html and "
        "plots; with several logs, one comparison table. A log cut short by a killed run is "
        "read up to its last complete chunk.",
    )
    r.add_argument("logs", nargs="+", type=Path, help="run.mcap files")
    r.add_argument(
        "--recover",
        action="store_true",
        help="first rewrite each log cut by a crash as a complete, indexed MCAP file "
        "(a damaged log that loses readable records is kept as it was, as NAME.orig)",
    )
    r.add_argument("--out", type=out_folder, default=Path("out/report"), help="output folder")
    r.set_defaults(func=report)


def run_metadata(scenario: Scenario, source: Path, controller: Any) -> dict[str, dict[str, str]]:
    try:
        toml_text = source.read_text()
    except OSError:
        toml_text = ""
    return {
        "run": {
            "software": "hvsc",
            "software_version": __version__,
            "controller": controller.name,
            "scenario_file": str(source),
            "python": sys.version.split()[0],
        },
        "scenario": {"json": json.dumps(asdict(scenario)), "toml": toml_text},
        "controller": {"json": json.dumps(controller.describe())},
    }


class Executed(NamedTuple):
    """What :func:`execute` did: the log, why the run stopped early (the log
    then holds everything up to that point), the SIGINT/SIGTERM that stopped
    it, and the log's own failure (a full disk), if any."""

    path: Path
    error: str | None
    stop: RunStopped | None
    log_error: LogWriterError | None


def execute(
    scenario: Scenario,
    source: Path,
    base_dir: Path,
    out: Path,
    kind: str | None,
    show_progress: bool = True,
    live: tuple[str, int] | None = None,
    live_fast: bool = False,
) -> Executed:
    """Run and log one scenario (see Executed). ``live`` (host, port) serves
    it live (hvsc.live)."""
    controller = make_controller(scenario, kind)
    path = out / "run.mcap"
    log = BackgroundRunLog(path, scenario.log.chunk_size_bytes)
    error = None
    log_error: LogWriterError | None = None
    stop: RunStopped | None = None
    view = None
    try:
        for name, data in run_metadata(scenario, source, controller).items():
            log.add_metadata(name, data)
        log.add_scene(SceneSpec.from_scenario(scenario))
        view = start_live(live, scenario, log, live_fast, RUN)
        run_closed_loop(
            scenario,
            controller,
            log=log,
            base_dir=str(base_dir),
            show_progress=show_progress and view is None,
            live=view,
        )
    except LogWriterError as exc:
        error, log_error = str(exc), exc
    except (SimulationError, LiveError) as exc:
        error = str(exc)
    except RunStopped as exc:
        error = str(exc)
        stop = exc
    finally:
        if view is not None:
            view.close()
        try:
            log.close()
        except LogWriterError as exc:
            error, log_error = error or str(exc), log_error or exc
    return Executed(path, error, stop, log_error)


def report_failure(
    log_error: LogWriterError | None, error: str | None, exc: Exception, *also: object
) -> str:
    """One line for a report that could not be written after the run: the
    log's own failure first (a full disk), then ``also`` (other files that
    did not fit), then the report's, each once. A log the disk cut before
    its first complete chunk holds nothing: it is removed, not left behind."""
    if log_error is not None and log_error.path is not None and isinstance(exc, LogFormatError):
        log_error.path.unlink(missing_ok=True)
        last = f"{log_error.path.name} removed: no complete part of it to read a report from"
        return one_line(log_error, *also, last)
    return one_line(log_error or error, *also, exc)


def stopped_status(stop: RunStopped | None, log_error: LogWriterError | None) -> int:
    """The exit status of a run whose report could not be written: a run
    stopped by a signal before its first cycle (nothing to report on) still
    ends with its signal's status, unless its log failed too (1)."""
    return stop.exit_status if stop is not None and log_error is None else 1


def run(args: argparse.Namespace) -> int:
    scenario, base_dir = load_scenario(args.scenario)
    for warning in scenario.warnings() + scenario_envelope_warnings(scenario, str(base_dir)):
        print_warning(RUN, warning)
    source = args.scenario or default_scenario_path()
    out = prepare_out(args.out)
    path, error, stop, log_error = execute(
        scenario, source, base_dir, out, args.controller, not args.no_progress,
        args.live, args.live_fast,
    )  # fmt: skip
    try:
        margins = [] if args.no_margins else run_margins(scenario, args.controller, base_dir)
    except (ValueError, ArithmeticError, RuntimeError, SimulationError) as exc:  # the run stands
        print_warning(RUN, f"no stability margins in the report: {exc}")
        margins = []
    try:
        metrics = write_report([read_run(path)], args.out, margins)
    except (LogFormatError, OSError) as exc:  # a full disk: metrics.json was written first
        print_error(RUN, report_failure(log_error, error, exc))
        return stopped_status(stop, log_error)
    print_summary(metrics)
    print(
        f"wrote {path}, {args.out / 'metrics.json'}, {args.out / 'report.md'}, "
        f"{args.out / 'report.html'} and plots in {args.out}/"
    )
    if stop is not None:
        print(f"{RUN}: {error}: the log and report cover the run up to then", file=sys.stderr)
        return stop.exit_status
    if error:
        print_error(RUN, f"{error} (the log and report cover the run up to that point)")
        return 1
    return verdict_status(metrics, RUN)


def run_margins(scenario: Scenario, kind: str | None, base_dir: Path) -> list[dict[str, Any]]:
    """The closed-loop margins of the run's controller at its first reference
    pose (engine.margins; none for an FMU controller: no compiled cycle to
    linearise)."""
    from controller.base import REF
    from engine.closed_loop import reference_samples
    from engine.margins import KINDS, closed_loop_margins

    kind = kind or scenario.controller
    if kind not in KINDS:
        return []
    q = reference_samples(scenario, str(base_dir))[1][0, REF.q : REF.q + 3]
    r = closed_loop_margins(scenario, kind, q)
    r["pose_deg"] = [float(v) for v in np.degrees(q)]
    return [r]


def verdict_status(metrics: dict[str, Any], prog: str) -> int:
    """Exit status of a finished run: 1 (with the reason on stderr) when its own
    safety section says unsafe, else 0. A run that left the workspace or hit an
    end stop has failed, whatever else its report says."""
    from engine.batch import unsafe_reason

    if metrics.get("safety", {}).get("safe", True):
        return 0
    print_error(prog, f"the run was unsafe ({unsafe_reason(metrics)}); see the safety "
                "section of the report")  # fmt: skip
    return 1


def print_summary(m: dict[str, Any]) -> None:
    print(
        f"controller {m.get('controller')}: {m['log']['cycles']} cycles, "
        f"{m['log']['duration_s']:.2f} s simulated"
    )
    for axis in AXES:
        a = m.get(axis)
        if a:
            pct = a["rms_error_pct_of_amplitude"]
            pct_s = f" ({pct:.2f} % of amplitude)" if pct is not None else ""
            print(
                f"  {axis:5s} RMS error {a['rms_error_deg']:.4f} deg{pct_s}, "
                f"max {a['max_error_deg']:.4f} deg"
            )
    al, pr = m.get("allocation", {}), m.get("pressures", {})
    print(
        f"  allocation saturations {al.get('saturation_count')}, chamber pressures "
        f"{pr.get('min_mpa', float('nan')):.2f}..{pr.get('max_mpa', float('nan')):.2f} MPa"
    )


def report(args: argparse.Namespace) -> int:
    logs = []
    for p in args.logs:
        try:
            if args.recover:
                try:
                    done = recover_run(p)
                except OSError as exc:  # its new file did not fit: the old one is untouched
                    raise cannot_write(p, exc) from None
                state = "was cut; rewritten" if done.cut else "was complete; rewritten"
                kept = f"; the file as it was is kept as {done.original}" if done.original else ""
                print(f"{REPORT}: {p}: {state} with {done.messages} messages{kept}",
                      file=sys.stderr)  # fmt: skip
            log = read_run(p)
            log.require_cycles()
        except LogFormatError as exc:
            print_error(REPORT, str(exc))
            return 2
        for note in log.notes:
            print(f"{REPORT}: {p}: {note}", file=sys.stderr)
        logs.append(log)
    metrics = write_report(logs, prepare_out(args.out))
    for m in [metrics] if "runs" not in metrics else list(metrics["runs"].values()):
        print_summary(m)
    print(
        f"wrote {args.out / 'report.md'}, {args.out / 'report.html'}, "
        f"{args.out / 'metrics.json'} and plots in {args.out}/"
    )
    return 0
