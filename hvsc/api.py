"""The Python API for scripts and notebooks (docs/api.md).

    import hvsc
    sc = hvsc.load_scenario(duration_s=2.0)          # the default scenario, 2 s
    r = hvsc.run(sc)                                  # -> Result
    r.metrics["psi"]["rms_error_deg"], r.rows["platform/state.q[0]"], r.table()
    fig = hvsc.plot(r, "tracking")                    # a matplotlib Figure
    h = hvsc.hil(duration_s=0.5)                      # the same over the CAN bus
    s = hvsc.sweep("examples/sweep_payload.toml", samples=8)

Every function does what the command of the same name does (``hvsc run``,
``hvsc hil``, ``hvsc sweep``) and writes the same files (the log, metrics,
report, plots) into ``out`` (default: a new temporary folder); the result
reads them back. Bad input raises :class:`ValueError` with the command
line's one-line message; a run that fails is a result with ``status`` 1 and
its ``error``.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.mcap_log import RunLog, read_run
from engine.scenario import Scenario, default_scenario_path, merge_data, read_scenario_data
from plant.config import ConfigError, build

ROW_TOPICS = (
    "/platform/state", "/platform/reference", "/controller/sliding_surface",
    "/controller/torque", "/allocation/forces",
    "/cylinder/1", "/cylinder/2", "/cylinder/3", "/cylinder/4",
)  # fmt: skip
"""The channels written once per control cycle: the rows of a run."""


def load_scenario(path: str | Path | None = None, **changes: Any) -> Scenario:
    """A scenario file (None: the embedded default) with ``changes`` laid
    over its TOML tables, checked by the strict loader.

    Parameters
    ----------
    path : str or Path, optional
        Scenario TOML file; relative CSV trajectory paths in it are relative
        to its folder (pass ``base_dir`` to :func:`run` for a loaded one).
    **changes
        Top-level keys or whole tables, as in the file: ``duration_s=2.0``,
        ``disturbance={"torque_step_nm": [0.0, 0.0, 0.0]}``,
        ``fault={"leg": 2, "time_s": 1.0}``.

    Raises
    ------
    ValueError
        A file, field or value the loader rejects (its message names them).
    """
    p = default_scenario_path() if path is None else Path(path)
    try:
        return build(Scenario, merge_data(read_scenario_data(p), changes), str(p))
    except ConfigError as exc:
        raise ValueError(str(exc)) from None


@dataclass
class Result:
    """One run read back from its output folder.

    Attributes
    ----------
    metrics : dict
        What ``metrics.json`` holds (per axis RMS / max error in deg, steps,
        disturbance, effort, pressures, timing, safety; ``log`` says how much
        of the scenario the log holds).
    log_path : Path
        The run's MCAP log.
    out : Path
        The folder with the log, metrics, report and plots.
    status : int
        The command's exit status: 0 ran, 1 failed (``error`` says why),
        130 / 143 stopped by SIGINT / SIGTERM.
    hil : dict
        For a HIL run, what ``hil.json`` holds (bus load, SYNC-to-TPDO
        latency, jitter, faults); empty otherwise.
    """

    metrics: dict[str, Any]
    log_path: Path
    out: Path
    status: int = 0
    error: str | None = None
    hil: dict[str, Any] = field(default_factory=dict)
    _log: RunLog | None = field(default=None, repr=False)

    @property
    def log(self) -> RunLog:
        """The log read back (every channel, field and metadata)."""
        if self._log is None:
            self._log = read_run(self.log_path)
        return self._log

    @property
    def rows(self) -> dict[str, np.ndarray]:
        """Every per-cycle field as a 1-D numpy array of one value per
        cycle, named ``topic.field`` (``platform/state.t``) and, for a
        vector field, ``topic.field[i]`` (``platform/state.q[0]``, rad).
        Units are those of the README's log schema (SI)."""
        out: dict[str, np.ndarray] = {}
        chans = self.log.channels
        n = min((len(chans[t]["t"]) for t in ROW_TOPICS if chans.get(t)), default=0)
        for topic in ROW_TOPICS:
            for name, v in chans.get(topic, {}).items():
                key = f"{topic.strip('/')}.{name}"
                v = np.asarray(v)[:n]
                if v.ndim == 1:
                    out[key] = v
                else:
                    for i in range(v.shape[1]):
                        out[f"{key}[{i}]"] = v[:, i]
        return out

    def table(self) -> Any:
        """:attr:`rows` as a ``pyarrow.Table`` (one column each)."""
        import pyarrow as pa

        return pa.table(self.rows)


def run(
    scenario: Scenario | str | Path | None = None,
    *,
    controller: str | None = None,
    out: str | Path | None = None,
    base_dir: str | Path | None = None,
    progress: bool = False,
    **changes: Any,
) -> Result:
    """Run a scenario in closed loop (``hvsc run``) and read the result.

    Parameters
    ----------
    scenario : Scenario, path or None
        A loaded scenario, a scenario file, or None for the default.
    controller : str, optional
        ``vsc``, ``pid``, ``pd`` or ``fmu:PATH[,MAPPING]`` (default: the
        scenario's).
    out : path, optional
        Output folder (default: a new temporary folder).
    base_dir : path, optional
        Folder of a loaded scenario's relative CSV paths (default: the
        file's folder, or the working directory for a loaded scenario).
    **changes
        As for :func:`load_scenario` (not with a loaded scenario).
    """
    from hvsc.outputs import prepare_out
    from hvsc.report import write_report
    from hvsc.run_cmd import execute

    if isinstance(scenario, Scenario):
        if changes:
            raise ValueError("run: pass changes to load_scenario, not with a loaded scenario")
        sc, source = scenario, default_scenario_path()
        folder = Path(base_dir) if base_dir is not None else Path.cwd()
    else:
        sc = load_scenario(scenario, **changes)
        source = default_scenario_path() if scenario is None else Path(scenario)
        folder = Path(base_dir) if base_dir is not None else source.resolve().parent
    target = prepare_out(_out_folder(out, "run"))
    path, error, stop, _ = execute(sc, source, folder, target, controller, progress)
    metrics = write_report([read_run(path)], target)
    status = stop.exit_status if stop is not None else (1 if error else 0)
    return Result(metrics, path, target, status, error)


def hil(
    scenario: str | Path | None = None,
    *,
    bus: str = "virtual",
    mode: str = "lockstep",
    rate_hz: float | None = None,
    duration_s: float | None = None,
    controller: str | None = None,
    out: str | Path | None = None,
    allow_overload: bool = False,
    progress: bool = False,
    **changes: Any,
) -> Result:
    """Run a scenario against the CANopen drives (``hvsc hil``) and read the
    result; the arguments are the command's flags (``bus="socketcan:vcan0"``,
    ``mode="realtime"``, ...); ``changes`` as for :func:`load_scenario`."""
    target = _out_folder(out, "hil")
    argv = ["hil", "--bus", bus, "--mode", mode, "--out", str(target)]
    argv += _scenario_args(scenario, changes, target)
    for flag, value in (("--rate", rate_hz), ("--duration", duration_s),
                        ("--controller", controller)):  # fmt: skip
        if value is not None:
            argv += [flag, str(value)]
    argv += (["--allow-overload"] if allow_overload else []) + (
        [] if progress else ["--no-progress"]
    )
    status, err = _command(argv)
    metrics_file, hil_file = target / "metrics.json", target / "hil.json"
    if not metrics_file.exists():
        raise RuntimeError(f"hvsc hil wrote no report (exit {status}): {err}")
    return Result(
        json.loads(metrics_file.read_text()), target / "run.mcap", target, status,
        err or None, json.loads(hil_file.read_text()) if hil_file.exists() else {},
    )  # fmt: skip


@dataclass
class SweepResult:
    """A sweep read back: ``table`` (``runs.parquet`` as a pyarrow Table, one
    row per run), ``summary`` (``summary.json``: percentiles, worst samples,
    failures, sensitivity) and the output folder."""

    table: Any
    summary: dict[str, Any]
    out: Path
    status: int = 0


def sweep(
    spec: str | Path,
    *,
    out: str | Path | None = None,
    workers: int | None = None,
    samples: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
) -> SweepResult:
    """Run a sweep or Monte Carlo study on Dask (``hvsc sweep``)."""
    import pyarrow.parquet as pq

    target = _out_folder(out, "sweep")
    argv = ["sweep", str(spec), "--out", str(target), "--no-progress"]
    for flag, value in (("--workers", workers), ("--samples", samples),
                        ("--scheduler", scheduler)):  # fmt: skip
        if value is not None:
            argv += [flag, str(value)]
    argv += ["--resume"] if resume else []
    status, err = _command(argv)
    if status != 0 and not (target / "runs.parquet").exists():
        raise RuntimeError(f"hvsc sweep failed (exit {status}): {err}")
    summary = json.loads((target / "summary.json").read_text())
    return SweepResult(pq.read_table(target / "runs.parquet"), summary, target, status)


def plot_names(result: Result) -> list[str]:
    """The plots :func:`plot` can draw for this run (HIL runs have more)."""
    from hvsc.run_plots import HIL_PLOTS, RUN_PLOTS

    names = list(RUN_PLOTS)
    return names + (list(HIL_PLOTS) if result.log.channels.get("/can/frames") else [])


def plot(result: Result, name: str) -> Any:
    """One of the report's plots (:func:`plot_names`) as a matplotlib Figure,
    drawn from the log as the report draws it (events marked)."""
    from hvsc.plots import run_events
    from hvsc.run_plots import HIL_PLOTS, RUN_PLOTS

    plots = {**RUN_PLOTS, **HIL_PLOTS}
    if name not in plots:
        raise ValueError(f"plot {name!r}: one of {', '.join(plot_names(result))}")
    fig = plots[name](result.log, run_events(result.log), None, result.metrics)
    if fig is None:
        raise ValueError(f"plot {name!r}: this run's log has no channels for it")
    return fig


def figures(result: Result) -> dict[str, Any]:
    """Every plot this run's log has the channels for, by name."""
    out = {}
    for name in plot_names(result):
        with contextlib.suppress(ValueError):
            out[name] = plot(result, name)
    return out


# ----------------------------------------------------------------- helpers


def _out_folder(out: str | Path | None, kind: str) -> Path:
    return Path(tempfile.mkdtemp(prefix=f"hvsc-{kind}-")) if out is None else Path(out)


def _scenario_args(scenario: Any, changes: dict[str, Any], out: Path) -> list[str]:
    """The command's scenario argument: the file, or with ``changes`` a file
    in ``out`` that includes it and lays the changes over it."""
    if isinstance(scenario, Scenario):
        raise TypeError("hil takes a scenario file (or None) and changes, not a loaded Scenario")
    if not changes:
        return [] if scenario is None else [str(scenario)]
    base = default_scenario_path() if scenario is None else Path(scenario).resolve()
    load_scenario(base, **changes)  # the same checks, with a message naming the change
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.toml"
    path.write_text(f"include = {json.dumps(str(base))}\n" + to_toml(changes))
    return [str(path)]


def to_toml(data: dict[str, Any], prefix: str = "") -> str:
    """Plain TOML of nested dicts of numbers, strings, booleans and lists."""
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v in tables:
        name = f"{prefix}{k}"
        text += f"\n[{name}]\n" + to_toml(v, f"{name}.")
    return text


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float | str):
        return json.dumps(v)  # a JSON number or string is TOML
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"{v!r}: not a TOML value (numbers, strings, booleans, lists, tables)")


def _command(argv: list[str]) -> tuple[int, str]:
    """Run an ``hvsc`` command in this process; its exit status and its
    error lines (also shown). Exit 2 (bad input) raises ValueError."""
    from hvsc.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(_Tee(err, sys.stderr)):
        try:
            status = main(argv)
        except SystemExit as exc:  # argparse and the commands' own checks
            status = exc.code if isinstance(exc.code, int) else 2
            if not isinstance(exc.code, int) and exc.code:
                print(exc.code, file=sys.stderr)
    lines = [s for s in err.getvalue().splitlines() if "error" in s or "stopped" in s]
    if status == 2:
        raise ValueError(lines[-1] if lines else f"hvsc {argv[0]}: bad input")
    return int(status), "\n".join(lines)


class _Tee(io.TextIOBase):
    """Writes to two streams: the command's errors kept and still shown."""

    def __init__(self, a: Any, b: Any) -> None:
        super().__init__()
        self.a, self.b = a, b

    def write(self, s: str) -> int:
        self.a.write(s)
        self.b.write(s)
        return len(s)


__all__ = [
    "Result", "SweepResult", "figures", "hil", "load_scenario", "plot",
    "plot_names", "run", "sweep",
]  # fmt: skip
