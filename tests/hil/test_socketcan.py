"""Over real SocketCAN (vcan0). Run natively where vcan exists, otherwise
through `hvsc vcan` (the Makefile's test target does this)."""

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
from hil.device_files import DATA_DIR, DBC_NAME
from hil.params import HilParams
from hil.run import run_lockstep

pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(), reason="no vcan0 here"),
]


@pytest.fixture
def short(hil_scenario):
    return dataclasses.replace(hil_scenario, duration_s=0.3)


def test_lockstep_over_socketcan_equals_the_virtual_bus(short):
    real = run_lockstep(short, HilParams(), "socketcan:vcan0", show_progress=False)
    virt = run_lockstep(short, HilParams(), "virtual:cmp", show_progress=False)
    assert np.array_equal(real.run.rows.x, virt.run.rows.x)
    assert np.array_equal(real.run.rows.meas, virt.run.rows.meas)


@pytest.mark.skipif(shutil.which("candump") is None, reason="can-utils not installed")
def test_candump_sees_and_cantools_decodes_the_frames(short, tmp_path):
    dump = tmp_path / "dump.log"
    with dump.open("w") as fh:
        proc = subprocess.Popen(["candump", "-L", "vcan0"], stdout=fh)
        time.sleep(0.3)
        try:
            res = run_lockstep(short, HilParams(), "socketcan:vcan0", show_progress=False)
            time.sleep(0.3)
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)
    db = cantools.database.load_file(str(DATA_DIR / DBC_NAME))
    pa = {n: [] for n in range(1, 5)}
    seen = set()
    for msg in can.LogReader(str(dump)):
        seen.add(msg.arbitration_id)
        if p.TPDO2_BASE < msg.arbitration_id <= p.TPDO2_BASE + 4:
            pa[msg.arbitration_id - p.TPDO2_BASE].append(
                db.decode_message(msg.arbitration_id, msg.data)["PressureA"]
            )
    assert {p.SYNC_ID, p.RPDO1_BASE + 1, p.TPDO1_BASE + 4, p.HEARTBEAT_BASE + 2} <= seen
    meas = res.run.rows.meas
    for n in range(1, 5):
        got = np.array(pa[n])[: len(meas)]
        np.testing.assert_allclose(got, meas[: len(got), 4 + n - 1], atol=1e-6)


def test_realtime_in_two_processes_over_socketcan(short, tmp_path):
    from hil.realtime import run_realtime

    scen = tmp_path / "s.toml"
    scen.write_text("duration_s = 0.5\n[disturbance]\ntorque_step_nm = [0, 0, 0]\n")
    sc = dataclasses.replace(short, period_s=0.02, duration_s=0.5)  # 50 Hz under emulation
    r = run_realtime(sc, HilParams(), "socketcan:vcan0", out_dir=tmp_path, scenario_file=scen)
    s = r.summary()
    assert s["cycles"] == 25 and np.isfinite(s["jitter_max_us"])
