"""CAN FD over real SocketCAN (vcan0 with mtu 72, as the VM sets it up:
hvsc/vm/image.py). Run natively where such a vcan0 exists, otherwise
through `hvsc vcan`."""

from __future__ import annotations

import dataclasses
import shutil
import signal
import subprocess
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from hil import protocol as p
from hil.device_files import DATA_DIR, DBC_FD_NAME
from hil.run import run_lockstep

from .test_socketcan import open_in_the_vm


def _fd_mtu() -> bool:
    try:
        return int(Path("/sys/class/net/vcan0/mtu").read_text()) >= 72
    except (OSError, ValueError):
        return False


pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(not _fd_mtu(), reason="no vcan0 in CAN FD mode (mtu 72) here"),
]


@pytest.fixture(scope="module")
def short(hil_scenario):
    sc = dataclasses.replace(hil_scenario, duration_s=0.3, period_s=1e-3)
    return sc, dataclasses.replace(sc.hil, bus="fd", rate_hz=1000.0)


@pytest.fixture(scope="module")
def fd_socketcan_run(short, tmp_path_factory):
    """The FD run over vcan0 with candump -L recording it: (result, dump).
    One run for the two tests below (VM time)."""
    sc, hil = short
    dump = tmp_path_factory.mktemp("candump_fd") / "dump.log"
    with dump.open("w") as fh:
        proc = subprocess.Popen(["candump", "-L", "vcan0"], stdout=fh)
        time.sleep(0.3)
        try:
            res = run_lockstep(sc, hil, "socketcan:vcan0", show_progress=False)
            time.sleep(0.3)
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)
    return res, dump


def fd_frame_lengths() -> dict[int, int]:
    """Payload bytes of each CAN FD frame of the FD bus, as the FD DBC
    (generated from the mapping table) declares them; its FD messages only."""
    db = cantools.database.load_file(str(DATA_DIR / DBC_FD_NAME))
    return {m.frame_id: m.length for m in db.messages if m.is_fd}


needs_candump = pytest.mark.skipif(
    shutil.which("candump") is None, reason="can-utils not installed"
)


@needs_candump
def test_fd_lockstep_over_socketcan_equals_the_virtual_bus(short, fd_socketcan_run):
    sc, hil = short
    real = fd_socketcan_run[0]
    virt = run_lockstep(sc, hil, "virtual:cmpfd", show_progress=False)
    assert np.array_equal(real.run.rows.x, virt.run.rows.x)
    assert np.array_equal(real.run.rows.meas, virt.run.rows.meas)
    assert sum(v for k, v in real.summary()["frames_by_class"].items() if k != "valid") == 0


@needs_candump
def test_candump_sees_fd_frames_and_the_fd_dbc_decodes_them(fd_socketcan_run):
    """candump -L writes FD frames as ID##F...; python-can reads them back
    as FD with the bit-rate switch, and the FD DBC decodes each drive's
    TPDO into the pressures the master measured."""
    res, dump = fd_socketcan_run
    assert "##" in dump.read_text()
    db = cantools.database.load_file(str(DATA_DIR / DBC_FD_NAME))
    pa: dict[int, list[float]] = {n: [] for n in range(1, 5)}
    for msg in can.LogReader(str(dump)):
        if p.TPDO_FD_BASE < msg.arbitration_id <= p.TPDO_FD_BASE + 4:
            assert msg.is_fd and msg.bitrate_switch
            n = msg.arbitration_id - p.TPDO_FD_BASE
            pa[n].append(db.decode_message(msg.arbitration_id, msg.data)["PressureA"])
        elif msg.arbitration_id == p.SETPOINTS_FD_ID:
            assert msg.is_fd and len(msg.data) == p.SETPOINTS_FD.size
    meas = res.run.rows.meas
    for n in range(1, 5):
        got = np.array(pa[n])[: len(meas)]
        assert len(got) > 0
        np.testing.assert_allclose(got, meas[: len(got), 4 + n - 1], atol=1e-6)


REALTIME_FD_50HZ = (
    'duration_s = 0.5\n[disturbance]\ntorque_step_nm = [0, 0, 0]\n[hil]\nbus = "fd"\n'
)


OPEN_REALTIME = open_in_the_vm(
    "about 5 min",
    "open (issue 26): in the VM (2026-12-25, after the stale-heartbeat fix) the start-up "
    "and the 25 cycles go through, but psi tracked at 80.7 % of its amplitude RMS (bound "
    "70.7 %), cycle latencies up to 170 ms; before, the start-up failed: 'no SDO response "
    "from node N to 3 tries within 7000 ms', then 'drive(s) [2]: configuration did not finish'",
)


@pytest.fixture(scope="module")
def fd_realtime_run(tmp_path_factory):
    """One real-time FD run over vcan0 (the drive side in its own process,
    50 Hz: what the emulated CPU holds) with candump -L recording it:
    (summary, metrics of its log, dump). Shared by the two tests below (VM time)."""
    from engine.mcap_log import RunLogWriter, read_run
    from engine.scenario import load_scenario
    from hil.realtime import run_realtime
    from hvsc.report import compute_metrics

    tmp = tmp_path_factory.mktemp("realtime_fd")
    scen = tmp / "s.toml"
    scen.write_text(REALTIME_FD_50HZ)
    sc, base = load_scenario(scen)
    sc = dataclasses.replace(sc, period_s=0.02)
    dump = tmp / "dump.log"
    with dump.open("w") as fh:
        proc = subprocess.Popen(["candump", "-L", "vcan0"], stdout=fh)
        time.sleep(0.3)
        try:
            with RunLogWriter(tmp / "run.mcap") as log:
                r = run_realtime(sc, dataclasses.replace(sc.hil, rate_hz=50), "socketcan:vcan0",
                                 log=log, base_dir=str(base), out_dir=tmp,
                                 scenario_file=scen)  # fmt: skip
            time.sleep(0.3)
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)
    return r.summary(), compute_metrics(read_run(tmp / "run.mcap")), dump


@needs_candump
@OPEN_REALTIME
def test_realtime_on_fd_over_socketcan_completes_and_tracks(fd_realtime_run):
    """The run's 25 cycles ran; the platform stayed in its workspace and
    tracked better than standing still would (an RMS error below the
    reference's own RMS, 70.7 % of a sine's amplitude)."""
    summary, metrics, _ = fd_realtime_run
    assert summary["cycles"] == 25
    assert summary["frames_by_class"]["malformed"] == 0, summary
    for axis in ("psi", "theta", "phi"):
        a = metrics[axis]
        assert np.isfinite(a["rms_error_deg"]) and a["max_error_deg"] < 5.5, (axis, a, summary)
        pct = a["rms_error_pct_of_amplitude"]
        assert pct is None or pct < 70.7, (axis, a, summary)


@needs_candump
@OPEN_REALTIME
def test_candump_records_the_fd_mapping_in_real_time(fd_realtime_run):
    """What candump -L recorded on vcan0: the setpoint frame (one per cycle)
    and each drive's TPDO are CAN FD frames with the bit-rate switch, of the
    lengths the FD DBC declares; the classic TPDO1/2 and RPDO1 never appear;
    every other frame is classic."""
    summary, _, dump = fd_realtime_run
    lengths = fd_frame_lengths()
    frames = list(can.LogReader(str(dump)))
    for msg in frames:
        fd = msg.arbitration_id in lengths
        assert bool(msg.is_fd) == fd and bool(msg.bitrate_switch) == fd, msg
        if fd:
            assert len(msg.data) == lengths[msg.arbitration_id], msg
    ids = [m.arbitration_id for m in frames]
    assert ids.count(p.SETPOINTS_FD_ID) >= summary["cycles"]
    for n in range(1, 5):
        assert ids.count(p.TPDO_FD_BASE + n) >= summary["cycles"] - 2, (n, summary)
        assert p.TPDO2_BASE + n not in ids and p.RPDO1_BASE + n not in ids
