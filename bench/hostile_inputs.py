"""Hostile inputs against the loaders and the command line, counted by outcome.

Generates (seeded) scenario files, CSV trajectories, special files and CLI
flag values, feeds each to the loader or to ``hvsc`` and classifies what
happened: a clean error naming the problem, a traceback (any other
exception, or more than one line on stderr), a hang (no answer within the
time limit), a wrong acceptance (accepted although a value lies outside the
physical ranges of docs/parameters.md, the oracle here), or accepted and
sane. Prints ``category.outcome: count`` lines, the total of bad outcomes
last. Runs against older checkouts too (it finds the loader where it was).

With ``--abuse`` it also runs the resource, exit-status, named-error and
plant-FMU categories (issue 24) through ``hvsc`` in subprocesses (1 GiB
address space, 60 s each), classified as clean_error, catch_all (the
"run with --debug" line), traceback, hang_or_oom, exit0_nonsense (exit 0
on an input that is invalid or a run its own metrics call unsafe) or, for the
FMU, fmi2Fatal statuses and importer aborts; ``--before TREE`` runs the same
cases against another checkout first and prints both.

Run: python bench/hostile_inputs.py [--cases N] [--abuse [--before /path/to/old/tree]]
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import argparse  # noqa: E402
import random  # noqa: E402
import resource  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

try:
    from engine.scenario import load_scenario
except ImportError:  # an older checkout
    from hvsc.scenario import load_scenario  # type: ignore[no-redef]
from controller.reference import CsvTrajectory  # noqa: E402
from plant.config import ConfigError, ParameterError  # noqa: E402

KEYS = {
    "": ["duration_s", "seed", "period_s", "controller"],
    "reference": ["kind", "amplitude_deg", "frequency_hz", "offset_deg", "ramp_s"],
    "plant.payload": ["mass_kg", "com_m"],
    "plant.cylinder": ["bore_m", "rod_m", "stroke_m", "bulk_modulus_pa", "supply_pressure_pa",
                       "relief_pressure_pa", "spool_frequency_hz", "rated_flow_l_per_min"],
    "plant.sensors": ["position_resolution_m", "pressure_noise_pa", "spool_noise"],
    "plant.simulation": ["step_s"],
    "vsc": ["lambda_per_s", "boundary_layer_rad_s", "derivative_cutoff_hz"],
    "disturbance": ["torque_step_nm", "torque_step_time_s"],
    "fault": ["leg", "time_s", "valve"],
    "hil": ["rate_hz", "bitrate"],
}  # fmt: skip
VECTOR_KEYS = {"amplitude_deg", "frequency_hz", "offset_deg", "com_m", "lambda_per_s",
               "boundary_layer_rad_s", "torque_step_nm"}  # fmt: skip
# The physical ranges (docs/parameters.md) as the oracle for "absurd".
ABSURD = {
    "duration_s": (1e-3, 3600), "period_s": (1e-4, 0.02), "mass_kg": (1, 1e5),
    "com_m": (-5, 5), "bore_m": (0.005, 1), "rod_m": (0.002, 0.9), "stroke_m": (0.005, 5),
    "bulk_modulus_pa": (1e8, 3e9), "supply_pressure_pa": (1e6, 70e6),
    "relief_pressure_pa": (1.1e6, 80e6), "spool_frequency_hz": (1, 1000),
    "rated_flow_l_per_min": (0.1, 5000), "position_resolution_m": (0, 1e-3),
    "pressure_noise_pa": (0, 1e6), "spool_noise": (0, 0.1), "step_s": (1e-6, 2e-3),
    "amplitude_deg": (0, 90), "frequency_hz": (0, 20), "offset_deg": (-90, 90),
    "ramp_s": (0, 600), "lambda_per_s": (0.01, 1e4), "boundary_layer_rad_s": (1e-6, 100),
    "derivative_cutoff_hz": (0.1, 5000), "torque_step_nm": (-1e6, 1e6),
    "torque_step_time_s": (0, 3600), "time_s": (0, 3600), "rate_hz": (1, 5000),
    "bitrate": (1e4, 1e6),
}  # fmt: skip
NUMBERS = [0, -1, 1e-300, 1e308, -1e308, 1e-9, 1e9, 0.5, 2.5, 100, 1e-4, 3, 1e6, 150.0]
TIME_LIMIT_S = 5


class Hang(Exception):
    pass


def _alarm(signum, frame):  # noqa: ANN001
    raise Hang()


def value(rng: random.Random, key: str) -> object:
    r = rng.random()
    if key in VECTOR_KEYS and r < 0.7:
        return [rng.choice(NUMBERS) for _ in range(rng.choice([3, 3, 3, 2]))]
    if r < 0.8:
        return rng.choice(NUMBERS)
    return rng.choice(["x", True, "sine", "float", [1, 2]])


def literal(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(literal(x) for x in v) + "]"
    return repr(v)


def scenario_text(rng: random.Random) -> tuple[str, bool]:
    """A scenario and whether it holds a value outside the physical ranges."""
    lines, absurd = [], False
    for table in rng.sample(sorted(KEYS), rng.randint(1, 3)):
        if table:
            lines.append(f"[{table}]")
        for key in rng.sample(KEYS[table], rng.randint(1, min(2, len(KEYS[table])))):
            v = value(rng, key)
            lines.append(f"{key} = {literal(v)}")
            lo, hi = ABSURD.get(key, (-1e300, 1e300))
            items = v if isinstance(v, list) else [v]
            if any(isinstance(x, int | float) and not isinstance(x, bool) and not lo <= x <= hi
                   for x in items):  # fmt: skip
                absurd = True
    return "\n".join(lines) + "\n", absurd


def classify(call, absurd: bool = False) -> str:  # noqa: ANN001
    signal.signal(signal.SIGALRM, _alarm)
    try:
        try:
            signal.alarm(TIME_LIMIT_S)
            call()
        finally:
            signal.alarm(0)
    except Hang:
        return "hang"
    except (ConfigError, ParameterError) as exc:
        return "clean_error" if "\n" not in str(exc) else "traceback"
    except BaseException:  # MemoryError, RecursionError, ... all count
        return "traceback"
    return "wrong_acceptance" if absurd else "accepted_sane"


def cli(args: list[str], timeout: float = 120) -> str:
    code = "import sys; from hvsc.cli import main; sys.exit(main())"
    try:
        proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                              timeout=timeout)  # fmt: skip
    except subprocess.TimeoutExpired:
        return "hang"
    err = [x for x in proc.stderr.splitlines() if x.strip() and "warning" not in x]
    if "Traceback" in proc.stderr or len(err) > 1:
        return "traceback"
    if proc.returncode == 0:
        return "accepted"
    return "clean_error"


ABUSE_LIMIT_S = 60
ABUSE_MEMORY = 2**30


def _hvsc(tree: str, args: list[str], cwd: Path, timeout: float = ABUSE_LIMIT_S) -> tuple:
    """(exit status, stderr) of ``hvsc ARGS`` run from TREE, or (None, why)."""
    code = (
        "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, "
        f"({ABUSE_MEMORY}, {ABUSE_MEMORY})); from hvsc.cli import main; sys.exit(main())"
    )
    env = {**os.environ, "PYTHONPATH": tree}
    try:
        proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                              text=True, timeout=timeout, cwd=cwd, env=env)  # fmt: skip
    except subprocess.TimeoutExpired:
        return None, f"no answer in {timeout:.0f} s"
    return proc.returncode, proc.stderr


def _outcome(status: int | None, err: str, must_fail: bool) -> str:
    lines = [x for x in err.splitlines() if x.strip() and "warning" not in x]
    if status is None or status in (-9, 137) or "MemoryError" in err:
        return "hang_or_oom"
    if "--debug" in err:
        return "catch_all"
    if "Traceback" in err or status < 0 or status > 143:
        return "traceback"
    if status == 0:
        return "exit0_nonsense" if must_fail else "accepted"
    return "clean_error" if len(lines) == 1 else "traceback"


def _zip_bomb(path: Path, member: str, size: int) -> None:
    """An FMU-looking archive whose ``member`` inflates to ``size`` zero bytes."""
    import zipfile

    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open(member, "w", force_zip64=True) as fh:
            block = b"\0" * 2**24
            for _ in range(size // len(block)):
                fh.write(block)


def abuse_cases(tmp: Path, tree: str) -> dict[str, list[tuple[list[str], bool]]]:
    """Category -> [(hvsc arguments, whether exit 0 would be nonsense)], files under tmp."""
    out = str(tmp / "o")

    def w(name: str, text: str) -> str:
        (tmp / name).write_text(text)
        return str(tmp / name)

    grid = '[vary."plant.payload.mass_kg"]\nstart = 100.0\nstop = 200.0\nnum = {n}\n'
    faults = '[[hil.faults]]\nkind = "drop"\nnode = 1\nprobability = 0.0\n' * 50_000
    bomb = tmp / "bomb.fmu"
    if not bomb.exists():
        _zip_bomb(bomb, "modelDescription.xml", 3 * 2**30 // 2)
    rows = "\n".join(f"{k * 1e-6:.6f},{(k % 7) * 0.5:g},0,0" for k in range(200_000))
    w("dense.csv", rows + "\n")
    for k in range(1100):
        w(f"inc{k}.toml", f'include = "inc{k + 1}.toml"\n')
    w("inc1100.toml", "duration_s = 0.2\n")
    pd = tmp / "PdController.fmu"
    if not pd.exists():
        subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f",
                        str(Path(tree) / "examples" / "fmu" / "pd_controller.py"), "--dest",
                        str(tmp)], capture_output=True, check=False)  # fmt: skip
    steps = "".join(f"[[reference.steps]]\ntime_s = {k * 0.001:g}\ntarget_deg = [{k % 3}.0, 0.0, "
                    "0.0]\nduration_s = 0.5\n" for k in range(3000))  # fmt: skip
    return {
        "resources": [
            (["sweep", w("g9.toml", grid.format(n=10**9)), "--out", out], True),
            (["sweep", w("g6.toml", grid.format(n=10**6)), "--out", out], True),
            (
                [
                    "hil",
                    w("faults.toml", "duration_s = 0.5\n" + faults),
                    "--out",
                    out,
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
            (["run", "--controller", f"fmu:{bomb}", "--out", out, "--no-progress"], True),
        ],
        "exit_status": [
            (
                [
                    "run",
                    w(
                        "dense.toml",
                        'duration_s = 0.5\n[reference]\nkind = "csv"\npath = "dense.csv"\n',
                    ),
                    "--out",
                    out,
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
            (
                [
                    "sweep",
                    w(
                        "invalid.toml",
                        'rerun_worst = 0\n[vary."duration_s"]\nvalues = [0.001, 0.002]\n',
                    ),
                    "--out",
                    out + "s",
                    "--workers",
                    "1",
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
            (
                [
                    "hil",
                    w("node9.toml", 'duration_s = 0.2\n[[hil.faults]]\nkind = "drop"\nnode = 9\n'),
                    "--out",
                    out,
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
            (
                [
                    "run",
                    w("steps.toml", 'duration_s = 4.0\n[reference]\nkind = "steps"\n' + steps),
                    "--out",
                    out,
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
            (
                [
                    "run",
                    w("under.toml", "duration_s = 0.3\n[log]\nflush_every_cycles = 1_0\n"),
                    "--out",
                    out,
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
            (
                [
                    "run",
                    w(
                        "unsafe.toml",
                        'duration_s = 0.6\ncontroller = "pd"\n[disturbance]\n'
                        "torque_step_time_s = 0.1\ntorque_step_nm = [200000.0, 0.0, 0.0]\n",
                    ),
                    "--out",
                    out,
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
            (["tune", "--controller", "vsc", "--budget", "1", "--out", out], True),
        ],
        "named_errors": [
            (["run", str(tmp / "inc0.toml"), "--out", out, "--no-progress"], True),
            (
                [
                    "sweep",
                    w("ok.toml", '[vary."seed"]\nvalues = [1]\n'),
                    "--scheduler",
                    "not a url",
                    "--out",
                    out,
                ],
                True,
            ),  # fmt: skip
            (["hil", "--bus", "socketcan:../../../etc", "--duration", "0.1", "--out", out], True),
            (["hil", "--bus", "socketcan:lo", "--duration", "0.1", "--out", out], True),
            (["tune", "--controller", "pd", "--seed", "-1", "--out", out], True),
            (
                [
                    "run",
                    "--controller",
                    f"fmu:{pd},{w('m1.toml', '[[inputs]]' + chr(10))}",
                    "--out",
                    out,
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
            (
                [
                    "run",
                    "--controller",
                    f"fmu:{pd},{w('m2.toml', 'inputs = ' + chr(34) + 'x' + chr(34) + chr(10))}",
                    "--out",
                    out,
                    "--no-progress",
                ],
                True,
            ),  # fmt: skip
        ],
    }


FMU_CHILD = """
import math, sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
path = sys.argv[1]
md = read_model_description(path)
vr = {v.name: v.valueReference for v in md.modelVariables}
params = [v.name for v in md.modelVariables if v.causality == "parameter"]
d = extract(path)
seen = {"error": 0, "fatal": 0, "discard": 0}
for p in params:
    for v in (math.nan, -1.0, 0.0, 1e308):
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=d, instanceName="p",
                        modelIdentifier=md.coSimulation.modelIdentifier)
        fmu.instantiate()
        try:
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.setReal([vr[p]], [v])
            fmu.exitInitializationMode()
            fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
            fmu.terminate()
        except Exception as exc:
            name = str(exc).rsplit("(", 1)[-1].rstrip(").")
            seen[name] = seen.get(name, 0) + 1
            if name == "fatal":
                continue  # pythonfmu freed the instance: any further call crashes
        fmu.freeInstance()
print(len(params) * 4, seen["fatal"], seen["error"], seen["discard"], flush=True)
"""


def fmu_counts(tree: str, tmp: Path) -> Counter[str]:
    """fmi2Fatal answers to the 56 parameter cases, and whether the importer died."""
    counts: Counter[str] = Counter()
    fmu = tmp / f"plant-{abs(hash(tree))}.fmu"
    status, err = _hvsc(tree, ["fmu", "export", "--out", str(fmu)], tmp, timeout=600)
    if status != 0:
        counts["fmu.export_failed"] += 1
        return counts
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    try:
        proc = subprocess.run([sys.executable, "-c", FMU_CHILD, str(fmu)], capture_output=True,
                              text=True, timeout=900, cwd=tmp, env=env)  # fmt: skip
    except subprocess.TimeoutExpired:
        counts["fmu.hang"] += 1
        return counts
    words = proc.stdout.split()
    if len(words) == 4:  # first answer that is not fmi2OK, per case
        counts["fmu.parameter_cases"] += int(words[0])
        counts["fmu.fatal_status"] += int(words[1])
        counts["fmu.error_status"] += int(words[2])
        counts["fmu.discard_status"] += int(words[3])
    else:
        counts["fmu.importer_died_before_the_end"] += 1
    counts["fmu.importer_aborted_at_exit"] += proc.returncode != 0
    return counts


def abuse(tree: str, tmp: Path) -> Counter[str]:
    counts: Counter[str] = Counter()
    # compile the tree's kernels first (not counted): the limit is for the cases
    (tmp / "warm.toml").write_text("duration_s = 0.05\n")
    _hvsc(tree, ["run", str(tmp / "warm.toml"), "--out", str(tmp / "warm"), "--no-progress"],
          tmp, timeout=900)  # fmt: skip
    for category, cases in abuse_cases(tmp, tree).items():
        for args, must_fail in cases:
            status, err = _hvsc(tree, args, tmp)
            counts[f"{category}.{_outcome(status, err, must_fail)}"] += 1
    counts.update(fmu_counts(tree, tmp))
    return counts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--cli", action="store_true", help="also the (slow) command-line cases")
    ap.add_argument("--abuse", action="store_true", help="resources, exit status, FMU (slow)")
    ap.add_argument("--before", help="also run --abuse against this older checkout")
    args = ap.parse_args()
    if args.abuse:
        here = str(Path(_HERE).parent)
        tmp = Path(tempfile.mkdtemp(prefix="hvsc-abuse-"))
        # absolute: the cases run with another working folder (a relative tree
        # would import whatever copy is installed)
        before = [("before", os.path.abspath(args.before))] if args.before else []
        trees = [*before, ("after", here)]
        results = {name: abuse(tree, tmp) for name, tree in trees}
        keys = sorted(set().union(*results.values()))
        for key in keys:
            for name, _ in trees:
                print(f"{name}.{key}: {results[name][key]} inputs")
        for name, _ in trees:
            bad = sum(
                v
                for k, v in results[name].items()
                if k.endswith(
                    ("catch_all", "traceback", "hang_or_oom", "exit0_nonsense", "fatal_status")
                )
            )
            print(f"{name}.abuse_bad_outcomes: {bad} inputs")
        return
    resource.setrlimit(resource.RLIMIT_AS, (6 * 2**30, 6 * 2**30))  # /dev/zero must not eat RAM
    rng = random.Random(20261214)
    counts: Counter[str] = Counter()
    tmp = Path(tempfile.mkdtemp(prefix="hvsc-hostile-"))
    for k in range(args.cases):
        text, absurd = scenario_text(rng)
        p = tmp / f"s{k}.toml"
        p.write_text(text)
        counts["scenario." + classify(lambda p=p: load_scenario(p), absurd)] += 1
    for k in range(args.cases // 2):
        rows = [
            ",".join(
                rng.choice(["0", "1", "2.5", "x", "nan", "-1", "4", "1e308", ""])
                for _ in range(rng.choice([3, 4, 4, 5]))
            )
            for _ in range(rng.randint(0, 6))
        ]
        typo = rng.random() < 0.3
        if typo:  # a typo or BOM header before good rows: taking it silently drops a line
            header = rng.choice(["\ufefftime,psi,theta,phi", "tme_s,psi_deg,theta_deg,phi_deg"])
            rows = [header, "0,0,0,0", "1,0.5,0,0", "2,0,0,1"]
        p = tmp / f"t{k}.csv"
        p.write_text("\n".join(rows))
        counts["csv." + classify(lambda p=p: CsvTrajectory.load(p), typo)] += 1
    fifo = tmp / "fifo.toml"
    os.mkfifo(fifo)
    deep = tmp / "deep.toml"
    deep.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    utf = tmp / "utf.toml"
    utf.write_bytes(b"duration_s = 2.0\n# caf\xe9\n")
    special = {"fifo": fifo, "dev_zero": Path("/dev/zero"), "folder": tmp, "deep": deep,
               "bad_utf8": utf, "nul": str(tmp / "a\0b.toml")}  # fmt: skip
    for _name, path in special.items():
        counts["special_files." + classify(lambda path=path: load_scenario(path))] += 1
    if args.cli:
        short = tmp / "short.toml"
        short.write_text("duration_s = 0.2\n")
        f = tmp / "afile"
        f.write_text("x")
        flag_cases = [
            ["hil", "--rate", "0"], ["hil", "--rate", "10000"], ["hil", "--duration", "0"],
            ["hil", "--bus", "nonsense"], ["hil", "--bus", "socketcan:"],
            ["hil", "--bus", "socketcan:doesnotexist"], ["run", str(short), "--out", ""],
            ["run", str(short), "--out", str(f)], ["run", str(short), "--out", "/proc/x"],
            ["run", "--controller", "lqr"], ["report", str(f)],
        ]  # fmt: skip
        for case in flag_cases:
            if case[0] == "hil" and "--duration" not in case:
                case = [*case, "--duration", "0.1"]
            if "--out" not in case:
                case = [*case, "--out", str(tmp / "o")]
            outcome = cli([*case, "--no-progress"] if case[0] in ("run", "hil") else case)
            # Each of these is bad input: running and exiting 0 is a wrong acceptance.
            counts[
                "cli_flags_outputs." + ("wrong_acceptance" if outcome == "accepted" else outcome)
            ] += 1
    for key in sorted(counts):
        print(f"{key}: {counts[key]} inputs")
    bad = sum(v for k, v in counts.items() if k.endswith(("traceback", "hang", "wrong_acceptance")))
    print(f"inputs_total: {sum(counts.values())} inputs")
    print(f"bad_outcomes: {bad} inputs")


if __name__ == "__main__":
    main()
