"""The real-time drive process (hil.drive_side.DriveProcess), started on the host
as a real-time run over SocketCAN starts it, here on a python-can virtual bus of
its own (no SYNC reaches it: the run's traffic is the VM's tests'). What is
checked is its life: ready, ended, its history, its output, and how it fails.
It writes no file; the master keeps its output as drive_process.log."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine.scenario import load_scenario
from hil.configuration import StartupError
from hil.drive_side import LOG_NAME, DriveProcess, DriveProcessError, DriveSide
from plant.model import N_INPUTS
from plant.state import STATE


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("drive") / "s.toml"
    path.write_text("duration_s = 0.2\n")
    return path


def test_the_drive_process_sends_its_history_from_any_folder_and_writes_no_file(
    tmp_path, scenario_file, monkeypatch
):
    """From another working folder with a relative PYTHONPATH (a worktree's
    usual one), the drive process still runs this checkout's code, says it
    is ready and sends, once ended, the history a drive side that saw no SYNC
    holds; it writes nothing, and printed nothing, so no log either."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PYTHONPATH", ".")
    sc, base = load_scenario(scenario_file)
    out = tmp_path / "out"
    out.mkdir()
    proc = DriveProcess(sc, "virtual", scenario_file)
    proc.wait_ready()
    history = proc.finish(out)
    assert proc.proc.returncode == 0 and proc.log_error is None
    assert list(out.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    here = DriveSide("virtual:drive-process-twin", sc, str(base))
    try:
        here.start()
        states = [d.state for d in here.drives]
    finally:
        here.stop()
    assert history.x.shape == (sc.n_cycles + 1, STATE.size) == here.history_x.shape
    assert history.u.shape == (sc.n_cycles + 1, N_INPUTS)
    assert np.array_equal(history.x, here.history_x) and np.array_equal(history.u, here.history_u)
    assert history.holds == [] and history.final_states == states


def test_a_chatty_drive_process_never_blocks_and_its_output_is_kept_whole(
    tmp_path, scenario_file, monkeypatch
):
    """Python's import-time profile (PYTHONPROFILEIMPORTTIME) makes the drive
    process print more than a pipe holds before it is ready: it still gets
    ready, and its output is drive_process.log, byte for byte what it printed,
    ending with the profile's last line."""
    monkeypatch.setenv("PYTHONPROFILEIMPORTTIME", "1")
    sc, _ = load_scenario(scenario_file)
    proc = DriveProcess(sc, "virtual", scenario_file)
    proc.wait_ready()
    proc.finish(tmp_path)
    log = (tmp_path / LOG_NAME).read_bytes()
    lines = log.decode().splitlines()
    assert len(log) > 65536 and log.endswith(b"\n")
    assert all(x.startswith("import time:") for x in lines), [x for x in lines if "import" not in x]
    assert "hil.drive_side" in log.decode() or "hil.drive" in log.decode()
    assert os.listdir(tmp_path) == [LOG_NAME]  # no temporary beside it


def test_a_drive_process_killed_mid_run_is_one_line_with_its_status(tmp_path, scenario_file):
    sc, _ = load_scenario(scenario_file)
    proc = DriveProcess(sc, "virtual", scenario_file)
    proc.wait_ready()
    os.kill(proc.proc.pid, signal.SIGKILL)
    with pytest.raises(DriveProcessError) as err:
        proc.finish(tmp_path)
    assert "\n" not in str(err.value)
    assert str(err.value).startswith("the drive process failed (exit status -9)")
    assert list(tmp_path.iterdir()) == []


def test_a_drive_process_ends_when_its_master_is_gone_and_not_on_a_timer(tmp_path, scenario_file):
    """Before its first SYNC the drive process waits while its master is
    there (the master bounds its own start-up; a fixed 30 s here undercut a
    slow start-up in the VM), and ends at once, in one line, when the
    master's end of the report pipe closes (the master ended or died)."""
    sc, _ = load_scenario(scenario_file)
    proc = DriveProcess(sc, "virtual", scenario_file)
    proc.wait_ready()
    assert proc.proc.poll() is None  # ready, no SYNC, and still waiting
    os.close(proc._report)  # the master's end, as its death closes it
    proc._report = -1
    assert proc.proc.wait() == 1  # (the old wait ended with "no SYNC within 30 s")
    proc._reader.join()
    assert proc.last_line().endswith("error: the master closed its report pipe after 0 SYNC(s)")


def test_a_drive_process_that_cannot_start_says_why_in_one_line(tmp_path, scenario_file):
    """A bus it cannot open: the start-up error is one line with the drive
    process's own last words (here the bus's error), not just a status."""
    sc, _ = load_scenario(scenario_file)
    proc = DriveProcess(sc, "socketcan:hvsc-none0", scenario_file)
    with pytest.raises(StartupError) as err:
        proc.wait_ready()
    text = str(err.value)
    assert "\n" not in text and text.startswith("the drive process exited with status 1: ")
    assert "no CAN interface 'hvsc-none0'" in text


class _LostHistory:
    """A drive side that runs (a thread on the virtual bus) and at its end
    loses its history, as a drive process whose pipe broke or that died."""

    def __init__(self, side: DriveSide) -> None:
        self.side, self.log_error = side, None

    def finish(self, log_dir: Path | None = None) -> None:
        self.side.stop()
        raise DriveProcessError("the drive process ended without sending its history (0 bytes)")


def test_a_lost_drive_history_keeps_the_masters_figures_and_frames(hil_scenario, monkeypatch):
    """run_realtime over a 'drive process' (a thread standing in for it) whose
    history never came: the error carries the master's own figures (every
    cycle it ran) and every frame it sent and received."""
    import dataclasses

    from engine.hil_params import HilParams
    from hil import realtime

    sc = dataclasses.replace(hil_scenario, duration_s=0.2)
    open_bus = realtime.open_bus

    def spawn(scenario, bus_spec, scenario_file, fd=False, live=False):  # type: ignore[no-untyped-def]
        side = DriveSide("virtual:lost-history", scenario, None, fd)
        side.start()
        return _LostHistory(side), None

    monkeypatch.setattr(realtime, "_spawn_drive_process", spawn)
    monkeypatch.setattr(
        realtime, "open_bus", lambda spec, fd=False: open_bus("virtual:lost-history", fd)
    )
    with pytest.raises(DriveProcessError) as err:
        realtime.run_realtime(sc, HilParams(), "socketcan:stand-in", scenario_file=Path("unused"))
    summary, records = err.value.hil_summary, err.value.hil_records  # type: ignore[attr-defined]
    assert summary["cycles"] == sc.n_cycles and summary["frames"] == len(records)
    syncs = [r for r in records if r.cob_id == 0x080]
    assert len(syncs) == sc.n_cycles + 1  # every cycle's, and the last one's
    assert err.value.write_errors == []  # type: ignore[attr-defined]


def test_hvsc_hil_writes_the_masters_verdict_when_the_drive_history_is_lost(
    tmp_path, monkeypatch, capsys
):
    """`hvsc hil --mode realtime` whose run ends in a DriveProcessError carrying
    the master's figures and frames (as run_realtime raises it, above): exit 1
    in one line naming the drive process; hil.json is those figures and
    frames.log those frames; nothing else claims a report of the plant."""
    import json

    from hil import realtime
    from hvsc.cli import main

    real = realtime.run_realtime

    def lost(*args, **kw):  # type: ignore[no-untyped-def]
        r = real(*args, **{**kw, "log": None})  # raised before the rows are logged
        exc = DriveProcessError("the drive process ended without sending its history (0 bytes)")
        exc.hil_summary, exc.hil_records, exc.write_errors = r.summary(), r.records, []  # type: ignore[attr-defined]
        raise exc

    monkeypatch.setattr(realtime, "run_realtime", lost)
    scen = tmp_path / "s.toml"
    scen.write_text("duration_s = 0.2\n")
    out = tmp_path / "o"
    status = main(["hil", str(scen), "--mode", "realtime", "--out", str(out), "--no-progress"])
    err = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert status == 1 and len(err) == 1, err
    assert err[0].startswith("hvsc hil: error: the drive process ended without sending its history")
    summary = json.loads((out / "hil.json").read_text())
    lines = (out / "frames.log").read_text().splitlines()
    assert summary["cycles"] == 100 and summary["candump_frames"] == len(lines) == summary["frames"]


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    holds=st.lists(st.tuples(st.integers(1, 4), st.floats(-1e9, 1e9),
                             st.text(st.characters(blacklist_characters="\0"), max_size=30),
                             st.floats(-1e9, 1e9)),
                   max_size=6),
    cut=st.floats(0.0, 1.0, exclude_max=True),
)  # fmt: skip
# (no NUL: numpy's str arrays drop trailing ones; the drives' reasons are words)
def test_the_history_round_trips_and_any_cut_of_it_is_one_line(seed, holds, cut):
    """What the drive process sends reads back as it was (hold reasons in any
    script included); the bytes cut anywhere short are a DriveProcessError of
    one line saying how many bytes came, never another exception."""
    from types import SimpleNamespace

    from hil.drive_side import decode_history, encode_history

    rng = np.random.default_rng(seed)
    side = SimpleNamespace(
        history_x=rng.normal(size=(7, STATE.size)), history_u=rng.normal(size=(7, N_INPUTS)),
        t_first_sync=0.25, fail_safe_events=lambda: holds,
        drives=[SimpleNamespace(state=int(s)) for s in rng.integers(0, 6, size=4)],
        live_applied=[{"kind": "torque_step", "t": float(t), "tau_nm": [float(t), 0.0, -1.0],
                       "t_applied": float(t) + 0.002} for t in rng.uniform(0, 9, size=seed % 3)],
    )  # fmt: skip
    data = encode_history(side)  # type: ignore[arg-type]
    h = decode_history(data)
    assert np.array_equal(h.x, side.history_x) and np.array_equal(h.u, side.history_u)
    assert h.holds == [(n, t - 0.25, w, s - 0.25) for n, t, w, s in holds]
    assert h.final_states == [d.state for d in side.drives]
    assert h.live_applied == side.live_applied
    n = int(cut * len(data))
    with pytest.raises(DriveProcessError) as err:
        decode_history(data[:n])
    assert str(err.value).startswith(f"{n} bytes: ") and "\n" not in str(err.value)
