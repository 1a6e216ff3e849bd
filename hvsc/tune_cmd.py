"""`hvsc tune`: tune a controller's gains on a tuning scenario, on Dask."""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

from engine.scenario import Scenario
from hvsc.outputs import out_folder, prepare_out, print_error, write_text_atomic
from hvsc.sweep_cmd import _positive, scheduler_address
from hvsc.tuning import Limits


def default_tuning_scenarios() -> list[Path]:
    """The embedded tuning scenarios (engine/data/tuning*.toml): none is an evaluation
    scenario; the second has the hydraulics off nominal (robustness)."""
    from importlib import resources

    data = resources.files("engine") / "data"
    return [Path(str(data / "tuning.toml")), Path(str(data / "tuning_soft.toml"))]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="tune a controller's gains (differential evolution on Dask)",
        description="Minimise the worst axis' RMS tracking error on a tuning scenario under "
        "limits on valve-command RMS, chattering and minimum chamber pressure; write "
        "OUT/tuned_<controller>.toml (a scenario fragment: include it from a scenario) and "
        "OUT/tune.json. Every controller is tuned with the same procedure and limits.",
    )
    p.add_argument("--controller", choices=("vsc", "pd", "pid"), required=True)
    p.add_argument("--scenario", type=Path, action="append",
                   help="tuning scenario; repeat for several (the worst counts); default: the "
                   "embedded nominal and soft-hydraulics ones")  # fmt: skip
    p.add_argument("--budget", type=_positive, default=300,
                   help="closed-loop runs, at most (every candidate runs every scenario; "
                   "one run per scenario checks the written fragment)")  # fmt: skip
    p.add_argument("--seed", type=_seed, default=0, help="seed of the optimiser (0..2**32-1)")
    p.add_argument("--out", type=out_folder, default=Path("out/tune"), help="output folder")
    p.add_argument(
        "--scheduler",
        type=scheduler_address,
        help="address of a running Dask scheduler (tcp://host:8786)",
    )
    p.add_argument("--workers", type=_positive, help="local cluster size (default: all cores)")
    limits = Limits()
    p.add_argument("--max-command-rms", type=float, default=limits.command_rms)
    p.add_argument("--max-chattering", type=float, default=limits.chattering_index)
    p.add_argument("--min-pressure-mpa", type=float, default=limits.min_pressure_mpa)
    p.set_defaults(func=run)


def _seed(text: str) -> int:
    """argparse type of ``--seed``: 0..2**32-1 as scipy takes it (checked before a cluster)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 0 <= n < 2**32:
        raise argparse.ArgumentTypeError(f"{n} is outside 0..{2**32 - 1}")
    return n


def run(args: argparse.Namespace) -> int:
    from engine.scenario import load_scenario
    from hvsc.sweep_run import SweepError, dask_client, warm_up
    from hvsc.tuning import KNOBS, fragment, plan, tune

    sources = args.scenario or default_tuning_scenarios()
    scenarios = tuple(load_scenario(p)[0] for p in sources)
    scenario = scenarios[0]
    limits = Limits(args.max_command_rms, args.max_chattering, args.min_pressure_mpa)
    for name, v in (("--max-command-rms", limits.command_rms),
                    ("--max-chattering", limits.chattering_index),
                    ("--min-pressure-mpa", limits.min_pressure_mpa)):  # fmt: skip
        if not v > 0:
            print_error(args.prog, f"{name} must be positive, got {v}")
            return 2
    try:
        plan(args.budget, args.controller, len(scenarios))
    except ValueError as exc:
        print_error(args.prog, f"--budget {exc}")
        return 2
    out = prepare_out(args.out)
    try:
        with dask_client(args.scheduler, args.workers) as client:
            client.run(warm_up)

            def dask_map(func, iterable):  # type: ignore[no-untyped-def,unused-ignore]
                return client.gather(client.map(func, list(iterable), pure=False))

            result = tune(scenarios, args.controller, args.budget, limits, dask_map, args.seed)
    except SweepError as exc:
        print_error(args.prog, str(exc))
        return 1
    names = (
        "the embedded engine/data/tuning.toml and tuning_soft.toml"
        if args.scenario is None
        else ", ".join(str(p) for p in sources)
    )
    header = (
        f"hvsc tune --controller {args.controller} --budget {args.budget} --seed {args.seed}\n"
        f"tuning scenarios (the worst counts): {names}\n"
        f"objective: worst-axis RMS error (% of amplitude); limits: valve-command RMS <= "
        f"{limits.command_rms:g}, chattering index <= {limits.chattering_index:g}, chamber "
        f"pressure >= {limits.min_pressure_mpa:g} MPa\n"
        f"differential evolution (scipy), {result.evaluations} candidates x {len(scenarios)} "
        "scenarios, started from the scenario's gains\n"
        f"tuned: J = {result.j:.4g} ({result.parts.get('error_pct', float('nan')):.3f} % error); "
        f"start: J = {result.start_j:.4g}"
    )
    frag = out / f"tuned_{args.controller}.toml"
    write_text_atomic(frag, fragment(scenario, result, header))
    # The fragment, read back through a scenario that includes it: what a user gets.
    # (in a folder of its own: the output folder gets only the outputs, even when full)
    with tempfile.TemporaryDirectory(prefix="hvsc-tune-") as folder:
        check = Path(folder) / f"check_{args.controller}.toml"
        paths = [str(Path(sources[0]).resolve()), str(frag.resolve())]
        check.write_text(f"include = {json.dumps(paths)}\n")
        tuned_scenario, _ = load_scenario(check)
    tuned = tuple(
        dataclasses.replace(sc, **{args.controller: getattr(tuned_scenario, args.controller)})
        for sc in scenarios
    )
    j_frag, parts_frag = evaluate_gains(tuned, args.controller, limits)
    write_text_atomic(out / "tune.json", json.dumps({
        "controller": args.controller, "scenarios": [str(p) for p in sources],
        "budget": args.budget, "runs": result.runs + len(scenarios),
        "evaluations": result.evaluations, "seed": args.seed,
        "knobs": [k.path for k in KNOBS[args.controller]],
        "log10_values": [float(v) for v in result.x],
        "tuned": {"J": result.j, **result.parts},
        "tuned_from_fragment": {"J": j_frag, **parts_frag},
        "start": {"J": result.start_j, **result.start_parts},
        "best_J_per_generation": result.history,
    }, indent=2) + "\n")  # fmt: skip
    print(
        f"{args.controller}: J {result.start_j:.4g} -> {j_frag:.4g} (worst-axis RMS error "
        f"{result.start_parts.get('error_pct', float('nan')):.3f} % -> "
        f"{parts_frag.get('error_pct', float('nan')):.3f} %) in {result.evaluations} candidate "
        f"evaluations ({result.runs + len(scenarios)} closed-loop runs with the fragment "
        f"check; budget {args.budget})"
    )
    print(f"wrote {frag} and {out / 'tune.json'}")
    return 0


def evaluate_gains(
    scenarios: tuple[Scenario, ...], kind: str, limits: Limits
) -> tuple[float, dict]:
    """The worst J of the scenarios' own gains (the fragment's, after the TOML round trip)."""
    from engine.batch import run_metrics
    from hvsc.tuning import score

    results = [score(m, status, limits) for status, _, m in
               (run_metrics(sc, kind) for sc in scenarios)]  # fmt: skip
    return max(results, key=lambda r: r[0])
