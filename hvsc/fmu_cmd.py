"""`hvsc fmu export`: the plant as an FMI 2.0 co-simulation FMU."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fmu",
        help="export the plant as an FMI 2.0 co-simulation FMU",
        description="FMI 2.0 co-simulation. 'hvsc fmu export' writes the platform with its "
        "four cylinders as an FMU (pythonfmu; it carries hvsc's plant code and runs it in the "
        "importing tool's Python, which needs numpy and numba) and checks it with fmpy. "
        "Controller FMUs run "
        "in the loop with 'hvsc run --controller fmu:PATH'.",
    )
    fsub = p.add_subparsers(title="actions", metavar="ACTION", required=True)
    e = fsub.add_parser("export", help="write the plant FMU")
    e.add_argument("--config", type=Path,
                   help="scenario TOML whose [plant.*] tables configure the FMU (default: the "
                   "documented defaults)")  # fmt: skip
    e.add_argument("--out", type=Path, default=Path("plant.fmu"), help="FMU file to write")
    e.add_argument("--without-wrapper", action="store_true",
                   help="export even where the FMU's fmi2Error wrapper cannot be built (no C "
                   "compiler, not Linux x86_64): that FMU answers a bad parameter with "
                   "fmi2Fatal and can abort its importer at exit")  # fmt: skip
    e.set_defaults(func=export)


def export(args: argparse.Namespace) -> int:
    from engine.scenario import load_scenario
    from hvsc.fmu.export import FmuExportError, export_plant_fmu
    from hvsc.outputs import OutputError, prepare_out, print_error
    from plant.params import PlantConfig

    config = load_scenario(args.config)[0].plant if args.config else PlantConfig()
    out: Path = args.out
    if out.suffix != ".fmu":
        raise OutputError(f"--out {out}: an FMU file name ends in .fmu")
    prepare_out(out.parent if str(out.parent) else Path("."), "--out")
    try:
        export_plant_fmu(config, out, without_wrapper=args.without_wrapper)
    except FmuExportError as exc:
        print_error(args.prog, str(exc))
        return 1
    print(f"wrote {out} (FMI 2.0 co-simulation, fmpy validation passed)")
    return 0
