"""`hvsc sweep`: many closed-loop runs over varied parameters, on Dask."""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

from engine.signals import STOP, RunStopped
from hvsc.outputs import WriteError, copy_atomic, one_line, out_folder, prepare_out, print_error
from hvsc.sweep_spec import MAX_RUNS, SweepSpec, load_sweep, samples, scenario_data


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a parameter sweep or Monte Carlo study on Dask",
        description="Run every sample of a sweep file (see examples/sweep_payload.toml) and "
        "write OUT/runs.parquet (one row per run), OUT/summary.{json,md,html} with plots, "
        "and full logs and reports of the worst samples in OUT/worst/. Without --scheduler "
        "a local Dask cluster is started.",
    )
    p.add_argument("sweep", type=Path, help="sweep TOML file")
    p.add_argument("--out", type=out_folder, default=Path("out/sweep"), help="output folder")
    p.add_argument(
        "--scheduler",
        type=scheduler_address,
        help="address of a running Dask scheduler (tcp://host:8786)",
    )
    p.add_argument("--workers", type=_positive, help="local cluster size (default: all cores)")
    p.add_argument("--samples", type=_positive, help="Monte Carlo draws (overrides the file)")
    p.add_argument("--resume", action="store_true", help="keep OUT's finished runs, run the rest")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


_ADDRESS = re.compile(
    r"(?:(?:tcp|tls|ws|wss|ucx)://)?(?P<host>[A-Za-z0-9._-]+|\[[0-9A-Fa-f:]+\])(?::(?P<port>\d{1,5}))?"
)


def scheduler_address(text: str) -> str:
    """argparse type of ``--scheduler``: [tcp|tls|ws|wss|ucx://]host[:port], checked
    before anything starts (Dask's own parser raises deep inside the client)."""
    m = _ADDRESS.fullmatch(text.strip())
    if not m or (m["port"] and not 0 < int(m["port"]) < 65536):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a Dask scheduler address (tcp://host:8786)"
        )
    return text.strip()


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= n <= MAX_RUNS:
        raise argparse.ArgumentTypeError(f"{n} is outside 1..{MAX_RUNS}")
    return n


def run(args: argparse.Namespace) -> int:
    import pyarrow as pa
    import pyarrow.compute as pc

    from hvsc.sweep_run import SweepError, collect, dask_client, done_ids, param_columns
    from hvsc.sweep_summary import HEADLINE, worst_rows, write_summary

    spec = load_sweep(args.sweep, args.samples)
    out = prepare_out(args.out)
    parts = out / "parts"
    if parts.exists() and any(parts.iterdir()) and not args.resume:
        print_error(args.prog, f"{out} holds a sweep already: --resume it or choose another --out")
        return 2
    copy_atomic(args.sweep, out / "sweep.toml")
    everything = samples(spec)
    done = done_ids(out) if args.resume else set()
    todo = [s for s in everything if s.sample_id not in done]
    print(f"{args.prog}: {len(everything)} runs ({len(done)} done before, {len(todo)} to run)")
    t0 = time.monotonic()
    try:
        with dask_client(args.scheduler, args.workers) as client:
            if todo:
                _run_with_bar(spec, todo, out, client, not args.no_progress)
    except SweepError as exc:
        print_error(args.prog, str(exc))
        return 1
    except RunStopped as exc:
        kept = len(done_ids(out))
        print(f"{args.prog}: {exc}: {kept} finished runs kept in {parts}; continue with "
              "--resume", file=sys.stderr)  # fmt: skip
        return exc.exit_status
    wall = time.monotonic() - t0
    try:
        table = collect(out)
        params = param_columns(spec)
        summary = write_summary(table, params, out, max(5, spec.rerun_worst))
        ran = table.filter(pc.is_in(table["status"], pa.array(["ok", "unsafe", "diverged"])))
        rerun = "the worst samples were not re-run"
        STOP.check()  # a signal after the last row still stops the sweep (130 / 143)
        rerun = "the worst samples' re-runs in worst/ stop at the signal"
        _rerun_worst(spec, worst_rows(ran, params, spec.rerun_worst), out)
        STOP.check()
    except SweepError as exc:
        print_error(args.prog, str(exc))
        return 1
    except RunStopped as exc:
        # the table and the summary are written whole (atomically) before the check
        print(f"{args.prog}: {exc} after the last run: {out / 'runs.parquet'} and "
              f"{out / 'summary.json'} (.md, .html) are complete; {rerun}",
              file=sys.stderr)  # fmt: skip
        return exc.exit_status
    states = ", ".join(f"{n} {k}" for k, n in sorted(summary["status"].items()))
    finished = pc.sum(pc.is_in(table["status"], pa.array(["ok", "unsafe"]))).as_py() or 0
    if finished == 0:  # nothing to take percentiles of: the sweep failed
        reason = table["reason"][0].as_py() if "reason" in table.column_names else ""
        print_error(args.prog, f"none of the {table.num_rows} runs finished ({states}); "
                    f"sample 0: {reason}")  # fmt: skip
        return 1
    head = summary["metrics"].get(HEADLINE, {})
    nan = float("nan")
    print(
        f"{table.num_rows} runs in {wall:.1f} s ({states}); worst-axis RMS error "
        f"p50 {head.get('p50', nan):.3f} %, p95 {head.get('p95', nan):.3f} %, "
        f"max {head.get('max', nan):.3f} % of amplitude"
    )
    print(f"wrote {out / 'runs.parquet'}, {out / 'summary.html'} and plots in {out}/")
    return 0


def _run_with_bar(spec: SweepSpec, todo: list, out: Path, client: object, bar: bool) -> None:
    from tqdm import tqdm

    from hvsc.sweep_run import run_sweep

    with tqdm(total=len(todo), desc="sweep", file=sys.stderr, disable=not bar,
              unit="run") as progress:  # fmt: skip

        def update(done: int, failed: int) -> None:
            progress.n = done
            progress.set_postfix(failed=failed, refresh=False)
            progress.refresh()

        run_sweep(spec, todo, out, client, update)


def _rerun_worst(spec: SweepSpec, worst: list[dict], out: Path) -> None:
    """The worst samples again, with full MCAP logs and reports in OUT/worst/sample-N/."""
    from engine.mcap_log import LogFormatError, read_run
    from engine.scenario import Scenario
    from hvsc.report import write_report
    from hvsc.run_cmd import execute, report_failure
    from plant.config import ConfigError, ParameterError, build

    by_id = {s.sample_id: s for s in samples(spec)}
    for w in worst:
        sample = by_id[w["sample_id"]]
        folder = prepare_out(out / "worst" / f"sample-{sample.sample_id}")
        try:
            scenario = build(Scenario, scenario_data(spec, sample), f"sample {sample.sample_id}")
        except (ConfigError, ParameterError):
            continue  # an invalid sample has nothing to re-run
        path, _, stop, log_error = execute(scenario, spec.scenario_path,
                                           spec.scenario_path.parent, folder, spec.controller,
                                           False)  # fmt: skip
        try:
            write_report([read_run(path)], folder)
        except (LogFormatError, OSError) as exc:  # a full disk: the log's failure comes first
            if log_error is None:
                raise
            raise WriteError(report_failure(log_error, None, exc), log_error.path) from None
        if log_error is not None:  # a re-run whose log did not fit is no re-run
            raise WriteError(one_line(log_error), log_error.path)
        if stop is not None:
            raise stop
