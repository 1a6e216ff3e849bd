"""Over real SocketCAN (vcan0). Run natively where vcan exists, otherwise
through `hvsc vcan` (the Makefile's test target does this)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from engine.hil_params import HilParams
from hil import protocol as p
from hil.device_files import DATA_DIR, DBC_NAME
from hil.run import run_lockstep
from plant.state import STATE

RCVBUF = str(32 << 20)
"""candump's receive buffer (-r, bytes): a replayed burst must not overflow it."""

needs_can_utils = pytest.mark.skipif(
    shutil.which("cangen") is None or shutil.which("candump") is None,
    reason="can-utils not installed",
)

pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(), reason="no vcan0 here"),
]


@pytest.fixture(scope="module")
def short(hil_scenario):
    return dataclasses.replace(hil_scenario, duration_s=0.3)


@pytest.fixture(scope="module")
def virtual_short(short):
    """The short run on python-can's virtual bus: the reference of the
    SocketCAN runs below (one run for all of them: VM time)."""
    return run_lockstep(short, HilParams(), "virtual:cmp", show_progress=False)


@pytest.fixture(scope="module")
def socketcan_short(short, tmp_path_factory):
    """The short run over vcan0 with candump -L recording it: (result, dump).
    Shared by the tests that compare it and decode it (one run: VM time)."""
    dump = tmp_path_factory.mktemp("candump") / "dump.log"
    with dump.open("w") as fh:
        proc = subprocess.Popen(["candump", "-L", "vcan0"], stdout=fh)
        time.sleep(0.3)
        try:
            res = run_lockstep(short, HilParams(), "socketcan:vcan0", show_progress=False)
            time.sleep(0.3)
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)
    return res, dump


def test_numpy_sorts_right_on_this_cpu():
    """The VM's emulated CPU: QEMU 7.2's AVX gave numpy's argsort of nine
    reversed integers out of order (and a segfault in np.unique), which is
    why the VM's CPU offers no AVX (hil.vm). Checked against sorted()."""
    rng = np.random.default_rng(0)
    for n in range(1, 300):
        for a in (np.arange(n)[::-1].copy(), rng.integers(0, 5, n), rng.integers(0, 10**9, n)):
            a = a.astype(np.int64)
            assert a[np.argsort(a)].tolist() == sorted(a.tolist()), n
            assert np.unique(a).tolist() == sorted(set(a.tolist())), n


@needs_can_utils
def test_lockstep_over_socketcan_equals_the_virtual_bus(socketcan_short, virtual_short):
    real, virt = socketcan_short[0], virtual_short
    assert np.array_equal(real.run.rows.x, virt.run.rows.x)
    assert np.array_equal(real.run.rows.meas, virt.run.rows.meas)


@needs_can_utils
def test_candump_sees_and_cantools_decodes_the_frames(socketcan_short):
    res, dump = socketcan_short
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


REALTIME_50HZ = "duration_s = 0.5\n[disturbance]\ntorque_step_nm = [0, 0, 0]\n"


def _stamps(path: Path) -> dict[tuple[str, int], float]:
    """A candump -L log's stamps by (frame, occurrence): the n-th copy of a frame."""
    seen: dict[str, int] = {}
    out = {}
    for line in path.read_text().splitlines():
        stamp, _, frame = line.split()
        seen[frame] = seen.get(frame, -1) + 1
        out[(frame, seen[frame])] = float(stamp.strip("()"))
    return out


def _realtime_hil(tmp_path: Path, duration_s: float, out: str) -> list[str]:
    scen = tmp_path / "s.toml"
    scen.write_text(REALTIME_50HZ)
    args = ["hil", str(scen), "--mode", "realtime", "--bus", "socketcan:vcan0"]
    args += ["--rate", "50", "--duration", str(duration_s)]  # 50 Hz under emulation
    return [*args, "--out", str(tmp_path / out), "--no-progress"]


def open_in_the_vm(cost: str, why: str):  # type: ignore[no-untyped-def]
    """A known-open VM test: skipped unless HVSC_VM_OPEN=1 (it costs ``cost``
    of the VM phase), and then expected to fail (not strict) for ``why``."""

    def mark(test):  # type: ignore[no-untyped-def]
        skip = pytest.mark.skipif(
            os.environ.get("HVSC_VM_OPEN") != "1",
            reason=f"known open, not run by default ({cost} of the VM phase; HVSC_VM_OPEN=1)",
        )
        return skip(pytest.mark.xfail(strict=False, reason=why)(test))

    return mark


@needs_can_utils
@open_in_the_vm(
    "3 min",
    "open (issue 26/20): in the VM beside cangen -g 10 the start-up still failed, "
    "'no SDO response from node 2 to 3 tries within 7000 ms', with the drive process's "
    "kernel acceptance filter (so not the drives' handling of the flood); the master side "
    "is the suspect; the candump-clock checks below have not run in the VM yet",
)
def test_realtime_beside_cangen_logs_on_candumps_clock(tmp_path):
    """`hvsc hil --mode realtime` over vcan0 (drive side in its own process)
    beside another node (cangen, 100 frames/s) and candump: start-up and run
    go through; every frame the master received has in frames.log the
    kernel's stamp candump printed (to the microsecond); the master's own
    frames are stamped when it sent them (candump's stamp is the loopback's,
    just after); the MCAP's /can/frames on the same epoch. Before, both ran
    a constant start-up time (31.3 s in CI) behind candump. The other node's
    frames are in frames.log, as many as the master classified unknown."""
    from engine.mcap_log import RunLogWriter, read_run
    from engine.scenario import load_scenario
    from hil.framelog import write_candump
    from hil.realtime import run_realtime

    (tmp_path / "run").mkdir()
    scen = tmp_path / "s.toml"
    scen.write_text(REALTIME_50HZ)
    sc, base = load_scenario(scen)
    sc = dataclasses.replace(sc, period_s=0.02)  # 50 Hz under emulation
    dump = tmp_path / "candump.log"
    rec = Background("candump", "-L", "-r", RCVBUF, "vcan0", out=dump)
    # 100 frames/s: beside cangen -g 2 (500/s) the drive process, on the VM's
    # one emulated CPU with the master, read frames slower than they came:
    # its queue, and every SDO answer's delay with it, grew without bound
    # (start-up failed in CI: no SDO answer for 3 s).
    gen = Background("cangen", "vcan0", "-I", "123", "-g", "10")
    try:
        # as hvsc hil does it, without the report's plots (minutes under emulation)
        with RunLogWriter(tmp_path / "run" / "run.mcap") as log:
            hil = dataclasses.replace(sc.hil, rate_hz=50)
            r = run_realtime(sc, hil, "socketcan:vcan0", log=log, base_dir=str(base),
                             out_dir=tmp_path, scenario_file=scen)  # fmt: skip
        write_candump(r.records, tmp_path / "run" / "frames.log", "vcan0", log.epoch_ns / 1e9)
        time.sleep(0.3)
    finally:
        gen.stop()
        rec.stop()
    summary = r.summary()
    assert summary["cycles"] == 25 and np.isfinite(summary["jitter_max_us"])
    lines = (tmp_path / "run" / "frames.log").read_text().splitlines()
    unknown = summary["frames_by_class"]["unknown"]
    assert unknown > 0 and sum(1 for x in lines if " 123#" in x) == unknown
    ours, theirs = _stamps(tmp_path / "run" / "frames.log"), _stamps(dump)
    tpdos = {f"{b + n:03X}" for b in (0x180, 0x280) for n in (1, 2, 3, 4)}

    # cangen's frames with 4 bytes or more: unique, whenever the master heard them
    def heard(frame: str) -> bool:
        return frame.split("#")[0] in tpdos or (frame.startswith("123#") and len(frame) >= 12)

    received = [k for k in ours if heard(k[0])]
    sent = [k for k in ours if k[0].startswith(("080#", "201#", "202#", "203#", "204#"))]
    assert len(received) >= 100 and len(sent) >= 5 * 25 - 5
    d_rx = np.array([ours[k] - theirs[k] for k in received])
    d_tx = np.array([theirs[k] - ours[k] for k in sent])
    assert np.abs(d_rx).max() <= 2e-6
    assert d_tx.min() > -2e-6 and np.median(d_tx) < 0.05  # sent, then looped back
    run = read_run(tmp_path / "run" / "run.mcap")
    epoch_s = int(run.metadata["clock"]["start_epoch_ns"]) / 1e9
    fr = run.channels["/can/frames"]
    first_sync = float(fr["t"][np.flatnonzero(fr["id"] == 0x080)[0]])
    assert abs(epoch_s + first_sync - ours[("080#", 0)]) <= 2e-6


@needs_can_utils
@open_in_the_vm(
    "about 4 min",
    "not yet seen passing in the VM (issue 20): on the VM's one emulated CPU the "
    "drive process reads the bus behind the frames (a VM run, 2026-12-25, host load 8: "
    "its first SYNC taken 0.21 s after it was sent, setpoints 0.36 s (median) to 0.61 s "
    "after they came, its clock's ticks up to 136 ms apart); its watchdogs count from "
    "the setpoint it took, so on its clock from its first SYNC the holds come late by "
    "the backlog's growth: 1.41 s (drives 2, 3), 1.42 s (drive 1, heartbeat), bound "
    "1.35 s; each within its watchdog time of what it counted from (see the bus-off test)",
)
def test_a_silent_master_then_sigint_over_socketcan(tmp_path, monkeypatch):
    """`hvsc hil --mode realtime` over vcan0 at 50 Hz for 20 s; the master
    falls silent at 1 s (its SYNC, heartbeat and setpoints stop; it still
    listens), SIGINT (a real signal, to this process) comes at 1.6 s.
    The drive process's drives, ticking on their own clock, hold by
    themselves within their setpoint timeout (issue 20), the master hears
    their EMCYs; exit 130 with frames.log, hil.json (drive_fail_safe) and
    the MCAP of what ran (issue 26)."""
    import threading

    from engine.mcap_log import read_run
    from hil import realtime
    from hvsc.cli import main

    from .test_realtime import SILENT_MASTER, silent_master_checks

    rebase = realtime._Master.rebase

    def rebase_then_interrupt(self, t0):  # type: ignore[no-untyped-def]
        rebase(self, t0)
        threading.Timer(
            t0 + 1.6 - time.perf_counter(), os.kill, (os.getpid(), signal.SIGINT)
        ).start()

    monkeypatch.setattr(realtime._Master, "rebase", rebase_then_interrupt)
    scen = tmp_path / "silent.toml"
    scen.write_text(SILENT_MASTER)
    args = ["hil", str(scen), "--mode", "realtime", "--bus", "socketcan:vcan0", "--rate", "50"]
    assert main([*args, "--duration", "20", "--out", str(tmp_path / "o"), "--no-progress"]) == 130
    out = tmp_path / "o"
    summary = json.loads((out / "hil.json").read_text())
    lines = (out / "frames.log").read_text().splitlines()
    # (fewer cycles than 1.6 s holds where the emulated machine stalls: the
    # schedule re-bases; 29 in one VM run)
    assert 10 <= summary["cycles"] < 1000 and summary["stopped_at_s"] < 20.0
    assert summary["candump_frames"] == len(lines)
    # the master's SYNCs until it fell silent at 1 s of wall clock (a stall
    # of the machine re-bases the schedule: fewer, never more)
    assert 1 <= sum(1 for x in lines if " 080#" in x) <= 50  # 9 in one VM run
    fr = read_run(out / "run.mcap").channels["/can/frames"]
    assert len(fr["id"]) == summary["frames"]
    frames = [(int(i), float(t), bytes.fromhex(d), int(n), str(f))
              for i, t, d, n, f in zip(fr["id"], fr["t"], fr["data"], fr["node"], fr["fate"],
                                       strict=True)]  # fmt: skip
    holds = [(h["node"], h["t"], h["why"]) for h in summary["drive_fail_safe"]]
    silent_master_checks(holds, frames, summary["drive_final_states"], 50.0)


# ------------------------------------------------ a shared, hostile vcan0


class Background:
    """A can-utils command running beside a test, stopped with SIGINT."""

    def __init__(self, *cmd: str, out: Path | None = None) -> None:
        self.fh = out.open("w") if out else subprocess.DEVNULL
        self.proc = subprocess.Popen(list(cmd), stdout=self.fh, stderr=subprocess.DEVNULL)
        time.sleep(0.3)  # let it open its socket

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(timeout=10)
        if self.fh is not subprocess.DEVNULL:
            self.fh.close()


@needs_can_utils
def test_lockstep_beside_cangen_equals_the_clean_virtual_run(short, virtual_short):
    # 100 frames/s: as many as the run needs to see them (VM time)
    gen = Background("cangen", "vcan0", "-I", "123", "-g", "10")
    try:
        real = run_lockstep(short, HilParams(), "socketcan:vcan0", show_progress=False)
    finally:
        gen.stop()
    virt = virtual_short
    assert np.array_equal(real.run.rows.x, virt.run.rows.x)
    s = real.summary()
    assert s["frames_by_class"]["unknown"] > 0
    assert s["frames_by_class"]["valid"] == virt.summary()["frames_by_class"]["valid"]


PROTOCOL_BASES = (0x000, 0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700)


def protocol_frames(path: Path) -> list[tuple[int, bytes]]:
    return [
        (m.arbitration_id, bytes(m.data))
        for m in can.LogReader(str(path))
        if not m.is_extended_id
        and (m.arbitration_id in (0x000, 0x080) or m.arbitration_id & 0x780 in PROTOCOL_BASES)
        and m.arbitration_id & 0x7F <= 4
    ]


@needs_can_utils
def test_candump_of_vcan0_equals_frames_log_and_log2asc_reads_it(tmp_path, monkeypatch):
    from hvsc import hil_cmd
    from hvsc.cli import main
    from hvsc.report import compute_metrics

    # The report's plots (minutes under emulation; the host tests check the
    # report): the verdict's metrics only, which decide the exit status.
    monkeypatch.setattr(hil_cmd, "write_report", lambda logs, out: compute_metrics(logs[0]))

    dump = tmp_path / "candump.log"
    rec = Background("candump", "-L", "-r", RCVBUF, "vcan0", out=dump)
    # Another node's frames (100 per s): frames.log holds them, heard.
    gen = Background("cangen", "vcan0", "-I", "123", "-g", "10")
    try:
        status = main(["hil", "--bus", "socketcan:vcan0", "--duration", "0.3",
                       "--out", str(tmp_path / "run"), "--no-progress"])  # fmt: skip
        time.sleep(0.3)
    finally:
        gen.stop()
        rec.stop()
    assert status == 0
    ours = protocol_frames(tmp_path / "run" / "frames.log")
    theirs = protocol_frames(dump)
    assert len(ours) > 500 and ours == theirs
    line = (tmp_path / "run" / "frames.log").read_text().splitlines()[0]
    assert line.split()[1] == "vcan0" and line.count(" ") == 2  # no per-line flag
    asc = tmp_path / "frames.asc"
    subprocess.run(["log2asc", "-I", str(tmp_path / "run" / "frames.log"), "-O", str(asc),
                    "vcan0"], check=True, timeout=60)  # fmt: skip
    assert sum(1 for x in asc.read_text().splitlines() if " Rx " in x or " Tx " in x) >= len(ours)
    # canplayer reads it too: replayed onto vcan0, candump sees the same frames.
    # The lockstep stamps the other node's frames in bus time, when it heard
    # them: what came over the run's wall time (minutes under emulation)
    # replays within its 1.3 s of bus time, faster than candump reads on the
    # VM's one CPU; with the default receive buffer (~250 frames) the kernel
    # dropped frames of that burst (the CI failure): a large buffer keeps them.
    replay = tmp_path / "replay.log"
    rec = Background("candump", "-L", "-r", RCVBUF, "vcan0", out=replay)
    try:
        subprocess.run(["canplayer", "-I", str(tmp_path / "run" / "frames.log"),
                        "vcan0=vcan0"], check=True, timeout=120)  # fmt: skip
        time.sleep(0.5)
    finally:
        rec.stop()
    assert protocol_frames(replay) == ours
    n_lines = len((tmp_path / "run" / "frames.log").read_text().splitlines())
    assert sum(1 for _ in can.LogReader(str(replay))) == n_lines  # none dropped, heard ones too


@needs_can_utils
def test_nmt_stop_sent_with_cansend_mid_run_leaves_the_platform_in_the_workspace(
    hil_scenario, monkeypatch
):
    from hil.lockstep import LockstepSegment

    read = LockstepSegment.read

    def read_and_attack(self, x, k, t, meas_out, health_out):
        if k == 250:  # 0.5 s: another node stops drive 2 (cansend waits until it is sent)
            subprocess.run(["cansend", "vcan0", "000#0202"], check=True, timeout=30)
        read(self, x, k, t, meas_out, health_out)

    monkeypatch.setattr(LockstepSegment, "read", read_and_attack)
    # 1 s, not the fixture's 2 s (VM time): the drive is back within 0.1 s
    # of the stop (the virtual-bus twin, test_hostile_bus), and 0.4 s more
    # of tracking after it
    sc = dataclasses.replace(hil_scenario, duration_s=1.0)
    r = run_lockstep(sc, HilParams(), "socketcan:vcan0", show_progress=False)
    s = r.summary()
    assert s["master_counters"].get("foreign_nmt") == 1
    assert 0.5 <= s["lost_at_s"]["2"] <= 0.51 and s["unrecovered_drives"] == []
    assert s["recovered_at_s"]["2"] < 0.6
    assert np.degrees(np.abs(r.run.rows.x[:, STATE.slice("q")])).max() < 5.5


# ------------------------- one real-time run: live view, bus-off, babble

HOSTILE_LIVE = """duration_s = 1.6
[disturbance]
torque_step_nm = [0, 0, 0]
[[hil.faults]]
kind = "bus_off"
node = 0
start_s = 0.5
end_s = 0.8
"""
"""The shared real-time run (50 Hz): the master bus-off from 0.5 to 0.8 s."""
BABBLE_S = (1.0, 1.3)
"""Another process (cangen) floods vcan0 with 0x001 from 1.0 to 1.3 s of the run."""
LAYER = [0.08, 0.08, 0.08]
"""The boundary layer a live client sets while the run goes (rad/s)."""
WATCHDOG_SLACK_S = 0.25
"""A hold may come this late after its watchdog's deadline on the drive's clock:
the drive clock's ticks (10 ms) are late by up to 140 ms on the VM's one
emulated CPU (measured, host load 8 on 2 cores: tick gaps p50 16 ms, max 140 ms)."""


@pytest.fixture(scope="module")
def hostile_live_run(tmp_path_factory):
    """One `hvsc hil --mode realtime --bus socketcan:vcan0 --rate 50 --live
    127.0.0.1:0` (one start-up of the drive process: VM time) with a
    Foxglove WebSocket client that sets the boundary layer as the run
    starts; the master goes bus-off (HOSTILE_LIVE), then another node
    babbles (BABBLE_S). Returns a namespace of the run's output folder, log,
    hil.json, client, the scenario, the loop's rows and the babble's times."""
    from types import SimpleNamespace

    from engine.mcap_log import read_run
    from hil import realtime
    from hvsc import hil_cmd
    from hvsc.cli import main
    from hvsc.report import compute_metrics

    from ..hvsc.foxglove_client import FoxgloveClient
    from ..hvsc.test_live import GUARD_S, _wait

    tmp = tmp_path_factory.mktemp("hostile_live")
    seen: dict[str, object] = {}
    babble: dict[str, float] = {}
    timers: list[threading.Timer] = []
    with pytest.MonkeyPatch.context() as mp:
        # The report's plots (minutes under emulation): the verdict's metrics only.
        mp.setattr(hil_cmd, "write_report", lambda logs, out: compute_metrics(logs[0]))
        loop, rebase = realtime._control_loop, realtime._Master.rebase
        start_live = hil_cmd.start_live

        def loop_kept(master, controller, scenario, *args, **kwargs):  # type: ignore[no-untyped-def]
            seen["scenario"] = scenario
            seen["rows"] = rows = loop(master, controller, scenario, *args, **kwargs)
            return rows

        # The flood's process runs before the run and is stopped (SIGSTOP)
        # once its first frame is on vcan0, before the master's socket opens;
        # the window's timers continue it (SIGCONT) and stop it again: no
        # process starts in the window. Before, it was forked (or exec'd from a
        # waiting shell) at 1.0 s and interrupted at 1.3 s; in the VM its
        # start took the window (an idle VM: 77 frames in 0.3 s exec'd from
        # the shell, 158 started directly; three runs of the test: none).
        # cangen: 8 bytes at 0x001, one frame per worst-case frame time at
        # the bus's bit rate (a babbler at the top priority fills a real bus
        # so); -i: it goes on when the kernel's queue is full (ENOBUFS).
        gap_ms = p.frame_bits(8) / HilParams().bitrate * 1e3
        flood = ["cangen", "vcan0", "-I", "001", "-L", "8", "-D", "0" * 16,
                 "-g", f"{gap_ms:.3f}", "-i"]  # fmt: skip
        only = [{"can_id": 0x001, "can_mask": 0x7FF, "extended": False}]
        probe = can.Bus(interface="socketcan", channel="vcan0", can_filters=only)
        gen = subprocess.Popen(flood, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            first = probe.recv(GUARD_S)
        finally:
            gen.send_signal(signal.SIGSTOP)
            probe.shutdown()
        if first is None:
            gen.kill()
            gen.wait(timeout=10)
            pytest.fail(f"cangen sent nothing within {GUARD_S:g} s")

        def rebase_then_babble(self, t0):  # type: ignore[no-untyped-def]
            rebase(self, t0)

            def start() -> None:
                # Taken before: cangen's first frames came 30 ms before this
                # thread went on after the signal (VM, 2026-12-25).
                babble["start_s"] = time.perf_counter() - t0
                gen.send_signal(signal.SIGCONT)

            def stop() -> None:
                gen.send_signal(signal.SIGSTOP)
                babble["end_s"] = time.perf_counter() - t0

            for at, what in zip(BABBLE_S, (start, stop), strict=True):
                timers.append(threading.Timer(t0 + at - time.perf_counter(), what))
                timers[-1].start()

        def start_live_with_client(*args, **kwargs):  # type: ignore[no-untyped-def]
            view = start_live(*args, **kwargs)
            client = FoxgloveClient(f"ws://127.0.0.1:{view.port}").start()
            seen["client"] = client
            assert view.wait_for_subscriptions(len(view.channels), GUARD_S)

            # Asked before the cycles start (under emulation the client reads
            # far behind the run): taken after the first cycle, at its end.
            client.set_parameter("vsc.boundary_layer_rad_s", LAYER)
            assert _wait(lambda: not view.requests.empty(), GUARD_S)
            return view

        mp.setattr(realtime, "_control_loop", loop_kept)
        mp.setattr(realtime._Master, "rebase", rebase_then_babble)
        mp.setattr(hil_cmd, "start_live", start_live_with_client)
        scen = tmp / "s.toml"
        scen.write_text(HOSTILE_LIVE)
        out = tmp / "run"
        w0 = time.monotonic()
        try:
            status = main(["hil", str(scen), "--mode", "realtime", "--bus", "socketcan:vcan0",
                           "--rate", "50", "--live", "127.0.0.1:0", "--out", str(out),
                           "--no-progress"])  # fmt: skip
        finally:
            for t in timers:
                t.cancel()  # (a run that failed before the window)
                t.join()
            gen.kill()  # (stopped or not)
            gen.wait(timeout=10)
            if "client" in seen:
                seen["client"].close()  # type: ignore[attr-defined]
    print(f"hostile live run: {time.monotonic() - w0:.0f} s of wall clock")
    assert "rows" in seen, f"hvsc hil exited {status} before its cycles (start-up failed)"
    summary = json.loads((out / "hil.json").read_text())
    print(
        f"babble {babble}, unknown at the master {summary['unknown_at_controller']}, "
        f"master counters {summary['master_counters']}"
    )
    return SimpleNamespace(
        status=status, out=out, log=read_run(out / "run.mcap"), client=seen["client"],
        summary=summary, scenario=seen["scenario"],
        rows=seen["rows"], babble=babble,
    )  # fmt: skip


def _drives_hold_in_time_on_their_own_clocks(summary) -> None:  # type: ignore[no-untyped-def]
    """Every fail-safe hold a drive took (hil.json's drive_fail_safe, on its
    own clock) came once its watchdog's time had passed since what it
    counted from (the last setpoint taken: 0x2000 as the master configured
    it, at least SETPOINT_CYCLES cycles at 50 Hz; the master's last
    heartbeat: 0x1016.1), and at most WATCHDOG_SLACK_S after that. From
    t = 0 on: before it, in start-up, the master is writing those times (a
    drive ACTIVE on the default time may hold when the new one is written)."""
    from hil.realtime import SETPOINT_CYCLES

    limits = {"setpoint timeout": max(p.SETPOINT_TIMEOUT_MS, 1000 * SETPOINT_CYCLES / 50) / 1000,
              "master heartbeat lost": p.MASTER_HEARTBEAT_TIMEOUT_MS / 1000}  # fmt: skip
    holds = [h for h in summary["drive_fail_safe"] if h["t"] >= 0.0 and h["why"] in limits]
    assert holds
    for h in holds:  # (a second setpoint producer is a hold of its own: no watchdog)
        late = h["t"] - h["since"] - limits[h["why"]]
        assert -1e-6 <= late <= WATCHDOG_SLACK_S, h


def _in_the_workspace_off_the_end_stops(log, scenario) -> None:  # type: ignore[no-untyped-def]
    q = np.degrees(log.field("/platform/state", "q"))
    ws = scenario.plant.workspace
    for i, axis in enumerate(("psi", "theta", "phi")):
        lo, hi = ws.bounds_deg(axis)
        assert lo - 0.5 <= q[:, i].min() and q[:, i].max() <= hi + 0.5, axis
    half = scenario.plant.cylinder.stroke_m / 2
    for n in (1, 2, 3, 4):
        assert np.abs(log.channels[f"/cylinder/{n}"]["position"]).max() < half, n


def _master_frames(log):  # type: ignore[no-untyped-def]
    fr = log.channels["/can/frames"]
    return list(zip(fr["id"].tolist(), fr["t"].tolist(), fr["node"].tolist(),
                    [str(f) for f in fr["fate"]], strict=True))  # fmt: skip


@needs_can_utils
def test_a_master_bus_off_over_socketcan_holds_every_drive_on_its_own_clock(hostile_live_run):
    """The master's bus-off from 0.5 to 0.8 s ([[hil.faults]] kind "bus_off",
    node 0, hil.realtime): what vcan can show of it is a master controller
    that neither sends nor hears (a real bus-off cannot happen on vcan, and
    `ip link set vcan0 down` would take every node off the bus, the drives
    too). Nothing of the master's reached vcan0 in the window, and what the
    drives sent then was not heard; the drives, in their own process and on
    their own clock, hold within their watchdog time, the master's frames go
    out again after it; the platform stays within its workspace + 0.5 deg,
    off the end stops. Not modelled: the error frames and counters that
    lead to a bus-off, the recovery's 128 x 11 recessive bits."""
    r = hostile_live_run
    frames = _master_frames(r.log)
    off = [(i, t, n, f) for i, t, n, f in frames if 0.5 + 1e-3 <= t < 0.8 - 1e-3]
    assert not any(n == 0 and f == "ok" for _, _, n, f in off)  # nothing sent
    # (what it tried to send: none at all where the emulated machine stalled
    # the master over the whole window, as one VM run did)
    assert all(f == "bus_off" for _, _, n, f in off if n == 0)
    assert any(n in (1, 2, 3, 4) and f == "bus_off" for _, _, n, f in off)  # nothing heard
    assert any(n == 0 and f == "ok" and i == p.SYNC_ID and t >= 0.8 for i, t, n, f in frames)
    _drives_hold_in_time_on_their_own_clocks(r.summary)
    _in_the_workspace_off_the_end_stops(r.log, r.scenario)


@needs_can_utils
def test_a_babbling_node_on_vcan0_leaves_no_drive_following_a_stale_setpoint(hostile_live_run):
    """Another process (cangen, a frame every worst-case frame time at 1
    Mbit/s) floods vcan0 at the top priority, 0x001, from 1.0 to 1.3 s. vcan has no arbitration: the
    flood takes no wire time, so the master's frames are not blocked on the
    bus as they are on a real one (that case is the lockstep bus model's,
    tests/hil/test_faults.py); here it floods the master's socket, which has
    no filter, and the one emulated CPU (the drives' kernel acceptance
    filter keeps it from them): the master heard it (unknown frames).
    Whatever the master managed to send meanwhile, every hold of every drive came within its
    watchdog time on its own clock, and the platform stayed in its
    workspace + 0.5 deg, off the end stops."""
    r = hostile_live_run
    assert r.babble["end_s"] > r.babble["start_s"] >= BABBLE_S[0] - 1e-3
    assert r.summary["unknown_at_controller"] > 100  # the flood reached the master
    flood = [t for i, t, n, f in _master_frames(r.log) if i == 0x001]
    assert flood and min(flood) >= r.babble["start_s"] - 1e-3
    _drives_hold_in_time_on_their_own_clocks(r.summary)
    _in_the_workspace_off_the_end_stops(r.log, r.scenario)


@needs_can_utils
def test_live_view_of_a_real_time_run_over_socketcan(hostile_live_run):
    """`hvsc hil --mode realtime --bus socketcan:vcan0 --live` (issue 25)
    with a Foxglove WebSocket client (the tests' own, written from the
    protocol): it receives the 3D scene (SceneUpdate, FrameTransform), the
    state and the CAN frames, each message the one the MCAP logged; the
    boundary layer it set as the run started is the one event in the MCAP,
    answered with the new value, and applied from its cycle on: the
    controller replayed over the logged measurements and health, with the
    change at the event's time, gives the run's diagnostics (its commands
    among them) bit for bit, and without it does not."""
    from controller.base import MODE_HOLD, D
    from engine.closed_loop import EVENTS_TOPIC, make_controller, reference_samples
    from engine.scene import ENTITIES, PLATFORM_TF
    from hil.realtime import ControlStep

    from ..hvsc.test_live import _same_frames_as_the_log

    r = hostile_live_run
    assert r.status in (0, 1)  # a verdict (the emulated machine's stalls may cost drives)
    client, path = r.client, r.out / "run.mcap"
    topics = {m.topic for m in client.messages}
    assert {ENTITIES, PLATFORM_TF, "/platform/state", "/can/frames"} <= topics
    schemas = {c["topic"]: c["schemaName"] for c in client.channels.values()}
    assert schemas[ENTITIES] == "foxglove.SceneUpdate"
    assert schemas[PLATFORM_TF] == "foxglove.FrameTransform"
    for topic in (ENTITIES, PLATFORM_TF, "/platform/state", "/can/frames"):
        _same_frames_as_the_log(client, path, topic)
    frames = [json.loads(m.data) for m in client.messages if m.topic == "/can/frames"]
    assert any(f["id"] == p.SYNC_ID for f in frames)
    ev = r.log.channels[EVENTS_TOPIC]
    assert list(ev["kind"]) == ["parameter"]
    assert json.loads(ev["detail"][0]) == {"name": "boundary_layer_rad_s", "value": LAYER}
    t_change = float(ev["t"][0])
    values = [t for t in client.texts if t["op"] == "parameterValues"]
    assert any(q["name"] == "vsc.boundary_layer_rad_s" and q["value"] == LAYER
               for v in values for q in v["parameters"])  # fmt: skip
    # Applied from the event's cycle on: the replay.
    sc, rows = r.scenario, r.rows
    changed = dataclasses.replace(
        sc, vsc=dataclasses.replace(sc.vsc, boundary_layer_rad_s=tuple(LAYER))
    )
    t_grid = reference_samples(sc)[0]
    k_change = int(np.flatnonzero(np.abs(t_grid - t_change) < 1e-9)[0])
    n = rows.n
    assert 0 < k_change < n

    def replay(switch_at: int) -> np.ndarray:
        """ControlStep's diagnostics rows over the logged measurements and
        health, with the change at ``switch_at``."""
        t, ref = reference_samples(sc)
        step = ControlStep(make_controller(sc), sc, t, ref)
        diags = np.zeros_like(rows.diag[:n])
        u, gov = np.zeros(4), np.zeros(2)
        for k in range(n):
            if k == switch_at:
                step.controller = make_controller(changed)
            step(k, rows.meas[k].copy(), rows.health[k].copy(), u, diags[k], gov)
        return diags

    logged = rows.diag[:n]
    assert np.array_equal(replay(k_change), logged)
    # The change mattered wherever the controller tracked after it (in safe
    # hold, as one VM run ended, its commands do not depend on the layer).
    if np.any(logged[k_change:, D.mode] != MODE_HOLD):
        assert not np.array_equal(replay(n), logged)


# ---------------- one real-time run with the injector's attacks on vcan0

INJECTED_RPDO = p.pack_rpdo1(p.CW_ENABLE | p.CW_ACTIVE, 1.0).hex().upper()
"""The forged setpoint: drive 2's RPDO1 at +100 %, enabled and active."""
INJECTED = f"""duration_s = 1.4
[disturbance]
torque_step_nm = [0, 0, 0]
[[hil.faults]]
kind = "foreign"
cob_id = 0x202
payload = "{INJECTED_RPDO}"
period_s = 0.02
start_s = 0.3
end_s = 0.5
[[hil.faults]]
kind = "nmt"
command = {p.NMT_STOP}
target = 3
start_s = 0.8
"""
"""The shared injected run (50 Hz): another node (hil.injector, its own
socket) sends drive 2's setpoint at +100 % every cycle from 0.3 to 0.5 s
(ten frame times) and stops drive 3 by NMT at 0.8 s."""


DRIVE_CLOCK_BEHIND_S = 0.25
"""How far the drive process's clock (zero: the first SYNC it took) may be
behind the run's (zero: the first SYNC sent) in the VM: it took its first
SYNC 0.12-0.21 s after it was sent (measured, host load 8)."""


@pytest.fixture(scope="module")
def injected_run(tmp_path_factory):
    """One `hvsc hil --mode realtime --bus socketcan:vcan0 --rate 50` of
    INJECTED (one start-up of the drive process: VM time) with candump -L
    recording vcan0 from before it; without the report's plots (the
    verdict's metrics, kept). Returns a namespace of the exit status, the
    output folder, hil.json, the metrics, the log and the candump file."""
    from types import SimpleNamespace

    from engine.mcap_log import read_run
    from engine.scenario import load_scenario
    from hvsc import hil_cmd
    from hvsc.cli import main
    from hvsc.report import compute_metrics

    tmp = tmp_path_factory.mktemp("injected")
    scen = tmp / "s.toml"
    scen.write_text(INJECTED)
    out, dump = tmp / "run", tmp / "candump.log"
    kept: dict[str, object] = {}

    def metrics_only(logs, out):  # type: ignore[no-untyped-def]
        kept["metrics"] = compute_metrics(logs[0])
        return kept["metrics"]

    w0 = time.monotonic()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(hil_cmd, "write_report", metrics_only)
        rec = Background("candump", "-L", "-r", RCVBUF, "vcan0", out=dump)
        try:
            status = main(["hil", str(scen), "--mode", "realtime", "--bus", "socketcan:vcan0",
                           "--rate", "50", "--out", str(out), "--no-progress"])  # fmt: skip
            time.sleep(0.3)
        finally:
            rec.stop()
    print(f"injected run: {time.monotonic() - w0:.0f} s of wall clock, exit {status}")
    summary = json.loads((out / "hil.json").read_text())
    for k in ("injected", "master_counters", "unrecovered_drives", "schedule_slips"):
        print(f"{k}: {summary.get(k)}")
    assert "metrics" in kept, f"hvsc hil exited {status} before its report"
    return SimpleNamespace(
        status=status, out=out, summary=summary, metrics=kept["metrics"], dump=dump,
        log=read_run(out / "run.mcap"), scenario=load_scenario(scen)[0],
    )  # fmt: skip


def _frames(path: Path) -> list[tuple[float, str]]:
    """A candump -L log's (stamp, frame) lines."""
    out = []
    for line in path.read_text().splitlines():
        stamp, _, frame = line.split()
        out.append((float(stamp.strip("()")), frame))
    return out


@needs_can_utils
def test_the_injectors_frames_are_on_vcan0_and_in_frames_log(injected_run):
    """What the injector sent (hil.json's ``injected``) is what candump saw
    on vcan0 from another socket: the ten forged setpoints at 0x202 (sent
    and skipped frame times ten), the one NMT stop of drive 3, at their run
    times on candump's clock, in the cycles hil.json names; and frames.log,
    the bus as the master heard it (issue 26), holds each of them with
    candump's stamp. Every other frame candump saw while the master was on
    the bus is in frames.log too, as many of each identifier."""
    r = injected_run
    foreign, nmt = r.summary["injected"]
    assert (foreign["kind"], nmt["kind"]) == ("foreign", "nmt")
    assert foreign["frames"] + foreign["skipped"] == 10 and foreign["frames"] >= 1
    assert nmt["frames"] == 1
    forged, stop = f"202#{INJECTED_RPDO}", f"000#{p.NMT_STOP:02X}03"
    dump, log = _frames(r.dump), _frames(r.out / "frames.log")
    on_bus = [t for t, f in dump if f == forged]
    in_log = [t for t, f in log if f == forged]
    assert len(on_bus) == len(in_log) == foreign["frames"]
    (stop_bus,) = [t for t, f in dump if f == stop]
    (stop_log,) = [t for t, f in log if f == stop]
    # with candump's stamp (the kernel's receive time, as the master read it;
    # to the microsecond candump prints, the log's epoch plus run time rounded)
    assert np.abs(np.array(on_bus) - np.array(in_log)).max() <= 2e-6
    assert abs(stop_bus - stop_log) <= 2e-6
    # at their run times (the wall clock from t = 0, the first SYNC, on
    # candump's clock), within the window, none after its end
    epoch = int(r.log.metadata["clock"]["start_epoch_ns"]) / 1e9
    t_bus = np.array(on_bus) - epoch
    assert abs(t_bus[0] - foreign["first_s"]) < 0.05 and abs(t_bus[-1] - foreign["last_s"]) < 0.05
    assert 0.3 - 1e-3 <= foreign["first_s"] and foreign["last_s"] < 0.5
    assert 0.8 - 1e-3 <= nmt["first_s"] < 0.8 + 0.02
    # in the cycles hil.json names (the schedule's time, which a slip puts
    # behind the wall clock): as many SYNCs on vcan0 before them as that
    # cycle's number, or one more (its SYNC went out first)
    syncs = np.array([t for t, f in dump if f == "080#"])
    for first, t_first in ((foreign, on_bus[0]), (nmt, stop_bus)):
        k = round(first["first_cycle_s"] / 0.02)
        print(
            f"{first['kind']}: sent at {first['first_s']:.3f} s, in cycle {k} "
            f"({first['first_cycle_s']:.2f} s), after {int(np.sum(syncs < t_first))} SYNCs"
        )
        assert int(np.sum(syncs < t_first)) in (k, k + 1)
    # the rest of the bus, identifier by identifier, from the master's first
    # frame on (before it, its socket was not open): its own frames and every
    # other node's, the drives' answers to the last SYNC and what the drive
    # process sent until it ended included (recorded unread)
    count_bus: dict[str, int] = {}
    count_log: dict[str, int] = {}
    for frames, count in ((dump, count_bus), (log, count_log)):
        for t, f in frames:
            if t >= log[0][0] - 2e-6:  # (either stamp rounded to the microsecond)
                count[f.split("#")[0]] = count.get(f.split("#")[0], 0) + 1
    diff = {k: v - count_log.get(k, 0) for k, v in count_bus.items() if v != count_log.get(k, 0)}
    print(f"{len(log)} frames in frames.log; on vcan0 and not in it: {diff}")
    assert count_log == count_bus and sum(count_log.values()) == len(log)


@needs_can_utils
def test_injected_setpoints_and_nmt_stop_over_socketcan_get_their_reaction(injected_run):
    """The master counts each forged setpoint it heard (a second producer of
    its own RPDO) and the one NMT command, and takes drive 3 down for it;
    drive 2, which sees two setpoints in a SYNC period, holds for it (a
    fail-safe of its own, on its clock, after the attack began), never
    following +100 %; drive 3 is restarted or stays safe (not ACTIVE).
    The platform stays in its workspace + 0.5 deg, off the end stops; the
    exit status is the run's verdict (hvsc.hil_cmd's rules)."""
    from controller.base import MODE_HOLD

    r = injected_run
    s = r.summary
    foreign, nmt = s["injected"]
    assert s["master_counters"]["foreign_rpdo"] == foreign["frames"]
    assert s["master_counters"]["foreign_nmt"] == 1
    what = [(e["node"], e["what"]) for e in s["events"]]
    assert (3, "NMT 0x02 from another node") in what
    assert (3, "down: NMT 0x02 from another node") in what
    # heard in the cycle it went out in or the next (read before the next SYNC)
    (t_nmt,) = [e["t"] for e in s["events"] if e["what"] == "NMT 0x02 from another node"]
    assert nmt["first_cycle_s"] - 1e-9 <= t_nmt <= nmt["first_cycle_s"] + 0.02 + 1e-9
    holds = [h for h in s["drive_fail_safe"] if h["why"] == "second setpoint producer"]
    assert holds and all(h["node"] == 2 for h in holds)
    # (on the drive's clock, from the first SYNC it took: in the VM it takes
    # it up to 0.21 s after it was sent, so its clock is behind the run's)
    assert holds[0]["t"] >= foreign["first_s"] - DRIVE_CLOCK_BEHIND_S
    # never +100 % on its valve (the master never sent it: frames.log has the
    # forged frame as often as the injector sent it, the other test)
    assert not np.any(r.log.channels["/cylinder/2"]["command"] == 1.0)
    # drive 3: configured and started again after the stop, or not ACTIVE at the end
    t_stop = next(e["t"] for e in s["events"] if e["what"] == "down: NMT 0x02 from another node")
    restarted = any(e["node"] == 3 and e["what"] == "configured and started" and e["t"] > t_stop
                    for e in s["events"])  # fmt: skip
    assert restarted or s["drive_final_states"][2] != p.STATE_ACTIVE
    _in_the_workspace_off_the_end_stops(r.log, r.scenario)
    unsafe = not r.metrics.get("safety", {}).get("safe", True)
    held = int(r.log.field("/controller/sliding_surface", "mode")[-1]) == MODE_HOLD
    lost = s.get("unrecovered_drives") or []
    assert r.status == int(unsafe or held or bool(lost)), (r.status, unsafe, held, lost)
