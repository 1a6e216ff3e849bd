"""Recovery that cannot be exhausted: restarts and fault resets with
back-off (hil.recovery), a drive that refuses a fault reset while its
cause is there, and one that takes it and is taken back. Lockstep runs in
simulation time on the virtual bus."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import hil.drive
from controller.base import MODE_FOUR_LEGS, MODE_LOCKED, D
from engine.hil_params import HilParams
from engine.scenario import FaultConfig
from hil import protocol as p
from hil.drive import DriveEmulator
from hil.node_watch import NodeWatch
from hil.recovery import (
    FAULT_RESET_CALM_S,
    FAULT_RESET_FIRST_S,
    LEFT_FAULT,
    RESTART_BACKOFF_MAX_S,
    SEND_RESET,
    fault_reset_step,
    restart_backoff_s,
)
from hil.run import run_lockstep
from plant.state import S

DT = 0.002


def reset_times(w: NodeWatch, t_end: float, takes_it_at: float = np.inf) -> list[float]:
    """The times the master sends fault resets to a drive in FAULT that
    refuses them until ``takes_it_at``."""
    sent = []
    for k in range(int(round(t_end / DT))):
        t = k * DT
        if t >= takes_it_at and w.reset_sent:
            w.status = p.STATE_DISABLED
        if fault_reset_step(w, t) == SEND_RESET:
            sent.append(t)
    return sent


def in_fault() -> NodeWatch:
    return NodeWatch(phase="up", fault="confirmed", status=p.STATE_FAULT)


def test_fault_resets_back_off_and_never_stop():
    """A drive that refuses every reset is still reset once per longest
    back-off after a minute: the intervals double from the first delay up
    to the cap (the closed-form sequence), and no count runs out."""
    sent = reset_times(in_fault(), 60.0)
    gaps = np.diff([0.0, *sent])
    # +1 cycle per gap: a refusal is seen in the cycle after the reset.
    want = [min(RESTART_BACKOFF_MAX_S, FAULT_RESET_FIRST_S * 2**k) for k in range(len(gaps))]
    steps = np.round(gaps / DT).astype(int)
    want_steps = np.round(np.asarray(want) / DT).astype(int) + (np.arange(len(gaps)) > 0)
    assert np.array_equal(steps, want_steps)
    assert sum(1 for t in sent if t > 50.0) >= 9


def test_a_reset_taken_hands_the_drive_to_the_restart_and_a_calm_fault_starts_afresh():
    w = in_fault()
    sent = reset_times(w, 0.5, takes_it_at=0.0)
    assert sent == [pytest.approx(FAULT_RESET_FIRST_S)]
    assert not w.reset_sent  # LEFT_FAULT was returned once
    w2 = in_fault()
    assert fault_reset_step(w2, 0.0) != LEFT_FAULT
    # Long after the last reset, the back-off starts from the first delay again.
    w.status, w.last_reset_t, w.reset_backoff_s = p.STATE_FAULT, 0.0, RESTART_BACKOFF_MAX_S
    t0 = FAULT_RESET_CALM_S + 0.1
    fault_reset_step(w, t0)
    assert w.reset_at == pytest.approx(t0 + FAULT_RESET_FIRST_S)


def test_restart_back_off_doubles_and_is_immediate_after_a_calm_spell():
    b, seq = 0.0, []
    for _ in range(8):
        b = restart_backoff_s(b, 0.0)
        seq.append(b)
    assert seq == [min(RESTART_BACKOFF_MAX_S, 0.02 * 2**k) for k in range(8)]
    assert restart_backoff_s(RESTART_BACKOFF_MAX_S, 1.5) == 0.0


class _TripsOnce(DriveEmulator):
    """Drive 2's over-pressure check trips in the SYNC period at ``TRIP_S``
    (its limit below any pressure then): the fault is real to the drive, its
    fail-safe vents the chambers, and then its cause is gone."""

    TRIP_S = 0.5

    def on_sync(self, can_id, data, timestamp):
        limit = self.over_pressure_pa
        if self.id == 2 and abs(self.now - self.TRIP_S) < DT / 2:
            self.over_pressure_pa = 0.0
        try:
            super().on_sync(can_id, data, timestamp)
        finally:
            self.over_pressure_pa = limit


def run_with_trip(sc, monkeypatch):
    monkeypatch.setattr(hil.drive, "DriveEmulator", _TripsOnce)
    r = run_lockstep(sc, HilParams(), show_progress=False)
    return r, r.summary(), r.run.rows


def test_an_over_pressure_trip_is_reset_and_the_drive_taken_back(hil_scenario, monkeypatch):
    """Drive 2 trips on over-pressure at 0.5 s (EMCY 0xFF01, FAULT, bypass
    open). Before, the master never reset it: three legs to the end. Now it
    sends a fault-reset edge once the back-off has passed, the drive (its
    chambers vented below supply) takes it, the master re-configures it,
    reads it back and takes it back; the run ends on four legs."""
    sc = dataclasses.replace(hil_scenario, duration_s=1.5)
    r, s, rows = run_with_trip(sc, monkeypatch)
    drive = r.segment.drives[1]
    assert [c for _, c in drive.emcy_sent] == [p.EMCY_OVER_PRESSURE]
    ev = [(e["t"], e["what"]) for e in s["events"] if e["node"] == 2]
    names = [w for _, w in ev]
    i = names.index("fault confirmed")
    assert names[i:].index("fault reset") < names[i:].index("configured and started")
    t_reset = next(t for t, w in ev if w == "fault reset")
    assert t_reset == pytest.approx(ev[i][0] + FAULT_RESET_FIRST_S, abs=DT)
    assert drive.state == p.STATE_ACTIVE and drive.resets_refused == 0
    back = s["recovered_at_s"]["2"]
    assert t_reset < back < t_reset + 0.2  # a configuration (~80 ms) after the reset
    k = int(round((back + 0.01) / DT))
    assert np.all(rows.health[k:] == 1.0)
    assert np.all(rows.diag[k:, D.mode] == MODE_FOUR_LEGS)
    assert s["unrecovered_drives"] == []


def test_a_latched_fault_refuses_every_reset_and_keeps_its_fail_safe(hil_scenario):
    """An internal fault of drive 2 (the scenario's float fault at 0.5 s)
    does not go away: every reset the master sends (with back-off) is
    refused, the bypass stays open throughout (no reset flickers the leg
    back to locked) and the drive is never readmitted."""
    sc = dataclasses.replace(
        hil_scenario, duration_s=1.6, fault=FaultConfig(leg=2, time_s=0.5, valve="float")
    )
    r = run_lockstep(sc, HilParams(), show_progress=False)
    s, rows = r.summary(), r.run.rows
    drive = r.segment.drives[1]
    sent = [e["t"] for e in s["events"] if e["node"] == 2 and e["what"] == "fault reset"]
    assert len(sent) >= 4 and drive.resets_refused == len(sent)
    gaps = np.diff(sent)
    assert np.all(gaps[1:] > 1.9 * gaps[:-1] - DT)  # doubling
    k = int(round(0.5 / DT)) + 1
    assert np.all(rows.bypass[k:, 1] == 1.0)
    assert drive.state == p.STATE_FAULT and s["unrecovered_drives"] == [2]


def test_a_locked_leg_rejoins_from_the_forces_the_legs_hold():
    """Drive 2 put into pre-operational by another node every 0.1 s
    (examples/hil_attack_nmt_preop_x7.toml, to 1.45 s: three restarts and
    rejoins). While it is down it is a locked leg, a rigid link carrying its
    share; each rejoin used to blend the force targets from the three-leg
    solution without it, which for legs 1, 3, 4 asks ~50 kN of legs 1 and 3:
    valve steps of 0.46-0.65 and a chamber at 0.43 MPa. Blended from the
    forces the legs hold, no chamber comes near the bench's 0.5 MPa margin."""
    from pathlib import Path

    from engine.scenario import load_scenario

    path = Path(__file__).parents[2] / "examples" / "hil_attack_nmt_preop_x7.toml"
    sc = load_scenario(path)[0]
    sc = dataclasses.replace(sc, period_s=DT, duration_s=1.45)
    r = run_lockstep(sc, sc.hil, show_progress=False)
    s, rows = r.summary(), r.run.rows
    back = [e["t"] for e in s["events"] if e["node"] == 2 and e["what"] == "recovered"]
    assert len(back) == 3
    mode = rows.diag[:, D.mode]
    for t in back:  # each rejoin is from the locked-leg structure to four legs
        k = int(round(t / DT))
        assert mode[k - 1] == MODE_LOCKED and mode[k] == MODE_FOUR_LEGS
    assert rows.x[:, S.pa : S.pb + 4].min() > 0.5e6


@pytest.mark.slow
def test_200000_random_frames_leave_every_drive_back():
    """bench/can_attacks.py's fuzz: 2e5 random frames from an outside node,
    ten per cycle for 40 s (the bus overloaded), then quiet for the longest
    back-off and 0.5 s. Every drive is followed at the end (before: 2 of 4,
    two tripped on over-pressure during the traffic and were never reset).
    About 40 s of CPU."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[2] / "bench" / "can_attacks.py"
    spec = importlib.util.spec_from_file_location("bench_can_attacks", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    f = bench.fuzz()
    assert f["sent"] >= 200_000 and f["back"] == 4


def _frames_from_mcap(path) -> list[dict]:
    """The run's /can/frames, read with the mcap library itself (not
    engine.mcap_log), in log order."""
    import json

    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(["/can/frames"])]


def _resets_on_the_wire(frames: list[dict], nid: int) -> list[dict]:
    """Every setpoint frame the master put on the wire for ``nid`` with the
    fault-reset bit in its control word, with what the frames say of it: the
    drive's last fault EMCY before it, and its status in its next TPDO1."""
    out = []
    for i, f in enumerate(frames):
        data = bytes.fromhex(f["data"])
        if f["id"] != p.RPDO1_BASE + nid or f["node"] != 0 or f["fate"] != "ok":
            continue
        if not int.from_bytes(data[:2], "little") & p.CW_RESET_FAULT:
            continue
        codes = [int.from_bytes(bytes.fromhex(e["data"])[:2], "little")
                 for e in frames[:i] if e["id"] == p.EMCY_BASE + nid]  # fmt: skip
        faults = [c for c in codes if c not in (p.EMCY_RESET, *p.EMCY_WARNINGS)]
        answer = next((bytes.fromhex(e["data"]) for e in frames[i + 1 :]
                       if e["id"] == p.TPDO1_BASE + nid and e["fate"] == "ok"), None)  # fmt: skip
        if answer is None:
            result = "pending"
        else:
            state = int.from_bytes(answer[:2], "little") & p.SW_STATE_MASK
            result = "refused" if state == p.STATE_FAULT else "taken"
        out.append({"t": f["t"], "cause": faults[-1] if faults else None, "result": result})
    return out


@pytest.mark.parametrize("case", ["trips_once", "latched_float"])
def test_hil_json_lists_each_fault_reset_as_the_frames_in_the_mcap_show_it(
    case, tmp_path, monkeypatch
):
    """``hvsc hil`` (lockstep): drive 2 trips on over-pressure once at 0.5 s
    (the master's reset is taken), or its valve floats for good from 0.5 s
    (every reset refused). hil.json's ``fault_resets`` is, one for one, the
    setpoint frames with the reset bit the MCAP's /can/frames hold: the same
    node and cycle, the cause the drive's last fault EMCY on the wire gave,
    and the answer its next TPDO1's status gives; the report lists them."""
    import json

    from hvsc.cli import main

    scen = tmp_path / "fault.toml"
    text = "duration_s = 1.6\n[disturbance]\ntorque_step_nm = [0, 0, 0]\n"
    if case == "latched_float":
        text += '[fault]\nleg = 2\ntime_s = 0.5\nvalve = "float"\n'
    else:
        monkeypatch.setattr(hil.drive, "DriveEmulator", _TripsOnce)
    scen.write_text(text)
    out = tmp_path / "out"
    main(["hil", str(scen), "--out", str(out), "--no-progress"])
    s = json.loads((out / "hil.json").read_text())
    listed = s["fault_resets"]
    wire = _resets_on_the_wire(_frames_from_mcap(out / "run.mcap"), 2)
    assert {r["node"] for r in listed} == {2}
    assert len(listed) == len(wire) >= (4 if case == "latched_float" else 1)
    for r, w in zip(listed, wire, strict=True):
        assert 0.0 < w["t"] - r["t_s"] < DT  # on the wire within the cycle it names
        assert r["cause"].startswith(f"0x{w['cause']:04X} ")
        assert r["result"] == w["result"]
    code, result = (
        (p.EMCY_INTERNAL, "refused") if case == "latched_float" else (p.EMCY_OVER_PRESSURE, "taken")
    )
    assert {w["cause"] for w in wire} == {code}
    assert result in {r["result"] for r in listed}
    # The events say the same, one "fault reset" per entry.
    sent = [e["t"] for e in s["events"] if e["node"] == 2 and e["what"] == "fault reset"]
    assert sent == [r["t_s"] for r in listed]
    report = (out / "report.md").read_text()
    assert "Master's fault resets" in report
    for r in listed:
        assert f"| {r['t_s']:.3f} | 2 | {r['cause']} | {r['result']} |" in report
    # ... and every event of the master, in hil.json's order.
    assert report.count("| fault reset |") == len(sent)
    at = [report.index(f"| {e['t']:.3f} | {e['node']} | {e['what']} |") for e in s["events"]]
    assert at == sorted(at)
