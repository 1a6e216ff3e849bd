"""One form for every error of the command line, argparse's own: one line
``PROG: error: MESSAGE`` on stderr, PROG the command's parser's prog (``hvsc
run``, ``hvsc fmu export``; ``hvsc`` before a command is known), whoever says
it (argparse, the command, the CLI's last resort); exit 2 for bad input, 1
for a run that failed (README, "Command line").

Bad inputs are generated for every command (values beyond their documented
ranges, unknown keys and flags, missing and non-log files, names with line
breaks in them); run failures are generated exceptions raised inside each
command, as a full disk, a library or a bug raises them."""

from __future__ import annotations

import contextlib
import errno
import io
import math
import re
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hvsc.cli import build_parser, main

COMMANDS = {  # prog: (module, the function its parser calls)
    "hvsc run": ("hvsc.run_cmd", "run"),
    "hvsc report": ("hvsc.run_cmd", "report"),
    "hvsc hil": ("hvsc.hil_cmd", "run_hil"),
    "hvsc sweep": ("hvsc.sweep_cmd", "run"),
    "hvsc tune": ("hvsc.tune_cmd", "run"),
    "hvsc indices": ("hvsc.indices_cmd", "run"),
    "hvsc linearize": ("hvsc.linearize_cmd", "run"),
    "hvsc fmu export": ("hvsc.fmu_cmd", "export"),
    "hvsc vcan": ("hvsc.vcan_cmd", "run_vcan"),
}


def test_the_commands_are_the_parsers_commands():
    """COMMANDS is every command the parser has, each under argparse's own prog."""
    import argparse

    def leaves(parser: argparse.ArgumentParser) -> set[str]:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            return {parser.prog}
        return set().union(*(leaves(p) for a in subs for p in a.choices.values()))

    assert leaves(build_parser()) == set(COMMANDS)


def toml_float(x: float) -> str:
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf") if math.isinf(x) else repr(x)


# A value certainly outside each range (docs/parameters.md): below its low end,
# above its high end, or not a number at all.
def outside(low: float, high: float) -> st.SearchStrategy[float]:
    return st.one_of(
        st.floats(max_value=low, exclude_max=True, allow_nan=False),
        st.floats(min_value=high, exclude_min=True, allow_nan=False),
        st.just(math.nan),
    )


names = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="/\0"),
                min_size=1, max_size=12).filter(lambda s: s not in (".", ".."))  # fmt: skip
"""A file name, line breaks and all (each must still be one line in the error)."""
keys = st.from_regex(r"zz_[a-z0-9_]{1,8}", fullmatch=True)
"""A TOML key no table of the project has."""


@st.composite
def bad_inputs(draw) -> tuple[str, list[str], dict[str, bytes]]:
    """(prog, argv with {dir} for the case's folder, files to put there)."""
    prog = draw(st.sampled_from([*COMMANDS, "hvsc"]))
    out = ["--out", "{dir}/out"]
    if prog == "hvsc":
        word = draw(st.from_regex(r"[a-z]{1,8}", fullmatch=True).filter(
            lambda w: w not in ("run", "report", "hil", "sweep", "tune", "indices",
                                "linearize", "fmu", "vcan")))  # fmt: skip
        return prog, [word], {}
    command = prog.split()[1:]
    flag = draw(keys).replace("_", "-")
    if prog != "hvsc vcan" and draw(st.integers(0, 9)) == 0:  # a flag no command has
        # (not vcan's: everything after ``vcan`` is the command to run in the VM)
        return prog, [*command, f"--{flag}"], {}
    if prog in ("hvsc run", "hvsc hil"):
        kind = draw(st.sampled_from(["duration", "unknown", "missing", "controller", "rate"]))
        if kind == "duration":
            text = f"duration_s = {toml_float(draw(outside(0.001, 3600)))}\n"
            return prog, [*command, "{dir}/s.toml", *out], {"s.toml": text.encode()}
        if kind == "unknown":
            text = f"{draw(keys)} = 1\n"
            return prog, [*command, "{dir}/s.toml", *out], {"s.toml": text.encode()}
        if kind == "missing":
            return prog, [*command, "{dir}/" + draw(names), *out], {}
        if kind == "controller":
            ctl = draw(st.from_regex(r"[a-z]{1,6}", fullmatch=True).filter(
                lambda c: c not in ("vsc", "pd", "pid")))  # fmt: skip
            return prog, [*command, f"--controller={ctl}", *out], {}
        if prog == "hvsc hil":
            which = draw(st.sampled_from(["--rate", "--duration", "--bus"]))
            if which == "--bus":
                bus = draw(st.from_regex(r"[a-z]{1,8}(:[a-z0-9]{0,6})?", fullmatch=True).filter(
                    lambda b: not b.startswith(("virtual", "socketcan"))))  # fmt: skip
                return prog, [*command, f"--bus={bus}", *out], {}
            low, high = (1, 5000) if which == "--rate" else (0.0, 3600)  # (0, 3600]
            return prog, [*command, f"{which}={draw(outside(low, high))!r}", *out], {}
        return prog, [*command, f"--out={draw(st.sampled_from(['', ' ']))}"], {}
    if prog == "hvsc report":
        if draw(st.booleans()):
            return prog, [*command, "{dir}/" + draw(names), *out], {}
        junk = draw(st.binary(max_size=300))  # no MCAP run log
        return prog, [*command, "{dir}/log.mcap", *out], {"log.mcap": junk}
    if prog == "hvsc sweep":
        if draw(st.booleans()):
            n = draw(st.one_of(st.integers(max_value=0), st.integers(min_value=100_001)))
            text = f'samples = {n}\n[vary."plant.payload.mass_kg"]\nvalues = [1500.0]\n'
        else:
            text = f"{draw(keys)} = 1\n"
        return prog, [*command, "{dir}/sweep.toml", *out], {"sweep.toml": text.encode()}
    if prog == "hvsc tune":
        flag, value = draw(st.sampled_from([
            ("--budget", st.integers(max_value=0)),
            ("--seed", st.one_of(st.integers(max_value=-1), st.integers(min_value=2**32))),
            ("--workers", st.integers(max_value=0)),
            ("--max-command-rms", st.floats(max_value=0.0)),
            ("--min-pressure-mpa", st.floats(max_value=0.0)),
        ]))  # fmt: skip
        return prog, [*command, "--controller", "pid", f"{flag}={draw(value)!r}", *out], {}
    if prog == "hvsc indices":
        if draw(st.booleans()):
            step = draw(st.one_of(st.floats(max_value=0.0), st.just(math.nan)))
            return prog, [*command, f"--step={step!r}", *out], {}
        text = f"[geometry]\n{draw(keys)} = 0.3\n"
        return prog, [*command, "--config", "{dir}/p.toml", *out], {"p.toml": text.encode()}
    if prog == "hvsc linearize":
        limits = (45.0, 45.0, 90.0)
        axis = draw(st.integers(0, 2))
        pose = ["0", "0", "0"]
        pose[axis] = repr(draw(outside(-limits[axis], limits[axis])))
        return prog, [*command, "--pose", *[f"{v}" for v in pose], *out], {}
    if prog == "hvsc fmu export":
        if draw(st.booleans()):  # not an FMU file name
            name = draw(st.from_regex(r"[a-z]{1,6}\.(zip|fmx|txt)", fullmatch=True))
            return prog, [*command, "--out", "{dir}/" + name], {}
        text = f"[plant.geometry]\n{draw(keys)} = 0.3\n"
        return (
            prog,
            [*command, "--config", "{dir}/p.toml", "--out", "{dir}/plant.fmu"],
            {"p.toml": text.encode()},
        )
    assert prog == "hvsc vcan"
    return prog, [*command, *draw(st.sampled_from([[], ["--"]]))], {}


def run_cli(argv: list[str]) -> tuple[int, list[str]]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = main(argv)
    return status, err.getvalue().splitlines()


def check_one_form(status: int, lines: list[str], prog: str, expected: int) -> str:
    """The one error line (and only that one), ``PROG: error: MESSAGE``;
    any other line the command's own (a warning, ``PROG: warning: ...``)."""
    assert status == expected, (status, lines)
    errors = [x for x in lines if ": error: " in x]
    assert len(errors) == 1, lines
    assert re.fullmatch(rf"{re.escape(prog)}: error: \S.*", errors[0]), errors
    assert all(x.startswith(f"{prog}: ") for x in lines), lines
    assert not any("Traceback" in x for x in lines), lines
    return errors[0]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=bad_inputs())
def test_bad_input_to_any_command_is_one_line_in_the_one_form_exit_2(case):
    prog, argv, files = case
    with tempfile.TemporaryDirectory() as d:
        for name, data in files.items():
            (Path(d) / name).write_bytes(data)
        status, lines = run_cli([a.replace("{dir}", d) for a in argv])
        check_one_form(status, lines, prog, 2)
        assert not (Path(d) / "out").exists()  # refused before any work


# What a command can raise once it runs, and the exit status it must give:
# the run failed (1) unless it is bad input found late (2).
failures = st.one_of(
    st.tuples(st.just("write"), st.sampled_from([errno.ENOSPC, errno.EFBIG, errno.EDQUOT]), names),
    st.tuples(st.just("os"), st.sampled_from([errno.ENOSPC, errno.EROFS]), names),
    st.tuples(st.just("bug"), st.sampled_from([RuntimeError, ValueError, KeyError, MemoryError,
                                                ZeroDivisionError]), st.text(max_size=40)),
    st.tuples(st.just("config"), st.just(None), st.text(max_size=40)),
)  # fmt: skip


REQUIRED = {"hvsc report": ["x.mcap"], "hvsc sweep": ["x.toml"],
            "hvsc tune": ["--controller", "pid"], "hvsc vcan": ["--", "true"]}  # fmt: skip
"""What each command's parser needs before it calls the command."""


def exception(kind: str, what: object, text: str) -> tuple[BaseException, int]:
    from engine.outputs import cannot_write
    from plant.config import ConfigError

    if kind == "write":  # a writer of engine.outputs met a full disk
        return cannot_write(Path("/d") / text, OSError(what, "x")), 1
    if kind == "os":  # a writer that is not (the CLI's last resort names the file)
        return OSError(what, "x", f"/d/{text}"), 1
    if kind == "bug":
        return what(text), 1  # type: ignore[operator]
    return ConfigError(f"/d/{text}.toml", "duration_s", "late"), 2


@settings(max_examples=120, deadline=None)
@given(prog=st.sampled_from(list(COMMANDS)), failure=failures)
def test_a_failure_inside_any_command_is_one_line_in_the_one_form(prog, failure):
    """The command's function raises; its error is said in the command's name,
    once, on one line, whatever the exception's text holds, exit 1 (2 for a
    ConfigError: bad input found late)."""
    import importlib

    exc, expected = exception(*failure)
    module, name = COMMANDS[prog]

    def fails(args):  # type: ignore[no-untyped-def]
        raise exc

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(importlib.import_module(module), name, fails)
        status, lines = run_cli([*prog.split()[1:], *REQUIRED.get(prog, [])])
    line = check_one_form(status, lines, prog, expected)
    if failure[0] in ("write", "os"):
        assert "cannot write (" in line and (failure[2] in line or "\\" in line), line
    if failure[0] == "bug":
        assert type(exc).__name__ in line and "--debug" in line


def test_an_interrupted_command_says_so_in_its_name(monkeypatch, capsys):
    import hvsc.run_cmd

    def interrupted(args):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setattr(hvsc.run_cmd, "run", interrupted)
    assert main(["run"]) == 130
    assert capsys.readouterr().err.splitlines() == ["hvsc run: interrupted (SIGINT)"]
