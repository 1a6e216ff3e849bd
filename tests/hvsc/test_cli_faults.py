"""The command line under hostile conditions: bad flags and output folders,
signals, a killed run, a full disk. Each ends in one line naming the
problem and a defined exit status, and no run loses its log."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from engine.mcap_log import read_run
from hvsc.cli import main

LONG = "duration_s = 120.0\n[disturbance]\ntorque_step_nm = [0, 0, 0]\n"


def one_line_error(capsys) -> str:
    err = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


@pytest.mark.parametrize("cmd", ["run", "hil", "indices", "linearize"])
def test_out_that_is_a_file_is_a_one_line_error(tmp_path, capsys, cmd):
    f = tmp_path / "file"
    f.write_text("x")
    assert main([cmd, "--out", str(f)]) == 2
    assert f"{f} is a file" in one_line_error(capsys)


@pytest.mark.parametrize("out", ["", "  "])
def test_empty_out_is_refused(capsys, out):
    assert main(["run", "--out", out]) == 2
    assert "--out: empty" in one_line_error(capsys)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_unwritable_out_is_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    assert main(["run", "--out", str(ro / "x")]) == 2
    assert "cannot write there" in one_line_error(capsys)


def test_read_only_file_system_is_refused(capsys):
    assert main(["run", "--out", "/proc/hvsc-out"]) == 2
    assert "cannot write there" in one_line_error(capsys)


def hvsc(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", "import sys; from hvsc.cli import main; sys.exit(main())", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw,
    )  # fmt: skip


def wait_for_log(path: Path, proc: subprocess.Popen, size: int = 200_000) -> None:
    """Until the run has written some of its log (the run is then mid-way)."""
    for _ in range(600):
        if path.exists() and path.stat().st_size > size:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError("the run wrote no log")


def holders(path: Path) -> list[int]:
    """Processes with ``path`` open."""
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") == str(path):
                    out.append(int(pid))
            except OSError:
                pass
    return out


@pytest.mark.slow
def test_sigkill_of_the_run_leaves_a_finished_readable_log(tmp_path):
    scen = tmp_path / "long.toml"
    scen.write_text(LONG)
    out = tmp_path / "out"
    proc = hvsc("run", str(scen), "--out", str(out), "--no-progress")
    log = out / "run.mcap"
    wait_for_log(log, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    time.sleep(1.0)
    assert holders(log.resolve()) == []  # the writer saw its pipe close and finished
    with log.open("rb") as fh:  # a complete file: its summary and index are there
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics.message_count > 1000
    run = read_run(log)
    assert not run.truncated and run.channels["/platform/state"]["t"].size > 100


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_sigint_and_sigterm_finish_the_log_and_write_the_report(tmp_path, sig, status):
    scen = tmp_path / "long.toml"
    scen.write_text(LONG)
    out = tmp_path / "out"
    proc = hvsc("run", str(scen), "--out", str(out), "--no-progress")
    wait_for_log(out / "run.mcap", proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == status, err
    assert "Traceback" not in err and "stopped by" in err
    run = read_run(out / "run.mcap")
    assert not run.truncated
    assert (out / "report.html").exists() and (out / "metrics.json").exists()
    n = run.channels["/platform/state"]["t"].size
    assert 100 < n < 120_000  # what was logged, not the whole run
    # and the report says so: not "truncated": false with its targets met
    lg = json.loads((out / "metrics.json").read_text())["log"]
    assert lg["truncated"] and not lg["file_cut"] and lg["scenario_duration_s"] == 120.0
    assert lg["coverage_pct"] == pytest.approx(100 * n * 1e-3 / 120.0, rel=1e-6)
    assert "ends early" in (out / "report.md").read_text()


@pytest.mark.slow
def test_a_full_disk_during_the_run_is_one_line_and_exit_1(tmp_path):
    """RLIMIT_FSIZE makes writes past 300 kB fail like a full disk (EFBIG)."""
    scen = tmp_path / "long.toml"
    scen.write_text("duration_s = 20.0\n")
    out = tmp_path / "out"
    # Compile the kernels first: under the limit numba could not write its cache.
    warm = tmp_path / "warm.toml"
    warm.write_text("duration_s = 0.05\n")
    assert main(["run", str(warm), "--out", str(tmp_path / "warm"), "--no-progress"]) == 0
    code = (
        "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        "resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000)); "
        "from hvsc.cli import main; sys.exit(main())"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, "run", str(scen), "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    err = [x for x in proc.stderr.splitlines() if x.strip()]
    assert proc.returncode == 1, proc.stderr
    assert len(err) == 1 and "Traceback" not in err[0] and "File too large" in err[0], err
    # No half-written report under its final name.
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "module"),
    [
        (["run"], "hvsc.run_cmd"),
        (["hil", "--mode", "lockstep"], "hvsc.hil_cmd"),
        (["hil", "--mode", "realtime", "--bus", "virtual:stopped"], "hvsc.hil_cmd"),
    ],
    ids=["run", "hil-lockstep", "hil-realtime"],
)
def test_a_signal_before_the_first_cycle_ends_with_its_status(
    tmp_path, capsys, monkeypatch, argv, module
):
    """SIGTERM after the command started but before the run's first cycle (in
    real time: while the kernels load, before any socket opens; found by a
    stranger's attack, exit 1): there is no cycle to report on, so the one
    line says so, and the exit status is still the signal's (143)."""
    import importlib

    from engine.signals import STOP

    cmd = importlib.import_module(module)
    start_live = cmd.start_live

    def signalled(*args, **kwargs):  # the signal's handler, as it lands here
        STOP.signal_name = "SIGTERM"
        return start_live(*args, **kwargs)

    monkeypatch.setattr(cmd, "start_live", signalled)
    scen = tmp_path / "short.toml"
    scen.write_text("duration_s = 0.2\n")
    status = main([*argv, str(scen), "--out", str(tmp_path / "out"), "--no-progress"])
    line = one_line_error(capsys)
    assert status == 143, line
    assert "stopped by SIGTERM" in line and "no cycle" in line
