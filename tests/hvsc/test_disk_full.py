"""A full disk anywhere in a command's output, or an output folder that is
read-only: one line naming the file (or folder), a non-zero exit, what fits
still written (the numbers before the plots), every file left complete and
no temporary file left behind.

The disk is a tmpfs of a generated size mounted for the test (root only; the
test is skipped where mounting is not allowed); its size is drawn across the
whole of the command's output, so the disk fills at every point of it."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, event, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.slow
SIZES_KIB = sorted(random.Random(24).sample(range(96, 3000, 8), 4))


@pytest.fixture
def small_disk(tmp_path, request):
    mount = tmp_path / "disk"
    mount.mkdir()
    size = request.param
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}k", "tmpfs", str(mount)],
                          capture_output=True, text=True)  # fmt: skip
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


ROOT = Path(__file__).resolve().parents[2]


def hvsc(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``hvsc *args`` in a fresh interpreter in ``cwd``, importing this checkout
    (a relative PYTHONPATH would resolve against ``cwd``, an installed copy win)."""
    code = "import sys; from hvsc.cli import main; sys.exit(main())"
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "PYTHONPATH": path})  # fmt: skip


def check_one_line_naming_a_file(proc: subprocess.CompletedProcess, disk: Path) -> None:
    errors = [line for line in proc.stderr.splitlines() if "error" in line]
    assert "Traceback" not in proc.stderr and "--debug" not in proc.stderr
    assert len(errors) == 1, proc.stderr
    assert str(disk) in errors[0] and ("No space" in errors[0] or "space" in errors[0]), errors


@pytest.mark.parametrize("small_disk", SIZES_KIB, indirect=True)
def test_a_run_on_a_full_disk_says_which_file_and_keeps_what_fits(tmp_path, small_disk):
    scen = tmp_path / "s.toml"
    scen.write_text("duration_s = 0.3\n")
    out = small_disk / "run"
    proc = hvsc("run", str(scen), "--out", str(out), "--no-progress", cwd=tmp_path)
    left = sorted(p.name for p in out.iterdir()) if out.exists() else []
    assert not [n for n in left if n.endswith(".tmp")], left
    if proc.returncode == 0:  # it all fitted
        assert {"run.mcap", "metrics.json", "report.html"} <= set(left)
        return
    assert proc.returncode == 1, proc.stderr
    check_one_line_naming_a_file(proc, small_disk)
    if any(n.endswith(".png") or n.startswith("report") for n in left):
        json.loads((out / "metrics.json").read_text())  # the numbers came first, whole


#: Disk sizes for the export: most below the FMU's size (about 590 kB), one perhaps not.
EXPORT_KIB = sorted(random.Random(2024).sample(range(16, 700, 8), 3))


@pytest.mark.parametrize("small_disk", EXPORT_KIB, indirect=True)
def test_an_fmu_export_on_a_full_disk_leaves_no_temporary_file(tmp_path, small_disk):
    """The export writes the FMU beside its destination under a temporary name
    and renames it: a disk that fills up leaves neither name behind."""
    import zipfile

    dest = small_disk / "plant.fmu"
    proc = hvsc("fmu", "export", "--out", str(dest), cwd=tmp_path)
    if proc.returncode == 0:  # it fitted: the whole FMU, nothing else
        assert [p.name for p in small_disk.iterdir()] == ["plant.fmu"]
        with zipfile.ZipFile(dest) as z:
            assert z.testzip() is None
        return
    assert proc.returncode == 1, proc.stderr
    check_one_line_naming_a_file(proc, small_disk)
    assert str(dest) in proc.stderr
    assert list(small_disk.iterdir()) == []


def test_plots_that_do_not_fit_leave_a_report_that_says_so(tmp_path, monkeypatch, capsys):
    # A disk that holds the log, metrics.json and the report's text but no
    # PNG: every figure's savefig fails as a full disk fails it (ENOSPC).
    import errno

    from matplotlib.figure import Figure

    from hvsc.cli import main

    def full(self, fname, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(fname))

    monkeypatch.setattr(Figure, "savefig", full)
    scen = tmp_path / "s.toml"
    scen.write_text("duration_s = 0.3\n")
    out = tmp_path / "run"
    status = main(["run", str(scen), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert status == 1
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and ".png: cannot write (No space left on device)" in errors[0], err
    left = {p.name for p in out.iterdir()}
    assert {"run.mcap", "metrics.json", "report.md", "report.html"} <= left
    assert not [n for n in left if n.endswith((".png", ".tmp"))], left
    json.loads((out / "metrics.json").read_text())
    md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    note = next(line for line in md.splitlines() if "Plots missing" in line)
    assert "tracking.png" in note and "No space left on device" in note
    assert "Plots missing" in page and "<img" not in page and "![" not in md
    assert "### Tracking error" in md  # the tables are all there


# ---------------------------------------------------------------- every command
#
# Each command below runs on a tmpfs of a generated number of pages, from one
# page to a little more than its whole output (measured: hil 0.3 s ~610
# pages, sweep of 2 short runs with a re-run ~650, report ~480, indices at 2
# deg ~92, linearize ~116, tune 2), so that it fills at any point of it.

PNG_END = b"IEND\xaeB`\x82"
SPACE = "No space left on device"


def complete(path: Path) -> None:
    """``path`` is a whole file of its kind, as its own reader takes it."""
    import csv
    import tomllib

    data = path.read_bytes()
    name = path.name
    if name.endswith(".png"):
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data.endswith(PNG_END), name
    elif name.endswith(".json"):
        json.loads(data)
    elif name.endswith(".html"):
        assert data.rstrip().endswith(b"</html>"), name
    elif name.endswith(".md"):
        assert data.decode().strip(), name
    elif name.endswith(".parquet"):
        import pyarrow.parquet as pq

        assert pq.read_table(path).num_rows > 0
    elif name.endswith(".mcap"):  # a log the disk cut is kept when it holds a complete chunk
        from engine.mcap_log import read_run

        assert read_run(path).message_count > 0
    elif name == "frames.log":
        import can

        assert data.endswith(b"\n") or not data
        assert sum(1 for _ in can.CanutilsLogReader(str(path))) == data.count(b"\n")
    elif name.endswith(".toml"):
        tomllib.loads(data.decode())
    elif name.endswith(".csv"):
        rows = list(csv.reader(data.decode().splitlines()))
        assert len(rows) > 1 and len({len(r) for r in rows}) == 1, name
    else:
        raise AssertionError(f"unexpected output {path}")


@contextmanager
def on_small_disk(tmp_path: Path, pages: int, args, setup=None):
    """Run ``hvsc *args(disk)`` on a fresh disk of ``pages`` pages; gives
    (the finished process, the disk's files: relative path -> size, the disk)
    while the disk is still there, each file checked complete."""
    import tempfile

    from ..small_disk import files_under, small_disk

    folder = Path(tempfile.mkdtemp(dir=tmp_path))
    with small_disk(folder / "disk", pages) as disk:
        if setup is not None:
            setup(disk)
        proc = hvsc(*args(disk), cwd=folder)
        left = files_under(disk)
        for name in left:
            if not name.startswith("input"):  # what the test put there
                complete(disk / name)
        yield proc, left, disk


def check_failure(proc, left: dict[str, int], disk: Path, prefix: str = "") -> Path:
    """A refused write: exit 1, one error line naming a file on the disk once
    with the reason once, no traceback, no temporary; returns the named file."""
    import re

    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr and "--debug" not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, proc.stderr
    assert errors[0].count(SPACE) == 1, errors  # said once, however many files it stopped
    named = re.search(r"(/\S+): cannot write", errors[0])
    assert named and named[1].startswith(str(disk)), errors
    path = Path(named[1])
    rel = str(path.relative_to(disk))
    assert rel not in left or path.name == "run.mcap", (rel, left)  # never half a file
    hidden = [
        n for n in left if Path(n).name.startswith(".") or n.endswith((".tmp", ".recovering"))
    ]
    assert not hidden, hidden
    return path


def numbers_before_plots(left: dict[str, int], folder: str, numbers: set[str]) -> None:
    """In ``folder`` of the disk: a plot or a report only where its numbers are."""
    here = {Path(n).name for n in left if str(Path(n).parent) == folder}
    if any(n.endswith((".png", ".html")) or n.startswith("report.") for n in here):
        assert numbers <= here, (folder, sorted(here))


def full_disks(examples: int):
    """Each example is a whole command in a subprocess: a few, no shrinking."""
    return settings(max_examples=examples, deadline=None, derandomize=True,
                    phases=[Phase.explicit, Phase.generate],
                    suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip


FULL = full_disks(4)


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("scenario") / "s.toml"
    p.write_text("duration_s = 0.3\n")
    return p


@FULL
@given(pages=st.integers(1, 680))
def test_hil_on_a_full_disk(tmp_path, short_scenario, pages):
    args = lambda d: ["hil", str(short_scenario), "--out", str(d / "o"), "--no-progress"]  # noqa: E731
    with on_small_disk(tmp_path, pages, args) as (proc, left, disk):
        outputs = {"run.mcap", "frames.log", "hil.json", "metrics.json", "report.md", "report.html"}
        if proc.returncode == 0:
            assert {f"o/{n}" for n in outputs} <= set(left)
            return
        check_failure(proc, left, disk)
        numbers_before_plots(left, "o", {"metrics.json", "run.mcap"})
        if "o/frames.log" in left and "o/hil.json" in left:  # the frames and their count agree
            n = json.loads((disk / "o/hil.json").read_text()).get("candump_frames")
            assert n is None or n == (disk / "o/frames.log").read_bytes().count(b"\n")


@pytest.fixture(scope="module")
def run_log(tmp_path_factory, short_scenario) -> Path:
    from hvsc.cli import main

    out = tmp_path_factory.mktemp("run")
    assert main(["run", str(short_scenario), "--out", str(out), "--no-progress",
                 "--no-margins"]) == 0  # fmt: skip
    return out / "run.mcap"


@FULL
@given(pages=st.integers(1, 520))
def test_report_on_a_full_disk(tmp_path, run_log, pages):
    args = lambda d: ["report", str(run_log), "--out", str(d / "o")]  # noqa: E731
    with on_small_disk(tmp_path, pages, args) as (proc, left, disk):
        if proc.returncode == 0:
            assert {"o/metrics.json", "o/report.md", "o/report.html"} <= set(left)
            return
        check_failure(proc, left, disk)
        numbers_before_plots(left, "o", {"metrics.json"})


@full_disks(3)
@given(spare=st.integers(0, 140))
def test_report_recover_on_a_full_disk_leaves_the_log_as_it_was(tmp_path, run_log, spare):
    """--recover rewrites the log beside itself: on a disk with room for the log
    and ``spare`` pages more (less than its copy takes), the rewrite fails
    naming the log, which is left byte for byte as it was."""
    import math

    from ..small_disk import PAGE

    original = run_log.read_bytes()
    pages = math.ceil(len(original) / PAGE) + spare

    def put_log(disk: Path) -> None:
        (disk / "input.mcap").write_bytes(original)

    args = lambda d: ["report", "--recover", str(d / "input.mcap"), "--out", str(d / "o")]  # noqa: E731
    with on_small_disk(tmp_path, pages, args, put_log) as (proc, left, disk):
        if proc.returncode == 0:  # the rewrite fitted (it is smaller than the log when whole)
            return
        assert proc.returncode == 1, proc.stderr
        errors = [line for line in proc.stderr.splitlines() if "error" in line]
        assert len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr
        if f"{disk / 'input.mcap'}: cannot write ({SPACE})" in errors[0]:
            assert set(left) == {"input.mcap"}  # no report of a log that was not recovered
        else:  # recovered, then the report did not fit
            check_failure(proc, left, disk)


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("sweep") / "sweep.toml"
    p.write_text(
        'scenario = "default"\nsamples = 2\nseed = 1\nrerun_worst = 1\n[set]\nduration_s = 0.3\n'
        '[vary."plant.payload.mass_kg"]\ndistribution = "uniform"\nlow = 1200.0\nhigh = 2400.0\n'
    )
    return p


@full_disks(3)
@given(pages=st.integers(1, 720))
def test_sweep_on_a_full_disk(tmp_path, sweep_file, pages):
    args = lambda d: ["sweep", str(sweep_file), "--out", str(d / "o"), "--workers", "1",  # noqa: E731
                      "--no-progress"]  # fmt: skip
    with on_small_disk(tmp_path, pages, args) as (proc, left, disk):
        if proc.returncode == 0:
            assert {"o/runs.parquet", "o/summary.json", "o/summary.html"} <= set(left)
            assert any(n.startswith("o/worst/sample-") and n.endswith("report.html") for n in left)
            return
        check_failure(proc, left, disk)
        numbers_before_plots(left, "o", {"runs.parquet", "summary.json"})
        worst = {str(Path(n).parent) for n in left if n.startswith("o/worst/")}
        for folder in worst:  # a re-run's report only with the table and summary before it
            assert {"o/runs.parquet", "o/summary.json", "o/summary.html"} <= set(left)
            numbers_before_plots(left, folder, {"metrics.json", "run.mcap"})


@full_disks(3)
@given(pages=st.integers(1, 3))
def test_tune_on_a_full_disk(tmp_path, short_scenario, pages):
    args = lambda d: ["tune", "--controller", "pid", "--scenario", str(short_scenario),  # noqa: E731
                      "--budget", "12", "--workers", "1", "--out", str(d / "o")]  # fmt: skip
    with on_small_disk(tmp_path, pages, args) as (proc, left, disk):
        if proc.returncode == 0:
            assert set(left) == {"o/tuned_pid.toml", "o/tune.json"}
            return
        check_failure(proc, left, disk)
        assert set(left) <= {"o/tuned_pid.toml"}  # the fragment first, its check's record after


@FULL
@given(pages=st.integers(1, 100))
def test_indices_on_a_full_disk(tmp_path, pages):
    args = lambda d: ["indices", "--step", "2", "--out", str(d / "o")]  # noqa: E731
    with on_small_disk(tmp_path, pages, args) as (proc, left, disk):
        tables = {"tables.csv", "tables.md", "indices.json", "tables_vs_paper.csv",
                  "tables_vs_paper.md"}  # fmt: skip
        if proc.returncode == 0:
            assert {f"o/{n}" for n in tables} <= set(left) and len(left) == len(tables) + 3
            return
        check_failure(proc, left, disk)
        numbers_before_plots(left, "o", tables)


@FULL
@given(pages=st.integers(1, 125))
def test_linearize_on_a_full_disk(tmp_path, pages):
    args = lambda d: ["linearize", "--no-margins", "--out", str(d / "o")]  # noqa: E731
    with on_small_disk(tmp_path, pages, args) as (proc, left, disk):
        if proc.returncode == 0:
            assert set(left) == {f"o/{n}" for n in ("linearization.json", "bode_psi.png",
                                 "bode_theta.png", "bode_phi.png", "bode_map.png")}  # fmt: skip
            return
        check_failure(proc, left, disk)
        numbers_before_plots(left, "o", {"linearization.json"})


@FULL
@given(pages=st.integers(1, 680))
def test_realtime_hil_on_a_full_disk(tmp_path, short_scenario, pages):
    """``hvsc hil --mode realtime`` (the drive side a thread on the virtual bus,
    as on every host): the master's files fail as lockstep's do."""
    args = lambda d: ["hil", str(short_scenario), "--mode", "realtime", "--out", str(d / "o"),  # noqa: E731
                      "--no-progress"]  # fmt: skip
    with on_small_disk(tmp_path, pages, args) as (proc, left, disk):
        outputs = {"run.mcap", "frames.log", "hil.json", "metrics.json", "report.md", "report.html"}
        event(f"exit {proc.returncode}")
        if proc.returncode == 0:
            assert {f"o/{n}" for n in outputs} <= set(left)
            return
        check_failure(proc, left, disk)
        numbers_before_plots(left, "o", {"metrics.json", "run.mcap"})
        if "o/hil.json" in left:  # the master's verdict, whole
            assert "cycles" in json.loads((disk / "o/hil.json").read_text())


@full_disks(4)
@given(pages=st.integers(1, 120))
def test_the_drive_process_on_a_full_disk_loses_neither_its_history_nor_half_a_log(tmp_path, pages):
    """The real-time drive process (as over SocketCAN, here on a virtual bus of
    its own) with its output folder on a small disk, printing more than the
    disk may hold (Python's import-time profile, about 100 kB): its history
    reaches the master whatever the disk (it never touches it); its log is
    written whole, byte for byte what it printed, or not at all, with one line
    naming it and no temporary left."""
    import tempfile

    from engine.scenario import load_scenario
    from hil.drive_side import LOG_NAME, DriveProcess
    from plant.state import STATE

    from ..small_disk import files_under, small_disk

    scen = tmp_path / "s.toml"
    scen.write_text("duration_s = 0.2\n")
    sc, _ = load_scenario(scen)
    folder = Path(tempfile.mkdtemp(dir=tmp_path))
    os.environ["PYTHONPROFILEIMPORTTIME"] = "1"
    try:
        with small_disk(folder / "disk", pages) as disk:
            proc = DriveProcess(sc, "virtual", scen)
            proc.wait_ready()
            history = proc.finish(disk)
            assert history.x.shape == (sc.n_cycles + 1, STATE.size)
            printed = bytes(proc._output)
            left = files_under(disk)
            event("log written" if proc.log_error is None else "log refused")
            if proc.log_error is None:
                assert left == {LOG_NAME: len(printed)}
                assert (disk / LOG_NAME).read_bytes() == printed
            else:
                assert left == {}, left
                assert str(proc.log_error) == f"{disk / LOG_NAME}: cannot write ({SPACE})"
    finally:
        del os.environ["PYTHONPROFILEIMPORTTIME"]


@full_disks(12)
@given(pages=st.integers(1, 16), old=st.booleans())
def test_device_files_on_a_full_disk(tmp_path, pages, old):
    """``python -m hil.device_files --out DISK``: each of the four files is the
    old one or the whole new one (renamed over it), never half; the refused
    ones are named in one line (the first in full, the others by name), exit
    1; nothing hidden left. ``old``: an older set is there first."""
    import contextlib
    import io
    import re
    import tempfile

    from hil import device_files as df

    from ..small_disk import files_under, small_disk

    new = {df.EDS_NAME: df.eds_text(), df.DBC_NAME: df.dbc_text(),
           df.EDS_FD_NAME: df.eds_text(fd=True), df.DBC_FD_NAME: df.dbc_text(fd=True)}  # fmt: skip
    folder = Path(tempfile.mkdtemp(dir=tmp_path))
    with small_disk(folder / "disk", pages) as disk:
        before = {}
        if old:
            for name in new:
                with contextlib.suppress(OSError):  # as much of the old set as fits
                    (disk / name).write_text(f"old {name}\n")
                    before[name] = f"old {name}\n"
            for name in set(new) - set(before):
                (disk / name).unlink(missing_ok=True)
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            status = df.main(["--out", str(disk)])
        left = files_under(disk)
        assert not [n for n in left if n.startswith(".")], left
        refused = [n for n in new if (disk / n).exists() is False or
                   (disk / n).read_text() != new[n]]  # fmt: skip
        for name in left:
            assert (disk / name).read_text() in (new[name], before.get(name)), name
        event(f"{len(refused)} of 4 refused")
        if status == 0:
            assert refused == [] and err.getvalue() == ""
            return
        assert status == 1 and refused
        lines = err.getvalue().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"{df.PROG}: error: "), lines
        assert lines[0].count(SPACE) == 1
        first = re.search(r"error: (/\S+): cannot write", lines[0])
        assert first and Path(first[1]).name == refused[0], (lines, refused)
        assert all(n in lines[0] for n in refused)


def test_device_files_into_a_read_only_folder_is_one_line_naming_it(tmp_path, capsys):
    from hil import device_files as df

    from ..small_disk import files_under, read_only_folder

    with read_only_folder(tmp_path / "ro") as ro:
        assert df.main(["--out", str(ro)]) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"{df.PROG}: error: --out {ro}: cannot write"), (
            err
        )
        assert files_under(ro) == {}


# ------------------------------------------------------------ a read-only folder


READ_ONLY_COMMANDS = ["run", "hil", "report", "sweep", "tune", "indices", "linearize", "fmu"]


def read_only_cases(tmp: Path) -> dict[str, list[str]]:
    """Every command that writes, its output under ``{out}``."""
    scen = tmp / "s.toml"
    scen.write_text("duration_s = 0.3\n")
    sweep = tmp / "sweep.toml"
    sweep.write_text('samples = 1\n[vary."plant.payload.mass_kg"]\nvalues = [1500.0]\n')
    return {
        "run": ["run", str(scen), "--out", "{out}", "--no-progress"],
        "hil": ["hil", str(scen), "--out", "{out}", "--no-progress"],
        "report": ["report", str(tmp / "log.mcap"), "--out", "{out}"],
        "sweep": ["sweep", str(sweep), "--out", "{out}", "--workers", "1", "--no-progress"],
        "tune": ["tune", "--controller", "pid", "--scenario", str(scen), "--out", "{out}"],
        "indices": ["indices", "--out", "{out}"],
        "linearize": ["linearize", "--out", "{out}"],
        "fmu": ["fmu", "export", "--out", "{out}/plant.fmu"],
    }


@pytest.mark.parametrize("inside", [False, True], ids=["the-folder", "a-folder-in-it"])
@pytest.mark.parametrize("command", READ_ONLY_COMMANDS)
def test_a_read_only_output_folder_is_one_line_before_any_work(tmp_path, run_log, capsys,
                                                              command, inside):  # fmt: skip
    """Every command checks its output folder before its work: a read-only
    one is one line naming it, exit 2 (nothing could be done), nothing written."""
    import shutil

    from hvsc.cli import main

    from ..small_disk import files_under, read_only_folder

    shutil.copyfile(run_log, tmp_path / "log.mcap")
    argv = read_only_cases(tmp_path)[command]
    with read_only_folder(tmp_path / "ro") as ro:
        out = ro / "o" if inside else ro
        capsys.readouterr()
        status = main([a.replace("{out}", str(out)) for a in argv])
        err = [x for x in capsys.readouterr().err.splitlines() if "error" in x]
        assert status == 2, err
        assert len(err) == 1 and "Traceback" not in err[0] and "--debug" not in err[0], err
        assert f"{out}: cannot write there" in err[0], err
        assert files_under(ro) == {}


def test_report_recover_of_a_log_in_a_read_only_folder_names_the_log(tmp_path, run_log, capsys):
    """--recover rewrites the log where it is: there it cannot, and says so
    in one line naming the log, exit 1, before any report."""
    import shutil
    import subprocess

    from hvsc.cli import main

    from ..small_disk import read_only_folder

    with read_only_folder(tmp_path / "ro") as ro:
        if os.geteuid() == 0:  # a read-only tmpfs cannot be written even to put the log in
            subprocess.run(["mount", "-o", "remount,rw", str(ro)], check=True)
            shutil.copyfile(run_log, ro / "run.mcap")
            subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
        else:
            ro.chmod(0o755)
            shutil.copyfile(run_log, ro / "run.mcap")
            ro.chmod(0o555)
        capsys.readouterr()
        status = main(["report", "--recover", str(ro / "run.mcap"), "--out", str(tmp_path / "r")])
        err = [x for x in capsys.readouterr().err.splitlines() if "error" in x]
        assert status == 1 and len(err) == 1, err
        assert f"{ro / 'run.mcap'}: cannot write (" in err[0] and "Traceback" not in err[0], err
        assert (ro / "run.mcap").read_bytes() == run_log.read_bytes()
        assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())


@given(st.lists(st.tuples(st.sampled_from("abcdef"), st.sampled_from([SPACE, "File too large"])),
                min_size=1, max_size=8))  # fmt: skip
def test_one_line_names_every_file_and_each_run_of_a_reason_once(failures):
    """Files that could not be written one after another: every one named; the
    reason said once per run of files that share it (a full disk fails them all)."""
    from hvsc.outputs import WriteError, one_line

    errors = [WriteError(f"/d/{n}.json: cannot write ({why})", Path(f"/d/{n}.json"))
              for n, why in failures]  # fmt: skip
    line = one_line(*errors)
    assert all(f"{n}.json" in line for n, _ in failures)
    runs = 1 + sum(a[1] != b[1] for a, b in zip(failures, failures[1:], strict=False))
    assert line.count("cannot write (") <= runs and "\n" not in line
    assert line.startswith(f"/d/{failures[0][0]}.json: cannot write ({failures[0][1]})")
