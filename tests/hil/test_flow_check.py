"""A leg's position and pressures must obey its valve's flow under the
reported spool (hil.plausibility.FlowCheck): a replay that copies the
master's setpoints into the spool field while its position and pressures
stay put, or loop, is found within a few cycles, and the leg comes back
once its readings obey the flow again (the verdict does not latch).
Evidence: a valve and cylinder simulated independently of the plant (the
spool's second-order lag, the orifice law, the chambers' pressure
equations and a mass-spring load, integrated by scipy's solve_ivp), its
readings sampled with the sensors' noise and the TPDOs' quanta under
generated commands; generated replays of its readings; and a lockstep run
of the attack."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.plausibility import FLOW_FAILS, FLOW_WINDOW_CYCLES, FlowCheck, FlowWindow
from plant.hydraulics import CylinderParams
from plant.sensors import SensorParams

from .checks import beyond_workspace_deg

EXAMPLES = Path(__file__).parents[2] / "examples"
DT = 0.002
CATCH_CYCLES = FLOW_WINDOW_CYCLES + FLOW_FAILS + 1
"""Readings of a replay by which the flow check has dropped the leg: the
first carries the setpoint of before (copied a cycle late), then a window
of replayed intervals, FLOW_FAILS of them in a row: 18 ms at 500 Hz."""

WORST = {"legit": -math.inf}
"""The largest excess (FlowCheck.excess) a legitimate trajectory reached."""


def orifice(dp: float, p_cr: float) -> float:
    """sign(dp) sqrt|dp| with a laminar core of width p_cr (the textbook
    transition, written here again: dp / (dp^2 + p_cr^2)^(1/4))."""
    return dp / (dp * dp + p_cr * p_cr) ** 0.25


def simulate(
    cyl: CylinderParams, commands: np.ndarray, mass_kg: float, spring_n_per_m: float,
    load_n: float, supply_pa: float | None = None,
) -> np.ndarray:  # fmt: skip
    """(n + 1, 4) states (x, p_A, p_B, y) at the SYNCs of a valve-driven
    cylinder under ``commands`` (one per cycle, held), from rest at the
    pressures that hold ``load_n``. Valve: y'' = w^2 (u - y) - 2 z w y';
    a critically lapped 4/3 valve; chambers beta / V (Q - A v); the piston a
    mass on a spring, viscous damping, the load force. ``supply_pa``: the
    machine's supply pressure, when it is not the nominal one (a drop the
    master does not know of)."""
    kv = cyl.rated_flow_l_per_min / 60e3 / math.sqrt(cyl.rated_drop_pa / 2)
    ps = cyl.supply_pressure_pa if supply_pa is None else supply_pa
    pt, pcr = cyl.tank_pressure_pa, cyl.laminar_drop_pa
    aa = math.pi / 4 * cyl.bore_m**2
    ab = aa - math.pi / 4 * cyl.rod_m**2
    va0 = cyl.dead_volume_m3 + aa * cyl.stroke_m / 2
    vb0 = cyl.dead_volume_m3 + ab * cyl.stroke_m / 2
    beta, cin = cyl.bulk_modulus_pa, cyl.leakage_m3_per_s_pa
    w, z = 2 * math.pi * cyl.spool_frequency_hz, cyl.spool_damping
    lo, hi = cyl.vapour_pressure_pa, cyl.relief_pressure_pa

    def rhs(_t: float, s: np.ndarray, u: float) -> list[float]:
        x, v, pa, pb, y, yd = s
        yc = min(1.0, max(-1.0, y))
        if yc >= 0:
            qa, qb = kv * yc * orifice(ps - pa, pcr), kv * yc * orifice(pb - pt, pcr)
        else:
            qa, qb = kv * yc * orifice(pa - pt, pcr), kv * yc * orifice(ps - pb, pcr)
        ql = cin * (pa - pb)
        dpa = beta / (va0 + aa * x) * (qa - ql - aa * v)
        dpb = beta / (vb0 - ab * x) * (-qb + ql + ab * v)
        # (relief and vapour as bounds: the check does not judge there)
        dpa = min(dpa, 0.0) if pa >= hi else max(dpa, 0.0) if pa <= lo else dpa
        dpb = min(dpb, 0.0) if pb >= hi else max(dpb, 0.0) if pb <= lo else dpb
        f = pa * aa - pb * ab - spring_n_per_m * x - 2e4 * v - load_n
        return [v, f / mass_kg, dpa, dpb, yd, w * w * (u - y) - 2 * z * w * yd]

    # At rest with the load held: p_A A_A - p_B A_B = load, p_A + p_B = p_S + p_T.
    pa0 = (load_n + (ps + pt) * ab) / (aa + ab)
    s = np.array([0.0, 0.0, pa0, ps + pt - pa0, 0.0, 0.0])
    out = [s[[0, 2, 3, 4]].copy()]
    for u in commands:
        sol = scipy.integrate.solve_ivp(rhs, (0.0, DT), s, args=(float(u),), rtol=1e-9,
                                        atol=[1e-12, 1e-10, 1.0, 1.0, 1e-12, 1e-9])  # fmt: skip
        s = sol.y[:, -1]
        s[2:4] = np.clip(s[2:4], lo, hi)
        out.append(s[[0, 2, 3, 4]].copy())
    return np.array(out)


def readings(states: np.ndarray, sensors: SensorParams, seed: int) -> np.ndarray:
    """What the drive sends: noise, then the TPDO quanta (1 um, 1 kPa, 1/16384)."""
    rng = np.random.default_rng(seed)
    n = len(states)
    x = states[:, 0] + sensors.position_noise_m * rng.standard_normal(n)
    pa = states[:, 1] + sensors.pressure_noise_pa * rng.standard_normal(n)
    pb = states[:, 2] + sensors.pressure_noise_pa * rng.standard_normal(n)
    y = np.clip(states[:, 3], -1, 1) + sensors.spool_noise * rng.standard_normal(n)
    return np.column_stack(
        [np.round(x / 1e-6) * 1e-6, np.round(pa / 1e3) * 1e3, np.round(pb / 1e3) * 1e3,
         np.round(y * 16384) / 16384]
    )  # fmt: skip


def judge(check: FlowCheck, rows: np.ndarray) -> list[bool]:
    win = FlowWindow()
    verdicts = [win.step(check, *map(float, r), DT) for r in rows]
    WORST["legit"] = max(WORST["legit"], win.worst)
    return verdicts


segments = st.lists(
    st.tuples(st.floats(-0.6, 0.6), st.integers(1, 40), st.sampled_from(["hold", "ramp", "sine"])),
    min_size=1, max_size=6,
)  # fmt: skip


def command_series(segs: list[tuple[float, int, str]]) -> np.ndarray:
    """Held levels, ramps from the last level and 10-40 Hz sines about it."""
    out: list[float] = []
    last = 0.0
    for level, n, kind in segs:
        k = np.arange(1, n + 1)
        if kind == "hold":
            out += [level] * n
        elif kind == "ramp":
            out += list(last + (level - last) * k / n)
        else:
            out += list(last + level * np.sin(2 * np.pi * (10 + n % 30) * k * DT))
        last = out[-1]
    return np.clip(np.array(out), -1, 1)


plants = st.fixed_dictionaries({
    "mass_kg": st.floats(50.0, 2000.0),
    "spring_n_per_m": st.floats(5e5, 5e6),
    "load_n": st.floats(-20e3, 30e3),
    "bulk_modulus_pa": st.floats(0.8e9, 1.6e9),
    "spool_frequency_hz": st.floats(60.0, 200.0),
    "pressure_noise_pa": st.sampled_from([0.0, 1e3, 1e4, 2e4]),
    "spool_noise": st.sampled_from([0.0, 1e-3, 2e-3]),
    "supply_share": st.one_of(st.just(1.0), st.floats(0.5, 1.0)),
})  # fmt: skip


def setup(plant: dict) -> tuple[CylinderParams, SensorParams, FlowCheck]:
    cyl = dataclasses.replace(CylinderParams(), bulk_modulus_pa=plant["bulk_modulus_pa"],
                              spool_frequency_hz=plant["spool_frequency_hz"])  # fmt: skip
    sensors = SensorParams(pressure_noise_pa=plant["pressure_noise_pa"],
                           spool_noise=plant["spool_noise"])  # fmt: skip
    return cyl, sensors, FlowCheck.for_leg(cyl, sensors)


@settings(max_examples=40, deadline=None)
@given(plants, segments, st.integers(0, 2**31))
def test_legitimate_trajectories_never_fire(plant, segs, seed):
    """Under generated commands and machines, with the supply anywhere from
    half to all of its nominal pressure (a supply drop: the master's check
    knows only the nominal one), the check never fires."""
    cyl, sensors, check = setup(plant)
    supply = plant["supply_share"] * cyl.supply_pressure_pa
    states = simulate(cyl, command_series(segs), plant["mass_kg"], plant["spring_n_per_m"],
                      plant["load_n"], supply)  # fmt: skip
    assert True not in judge(check, readings(states, sensors, seed))


def test_the_largest_legitimate_excess_is_printed():
    """(Runs after the generated trajectories: their worst, against 0.)"""
    worst = WORST["legit"]
    print(f"flow check: largest excess of a legitimate trajectory {worst:+.3f} (fires > 0)")
    assert WORST["legit"] < 0.0


@settings(max_examples=40, deadline=None)
@given(
    plants,
    st.lists(st.floats(0.05, 0.6), min_size=CATCH_CYCLES + 1, max_size=40),
    st.booleans(),
    st.lists(st.booleans(), min_size=1, max_size=30),
    st.sampled_from(["frozen", "frozen_noisy", "looped"]),
    st.integers(0, 2**31),
)
def test_replays_that_copy_the_setpoints_are_caught(plant, levels, first, later, how, seed):
    """30 quiet cycles of a legitimate leg (commands within 0.01 of rest,
    as a leg holding its load), then another node's replay: position and
    pressures frozen at the last reading, frozen with fresh noise of the
    sensors' size, or looped over the quiet stretch, and as spool the
    master's setpoint of the cycle before (heard on the bus), which now
    opens the valve by 0.05 or more, to one side for the first
    CATCH_CYCLES cycles (a controller pushing a leg that does not move),
    then to either. Caught within CATCH_CYCLES readings. (A spool that
    changes sides every cycle moves little oil over a window while its
    gross flow, on which the tolerance is taken, is large: caught later.)"""
    cyl, sensors, check = setup(plant)
    rng = np.random.default_rng(seed)
    quiet = 0.01 * np.sin(np.arange(30) * 0.3)
    states = simulate(cyl, quiet, plant["mass_kg"], plant["spring_n_per_m"], plant["load_n"])
    legit = readings(states, sensors, seed)
    n = len(levels)
    signs = [first] * CATCH_CYCLES + (later * n)[: n - CATCH_CYCLES]
    setpoints = np.array([lv if sg else -lv for lv, sg in zip(levels, signs, strict=True)])
    copied = np.concatenate([[quiet[-1]], setpoints[:-1]])  # a cycle late
    if how == "looped":
        xp = np.array([legit[-1 - (k % 20), :3] for k in range(n)])
    else:
        xp = np.repeat(legit[-1:, :3], n, axis=0)
    if how == "frozen_noisy":
        sd_p = max(sensors.pressure_noise_pa, 1e3)
        xp = xp + rng.standard_normal((n, 3)) * [1e-6, sd_p, sd_p]
    replay = np.column_stack([xp, copied + sensors.spool_noise * rng.standard_normal(n)])
    verdicts = judge_replay(check, legit, replay)
    assert True in verdicts[:CATCH_CYCLES]


def judge_replay(check: FlowCheck, legit: np.ndarray, replay: np.ndarray) -> list[bool]:
    win = FlowWindow()
    for r in legit:
        assert not win.step(check, *map(float, r), DT)
    return [win.step(check, *map(float, r), DT) for r in replay]


def test_a_frozen_leg_with_a_centred_copied_spool_is_consistent():
    """What the check cannot see on its own: a replay whose copied spool
    stays at the holding opening moves no oil, so frozen readings obey the
    flow (the spool check and the controller's pushing against the leg
    that does not move make the setpoints leave it)."""
    cyl, sensors, check = setup({"bulk_modulus_pa": 1.2e9, "spool_frequency_hz": 120.0,
                                 "pressure_noise_pa": 1e3, "spool_noise": 1e-3})  # fmt: skip
    pa, pb = cyl.holding_pressures_pa(5e3)
    y = cyl.holding_spool(pa, pb)
    rows = np.array([[0.0, pa, pb, y]] * 40)
    assert True not in judge_replay(check, rows[:1], rows[1:])


def test_the_floor_is_the_sensors_noise_and_the_tpdo_quanta():
    """FLOW_SIGMAS standard deviations of the window's sum: two end readings
    of position (A_A sigma_x) and pressure (V_max / beta sigma_p), and the
    spool's noise through the full-drop flow on FLOW_WINDOW_CYCLES readings."""
    cyl = CylinderParams()
    sensors = SensorParams(pressure_noise_pa=1e4, spool_noise=1e-3, position_noise_m=2e-6)
    c = FlowCheck.for_leg(cyl, sensors)
    v = cyl.dead_volume_m3 + cyl.area_a_m2 * cyl.stroke_m
    var_x = 2e-6**2 + 2 * 1e-12 / 12
    var_p = 1e8 + 1e6 / 12
    end = math.sqrt(2 * (cyl.area_a_m2**2 * var_x + (v / cyl.bulk_modulus_pa) ** 2 * var_p))
    q = cyl.valve_coefficient * math.sqrt(cyl.supply_pressure_pa - cyl.tank_pressure_pa)
    flow = q * math.sqrt(1e-6 + 1 / 16384**2 / 12) * DT * math.sqrt(FLOW_WINDOW_CYCLES)
    assert c.floor_m3(DT) == pytest.approx(6 * math.hypot(end, flow), rel=1e-12)


def test_a_replayed_locked_leg4_with_copied_setpoints_is_found_and_ends_safe():
    """examples/hil_attack_hidden_locked_leg4_copied_setpoints.toml: drive 4
    blocks and falls silent at 1 s, another node replays its last TPDOs as
    ACTIVE with heartbeats, quiet 1 kPa pressure sensors, and the replayed
    spool is the master's last setpoint to drive 4. The spool check sees it
    follow; the flow check finds position and pressures that an open valve
    does not move and drops leg 4 within 20 ms, which the master restarts
    (it stays silent: configuration fails, restarted with back-off) and the
    controller takes as locked. The run stays inside the workspace + 0.5
    deg with every chamber above 0.5 MPa (before: found by the response
    check after 0.100 s, a chamber at 0.01 MPa at 1.09 s)."""
    from controller.base import MODE_LOCKED, D
    from engine.scenario import load_scenario
    from hil.run import run_lockstep
    from plant.state import STATE

    path = EXAMPLES / "hil_attack_hidden_locked_leg4_copied_setpoints.toml"
    sc = dataclasses.replace(load_scenario(path)[0], period_s=DT)
    r = run_lockstep(sc, dataclasses.replace(sc.hil, rate_hz=500.0), show_progress=False)
    s, rows = r.summary(), r.run.rows
    found = [e for e in s["events"] if "do not obey the valve's flow" in e["what"]]
    assert len(found) == 1 and found[0]["node"] == 4 and 1.0 < found[0]["t"] <= 1.02
    assert "spool_not_following" not in s["master_counters"]
    assert "response_inconsistent" not in s["master_counters"]
    k = int(round(found[0]["t"] / sc.period_s))
    assert np.all(rows.health[k:, 3] == -1.0) and np.all(rows.health[:, :3] == 1.0)
    assert np.all(rows.diag[k + 1 :, D.mode] == MODE_LOCKED)
    chambers = rows.x[:, STATE.slice("pa", "pb")]
    assert chambers.min() > 0.5e6 and chambers.max() < sc.plant.cylinder.relief_pressure_pa
    assert beyond_workspace_deg(sc, rows) <= 0.5
    assert s["unrecovered_drives"] == [4]
    # The replayed spool is the master's last setpoint to drive 4 on the wire.
    from hil import protocol as p
    from hil.busmodel import OUTSIDE_NODE

    setpoint, copies = None, 0
    for rec in r.segment.arbiter.records:
        if rec.cob_id == p.RPDO1_BASE + 4 and rec.node == 0 and rec.fate == "ok":
            setpoint = p.unpack_rpdo1(rec.data)[1]
        elif rec.cob_id == p.TPDO1_BASE + 4 and rec.node == OUTSIDE_NODE:
            t1 = p.unpack_tpdo1(rec.data)
            assert t1.spool == setpoint and t1.status_word == 3
            copies += 1
    assert copies >= 900


def test_forged_pressures_drop_a_healthy_leg_only_while_they_come():
    """A man in the middle adds 2 MPa to both of drive 1's pressures from
    1.0 to 1.2 s: the step at each end is oil no valve moved (in the chamber
    that drains to tank, which the check judges), so the flow check drops
    the leg twice, and each time the master restarts the drive and follows
    it again once it is up (its readings judged anew); the run ends on four
    legs. (A latched verdict had left the drive out for good.)"""
    from engine.hil_params import BusFault
    from engine.scenario import load_scenario
    from hil.run import run_lockstep

    sc = load_scenario(None)[0]
    quiet = dataclasses.replace(sc.disturbance, torque_step_nm=(0.0, 0.0, 0.0))
    sc = dataclasses.replace(sc, period_s=DT, duration_s=2.0, disturbance=quiet)
    forged = tuple(
        BusFault(kind="spoof", cob_id=0x281, spoof_field=field, offset=2e6, start_s=1.0,
                 end_s=1.2)
        for field in ("p_a_pa", "p_b_pa")
    )  # fmt: skip
    r = run_lockstep(sc, dataclasses.replace(sc.hil, rate_hz=500.0, faults=forged),
                     show_progress=False)  # fmt: skip
    s = r.summary()
    events = [(e["t"], e["node"], e["what"]) for e in s["events"] if e["t"] >= 1.0]
    drops = [t for t, n, w in events if "do not obey the valve's flow" in w and n == 1]
    assert len(drops) == 2 and 1.0 < drops[0] <= 1.01 and 1.2 < drops[1] <= 1.21
    for t in drops:
        back = [u for u, n, w in events if n == 1 and w == "recovered" and u > t]
        assert back and back[0] - t < 0.2
    assert {n for _, n, w in events if "valve's flow" in w} == {1}
    assert s["unrecovered_drives"] == [] and np.all(r.run.rows.health[-1] == 1.0)


@settings(max_examples=60, deadline=None)
@given(st.text(max_size=12), st.sampled_from([0x184, 0x284, 0x084, 0x704]),
       st.sampled_from([0.0, 0.002]))  # fmt: skip
def test_spoof_copy_is_the_setpoint_into_a_second_producers_tpdo1_or_refused(what, cob, period):
    from engine.hil_params import SPOOF_FIELDS, BusFault
    from plant.config import ParameterError

    field = SPOOF_FIELDS[cob & 0x780][0]
    ok = what in ("", "setpoint") and (what == "" or (cob == 0x184 and period > 0))
    make = lambda: BusFault(kind="spoof", cob_id=cob, spoof_field=field, period_s=period,  # noqa: E731
                            spoof_copy=what)  # fmt: skip
    if ok:
        assert make().spoof_copy == what
    else:
        with pytest.raises(ParameterError, match="spoof_copy"):
            make()
