"""``[[hil.faults]]`` in real time (issue 20): what a real-time run cannot
apply is refused before anything starts; the attacks it can apply are
sent by an injector (hil.injector) and the master sees them as in lockstep."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from engine.hil_params import NMT_COMMANDS, BusFault, HilParams
from engine.scenario import load_scenario
from hil import protocol as p
from hil.injector import MIN_PERIOD_S, REALTIME_APPLIES, Injector, check_realtime_faults
from plant.config import ParameterError

# -- faults as TOML ---------------------------------------------------------

FIELDS = ("kind", "node", "cob_id", "start_s", "end_s", "period_s", "payload", "command",
          "target", "index", "size", "value", "spoof_field", "offset", "babble_id",
          "probability")  # fmt: skip


def fault_toml(f: BusFault) -> str:
    lines = ["[[hil.faults]]"]
    for name in FIELDS:
        v = getattr(f, name)
        if v is None:
            continue
        lines.append(f"{name} = {repr(v) if isinstance(v, float) else _toml(v)}")
    return "\n".join(lines) + "\n"


def _toml(v: object) -> str:
    return f'"{v}"' if isinstance(v, str) else str(v)


def scenario_text(faults: list[BusFault], duration_s: float = 0.5) -> str:
    head = f"duration_s = {duration_s}\n[disturbance]\ntorque_step_nm = [0, 0, 0]\n"
    return head + "".join(fault_toml(f) for f in faults)


# -- what real time applies, and what it refuses -----------------------------

times = st.floats(0.0, 2.0)
drives = st.integers(1, 4)

supported = st.one_of(
    st.builds(BusFault, kind=st.sampled_from(["silent", "bus_off"]), node=st.just(0),
              start_s=times),
    st.builds(BusFault, kind=st.just("nmt"), command=st.sampled_from(NMT_COMMANDS),
              target=st.integers(0, 4), start_s=times),
    st.builds(BusFault, kind=st.just("sdo_write"), target=drives, index=st.just(0x2000),
              size=st.just(2), value=st.integers(0, 0xFFFF).map(float), start_s=times),
    st.builds(BusFault, kind=st.just("foreign"), cob_id=st.integers(0, 0x7FF),
              period_s=st.floats(MIN_PERIOD_S, 1.0), payload=st.just("0102")),
    st.builds(BusFault, kind=st.just("spoof"), cob_id=drives.map(lambda n: 0x180 + n),
              spoof_field=st.just("position_m"), offset=st.floats(-0.01, 0.01),
              period_s=st.floats(MIN_PERIOD_S, 1.0)),
)  # fmt: skip

unsupported = st.one_of(
    st.builds(BusFault, kind=st.sampled_from(["drop", "delay", "corrupt", "wrong_dlc"]),
              node=st.integers(-1, 4), cob_id=st.sampled_from([-1, 0x080, 0x181, 0x281]),
              probability=st.floats(0.0, 1.0), start_s=times),
    st.builds(BusFault, kind=st.sampled_from(["silent", "bus_off"]),
              node=st.sampled_from([-1, 1, 2, 3, 4]), start_s=times),
    st.builds(BusFault, kind=st.sampled_from(["silent", "bus_off"]), node=st.just(0),
              cob_id=st.integers(0, 0x7FF), start_s=times),
    st.builds(BusFault, kind=st.just("babble"), node=st.integers(-1, 127),
              babble_id=st.integers(0, 0x7FF), start_s=times),
    st.builds(BusFault, kind=st.just("spoof"), cob_id=drives.map(lambda n: 0x180 + n),
              spoof_field=st.just("position_m"), offset=st.floats(-0.01, 0.01),
              period_s=st.just(0.0) | st.floats(1e-5, MIN_PERIOD_S, exclude_max=True)),
    st.builds(BusFault, kind=st.just("foreign"), cob_id=st.integers(0, 0x7FF),
              period_s=st.floats(1e-5, MIN_PERIOD_S, exclude_max=True), payload=st.just("ff")),
)  # fmt: skip


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(before=st.lists(supported, max_size=3), bad=unsupported,
       after=st.lists(supported | unsupported, max_size=3))  # fmt: skip
def test_a_fault_real_time_cannot_apply_is_refused_in_one_line_before_anything(
    tmp_path, capsys, before, bad, after
):
    """``hvsc hil --mode realtime`` on a scenario whose first fault real time
    cannot apply is ``hil.faults[i]`` of them: exit 2, one line naming the
    file, the index, kind and node, and what real time applies; nothing on
    stdout, no output folder. (Lockstep takes the same file.)"""
    from hvsc.cli import main

    path = tmp_path / "faults.toml"
    path.write_text(scenario_text([*before, bad, *after]))
    out = tmp_path / "never"
    assert main(["hil", str(path), "--mode", "realtime", "--out", str(out)]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.splitlines()
    assert len(lines) == 1, lines
    i = len(before)
    assert lines[0].startswith(
        f'hvsc hil: error: {path}: hil.faults[{i}]: kind "{bad.kind}", node {bad.node}: '
        "--mode realtime cannot apply it ("
    )
    assert lines[0].endswith(REALTIME_APPLIES)
    assert not out.exists()
    # The same faults as the scenario loads them (nothing lost in the file)
    sc = load_scenario(path)[0]
    assert sc.hil.faults == (*before, bad, *after)


@settings(max_examples=40, deadline=None)
@given(faults=st.lists(supported, max_size=5))
def test_every_fault_real_time_applies_passes_its_check(faults):
    check_realtime_faults(faults)


def test_run_realtime_refuses_before_any_thread_or_socket(hil_scenario):
    """The Python entry point refuses as the command does (and opens no bus:
    the conftest fails a test that leaves one open)."""
    from hil.realtime import run_realtime

    threads = threading.active_count()
    hil = HilParams(rate_hz=100, faults=(BusFault(kind="drop", node=2, probability=0.5),))
    with pytest.raises(ParameterError, match=r'hil.faults\[0\]: kind "drop", node 2: '):
        run_realtime(hil_scenario, hil, "virtual:refused")
    assert threading.active_count() == threads


def test_the_api_refuses_a_real_time_run_it_cannot_apply(tmp_path):
    import hvsc

    path = tmp_path / "babble.toml"
    path.write_text(scenario_text([BusFault(kind="babble", node=9)]))
    with pytest.raises(ValueError, match=r'hil.faults\[0\]: kind "babble", node 9: '):
        hvsc.hil(path, mode="realtime", out=tmp_path / "o", duration_s=0.1)
    assert not (tmp_path / "o").exists()


# -- the injector alone --------------------------------------------------------


def _heard(bus: can.BusABC, n: int) -> list[can.Message]:
    got = []
    while len(got) < n and (m := bus.recv(2.0)) is not None:
        got.append(m)
    return got


def test_the_injector_sends_each_attack_as_the_bus_model_builds_it():
    """On a virtual bus, a listener hears the injector's frames: a foreign
    range in turn (period 10 ms, 0.1 s: ten frame times, each sent or
    counted skipped), the NMT command and the expedited SDO download bytes
    as CiA 301 lays them out, and a spoof of the last real TPDO1 heard (a
    real one sent before), its position moved by the offset."""
    faults = (
        BusFault(kind="foreign", cob_id=0x300, cob_id_last=0x302, period_s=0.01, end_s=0.1,
                 payload="a5"),
        BusFault(kind="nmt", command=p.NMT_STOP, target=2, start_s=0.02),
        BusFault(kind="sdo_write", target=3, index=0x1017, subindex=0, size=2, value=500.0,
                 start_s=0.03),
        BusFault(kind="spoof", cob_id=0x181, spoof_field="position_m", offset=0.01,
                 period_s=0.05, start_s=0.06, end_s=0.1),
    )  # fmt: skip
    listener = can.Bus(interface="virtual", channel="inj", receive_own_messages=False)
    inj = Injector("virtual:inj", faults, fd_bus=False)
    real = p.pack_tpdo1(0x0637, 0.123456, -0.25)
    try:
        listener.send(can.Message(arbitration_id=0x181, data=real, is_extended_id=False))
        time.sleep(0.01)
        inj.start(time.perf_counter())
        time.sleep(0.15)
        inj.stop()
        s = {x["index"]: x for x in inj.summary()}
        sent = sum(x["frames"] for x in s.values())
        got = _heard(listener, sent)
    finally:
        inj.close()
        listener.shutdown()
    assert len(got) == sent == len(inj.log)
    assert s[0]["frames"] + s[0]["skipped"] == 10
    assert s[1]["frames"] == s[2]["frames"] == 1
    assert s[3]["frames"] + s[3]["skipped"] == 1  # one frame time (0.06) in [0.06, 0.1)
    by_id: dict[int, list[bytes]] = {}
    for m in got:
        by_id.setdefault(m.arbitration_id, []).append(bytes(m.data))
    foreign = [i for i, t, m, _ in inj.log if i == 0]
    assert sum(len(by_id.get(c, [])) for c in (0x300, 0x301, 0x302)) == len(foreign)
    assert all(d == b"\xa5" for c in (0x300, 0x301, 0x302) for d in by_id.get(c, []))
    assert by_id[p.NMT_ID] == [bytes([0x02, 0x02])]
    # 0x2B: expedited download of 2 bytes; index little-endian, subindex, value
    assert by_id[0x603] == [bytes([0x2B, 0x17, 0x10, 0x00, 0xF4, 0x01, 0x00, 0x00])]
    if s[3]["frames"]:
        (forged,) = by_id[0x181]
        sw, pos, spool = p.TPDO1.unpack(forged)
        sw0, pos0, spool0 = p.TPDO1.unpack(real)
        assert (sw, spool) == (sw0, spool0)
        assert pos - pos0 == round(0.01 / p.POSITION_UNIT_M)


def test_a_late_injector_skips_frame_times_instead_of_a_burst(monkeypatch):
    """Started 55 ms after the run's t = 0 (as a thread stalled that long),
    a 10 ms foreign attack from 0 to 0.1 s counts the frame times it missed
    as skipped and sends each later one once: ten in all."""
    listener = can.Bus(interface="virtual", channel="late", receive_own_messages=False)
    inj = Injector("virtual:late", (BusFault(kind="foreign", cob_id=0x300, period_s=0.01,
                                             end_s=0.1, payload=""),), fd_bus=False)  # fmt: skip
    try:
        inj.start(time.perf_counter() - 0.055)
        time.sleep(0.1)
        inj.stop()
        (s,) = inj.summary()
        got = _heard(listener, s["frames"])
    finally:
        inj.close()
        listener.shutdown()
    assert s["skipped"] >= 5 and s["frames"] + s["skipped"] == 10
    assert len(got) == s["frames"]


def test_no_periodic_frame_goes_out_after_its_window():
    """A foreign attack every 50 ms from 0 to 0.07 s (frame times 0 and
    0.05) whose thread starts at 0.08 s of the run: frame time 0 is more
    than a period late, 0.05 less than one but after the window's end
    (0.07); both are skipped, nothing is sent (before, 0.05's went out at
    0.08: the VM's last forged setpoint came 0.1 ms after its window)."""
    listener = can.Bus(interface="virtual", channel="window", receive_own_messages=False)
    attack = BusFault(kind="foreign", cob_id=0x300, period_s=0.05, end_s=0.07, payload="01")
    inj = Injector("virtual:window", (attack,), fd_bus=False)
    try:
        inj.start(time.perf_counter() - 0.08)
        time.sleep(0.1)
        inj.stop()
        (s,) = inj.summary()
        got = listener.recv(0.05)
    finally:
        inj.close()
        listener.shutdown()
    assert (s["frames"], s["skipped"], s["first_s"]) == (0, 2, None) and got is None


def test_the_injector_names_the_cycle_each_attack_went_out_in():
    """hil.json's ``injected`` gives, beside the wall-clock times, the cycle
    (its time on the schedule, the events' clock) the control loop was in
    when the first and last frame went out: what it set last."""
    faults = (BusFault(kind="nmt", command=p.NMT_STOP, target=2, start_s=0.0),
              BusFault(kind="nmt", command=p.NMT_START, target=2, start_s=0.06))  # fmt: skip
    listener = can.Bus(interface="virtual", channel="cycles", receive_own_messages=False)
    inj = Injector("virtual:cycles", faults, fd_bus=False)
    try:
        inj.cycle_s = 0.25
        inj.start(time.perf_counter())
        assert _heard(listener, 1)
        inj.cycle_s = 0.5
        assert _heard(listener, 1)
        inj.stop()
        first, second = inj.summary()
    finally:
        inj.close()
        listener.shutdown()
    assert (first["first_cycle_s"], first["last_cycle_s"]) == (0.25, 0.25)
    assert (second["first_cycle_s"], second["last_cycle_s"]) == (0.5, 0.5)
    assert 0.0 <= first["first_s"] < second["first_s"] and second["first_s"] >= 0.06


# -- a real-time run against a lockstep run ------------------------------------

ATTACKS = [
    BusFault(kind="foreign", cob_id=0x123, payload="0102", period_s=0.02, start_s=0.1,
             end_s=0.6),
    BusFault(kind="sdo_write", target=1, index=0x1017, size=2, value=0.0, start_s=0.2),
    BusFault(kind="spoof", cob_id=0x183, spoof_field="position_m", offset=0.01, period_s=0.01,
             start_s=0.3, end_s=0.45),
    BusFault(kind="nmt", command=p.NMT_STOP, target=2, start_s=0.5),
]  # fmt: skip


def test_injected_attacks_in_real_time_reach_the_master_as_in_lockstep(tmp_path):
    """The same four attacks (foreign frames, an SDO write, a second TPDO1
    producer, an NMT stop) in a 1 s run at 100 Hz, lockstep and real time
    on the virtual bus (threads). Real time's master hears every frame the
    injector sent (the attacks end well before the run), classifies the
    foreign ones as lockstep's does, counts the one foreign SDO request and
    NMT command and logs the NMT for drive 2, as lockstep's; each forged
    TPDO1 is a real one it heard with the position 10 mm on. Times are the
    wall clock's: not asserted."""
    from hil.realtime import run_realtime
    from hil.run import run_lockstep

    path = tmp_path / "attacks.toml"
    path.write_text(scenario_text(ATTACKS, duration_s=1.0))
    sc, base = load_scenario(path)
    hil = dataclasses.replace(sc.hil, rate_hz=100.0)
    lock = run_lockstep(sc, hil, "virtual:lockattacks", base_dir=str(base), show_progress=False)
    ls = lock.summary()
    rt = run_realtime(sc, hil, "virtual:rtattacks", base_dir=str(base))
    rs = rt.summary()

    inj = {x["index"]: x for x in rs["injected"]}
    assert [inj[i]["kind"] for i in range(4)] == ["foreign", "sdo_write", "spoof", "nmt"]
    assert inj[0]["frames"] + inj[0]["skipped"] == math.ceil(0.5 / 0.02)
    assert inj[1]["frames"] == inj[3]["frames"] == 1
    # every injected frame reached the master (recorded as received)
    heard = [(r.cob_id, r.data) for r in rt.records]
    for _, _, msg, _ in rt.injector_log:
        assert (msg.arbitration_id, bytes(msg.data)) in heard
    foreign_rt = sum(1 for r in rt.records if r.cob_id == 0x123)
    foreign_lock = sum(1 for r in lock.segment.arbiter.records if r.cob_id == 0x123 and r.on_wire)
    assert foreign_rt == inj[0]["frames"]
    assert rs["frames_by_class"]["unknown"] == foreign_rt
    assert ls["frames_by_class"]["unknown"] == foreign_lock == 25
    # What came after the final SYNC (the drives' answers to it) is recorded,
    # unread (frames.log is the bus while the master was on it, issue 26).
    last_sync = max(i for i, r in enumerate(rt.records) if r.cob_id == p.SYNC_ID)
    after = rt.records[last_sync + 1 :]
    assert after and all(r.fate == "unread" for r in after)
    assert sum(1 for r in rt.records if r.fate == "unread") == len(after)
    # the master logs the NMT command in the cycle hil.json says it went out
    # in, or the next (it reads what came after a cycle's TPDOs at the next)
    (t_nmt,) = [e["t"] for e in rs["events"] if e["what"] == "NMT 0x02 from another node"]
    assert inj[3]["first_cycle_s"] - 1e-9 <= t_nmt <= inj[3]["first_cycle_s"] + 0.01 + 1e-9
    for s in (ls, rs):
        assert s["master_counters"]["foreign_nmt"] == 1
        assert s["master_counters"]["foreign_sdo"] == 1
        assert any(e["node"] == 2 and e["what"] == "NMT 0x02 from another node"
                   for e in s["events"])  # fmt: skip
    # Lockstep's drive 2 was up and goes down for it; real time's on a loaded
    # machine may be re-configuring already (late TPDOs taken as a second
    # producer, the flow check: seen in 2 of 12 runs), and stays so.
    assert any(e["node"] == 2 and e["what"] == "down: NMT 0x02 from another node"
               for e in ls["events"])  # fmt: skip
    # the forged TPDO1s: a real one heard, the position 10 mm on, the rest as it was
    forged = [(m, real) for i, _, m, real in rt.injector_log if i == 2]
    assert len(forged) == inj[2]["frames"] >= 1
    for m, real in forged:
        assert real is not None and (0x183, real) in heard
        sw, pos, spool = p.TPDO1.unpack(bytes(m.data))
        sw0, pos0, spool0 = p.TPDO1.unpack(real)
        assert (sw, spool) == (sw0, spool0) and pos - pos0 == round(0.01 / p.POSITION_UNIT_M)


@pytest.mark.slow
def test_hvsc_hil_realtime_reports_the_injected_attacks(tmp_path):
    """The command's real-time run of an NMT stop and foreign frames: exit
    status as the run's verdict has it, hil.json lists what was injected,
    frames.log holds each foreign frame the master heard."""
    import json

    from hvsc.cli import main

    path = tmp_path / "attacks.toml"
    path.write_text(scenario_text([ATTACKS[0], ATTACKS[3]], duration_s=0.8))
    out = tmp_path / "o"
    status = main(["hil", str(path), "--mode", "realtime", "--rate", "100", "--out", str(out),
                   "--no-progress"])  # fmt: skip
    assert status in (0, 1)  # (a loaded machine's run may end unsafe: not this test's)
    s = json.loads((out / "hil.json").read_text())
    assert [x["kind"] for x in s["injected"]] == ["foreign", "nmt"]
    foreign = s["injected"][0]["frames"]
    assert foreign + s["injected"][0]["skipped"] == 25
    lines = Path(out / "frames.log").read_text().splitlines()
    assert sum(1 for x in lines if " 123#0102" in x) == foreign
    assert s["master_counters"]["foreign_nmt"] == 1


def test_a_stall_before_the_first_sync_moves_the_runs_zero_and_the_injectors(tmp_path, monkeypatch):
    """The machine stalls 0.3 s just before the first SYNC (as the VM did,
    0.76 s): t = 0 is still that SYNC (within a cycle), on the master's clock
    (frames.log's) and the injector's, so an NMT command due at 0.1 s goes
    out after it (before, the zero was taken
    before the loop: the first SYNC came at 0.3 s and the attack before it,
    where a drive without a SYNC yet judges no setpoint period)."""
    from hil import realtime

    sleep, stalled = realtime.sleep_until, []

    def stall_once(t: float) -> None:
        if not stalled:
            stalled.append(t)
            time.sleep(0.3)
        sleep(t)

    monkeypatch.setattr(realtime, "sleep_until", stall_once)
    path = tmp_path / "late.toml"
    nmt = BusFault(kind="nmt", command=p.NMT_START, target=2, start_s=0.1)
    path.write_text(scenario_text([nmt], duration_s=0.4))
    sc, base = load_scenario(path)
    hil = dataclasses.replace(sc.hil, rate_hz=100.0)
    rt = realtime.run_realtime(sc, hil, "virtual:stall", base_dir=str(base))
    s = rt.summary()
    syncs = [r.t_end for r in rt.records if r.cob_id == p.SYNC_ID and r.t_end >= -1e-3]
    assert stalled and abs(syncs[0]) < 0.01
    ((i, t_sent, msg, _),) = rt.injector_log
    (t_rec,) = [r.t_end for r in rt.records if r.cob_id == p.NMT_ID and r.fate == "intruding"]
    assert 0.1 <= t_sent and syncs[0] < t_rec
    # (its cycle: at most its wall time, behind by the slips after the zero)
    assert 0.0 <= s["injected"][0]["first_cycle_s"] <= t_sent
    assert s["schedule_slips"] >= 1


@pytest.mark.parametrize("kind", ["nmt", "foreign"])
def test_an_attack_due_at_the_runs_zero_goes_out_after_the_first_sync(tmp_path, kind):
    """t = 0 is the first SYNC: an attack due then goes out after it, and the
    first SYNC is where the schedule has it (before, the injector's thread
    was started between the zero and that SYNC: at 500 Hz the SYNC went out
    2.4-5.2 ms late and an NMT due at 0 before it, in each of four runs)."""
    from hil import realtime

    attack = (
        BusFault(kind="nmt", command=p.NMT_START, target=2, start_s=0.0)
        if kind == "nmt"
        else BusFault(kind="foreign", cob_id=0x7E5, start_s=0.0, end_s=0.1, period_s=0.01)
    )
    path = tmp_path / "zero.toml"
    path.write_text(scenario_text([attack], duration_s=0.2))
    sc, base = load_scenario(path)
    rt = realtime.run_realtime(sc, sc.hil, "virtual:zero", base_dir=str(base))
    syncs = [r.t_end for r in rt.records if r.cob_id == p.SYNC_ID and r.t_end >= -1e-3]
    first_attack = min(t for _, t, _, _ in rt.injector_log)
    cob_id = rt.injector_log[0][2].arbitration_id
    first_heard = min(
        r.t_end for r in rt.records if r.cob_id == cob_id and r.t_end >= -1e-3 and r.fate != "ok"
    )
    assert syncs[0] < first_attack and syncs[0] < first_heard
