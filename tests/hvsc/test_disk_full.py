"""A full disk anywhere in a run or an export: one line naming the file, what fits
still written (metrics.json before the plots), no temporary file left behind.

The disk is a tmpfs of a generated size mounted for the test (root only; the
test is skipped where mounting is not allowed)."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import pytest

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


def hvsc(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    code = "import sys; from hvsc.cli import main; sys.exit(main())"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          cwd=cwd)  # fmt: skip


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
