"""Latency is a property of the loop: a scenario's direct and lockstep HIL
runs have the same loop, so they differ only by what the CAN frames round."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.base import REFERENCE
from engine.closed_loop import DirectLink, run_closed_loop
from engine.hil_params import HilParams
from engine.scenario import Scenario, load_scenario
from hil import protocol as p
from hil.run import run_lockstep, with_rate
from plant.config import ParameterError
from plant.model import Plant
from plant.sensors import MEAS
from plant.state import STATE


class PdoRoundingLink(DirectLink):
    """The direct link with every reading and command passed through the
    CAN frames' encodings (hil.protocol): what a lockstep run's values go
    through, and nothing of its timing."""

    def read(self, x, k, t, meas_out, health_out):
        super().read(x, k, t, meas_out, health_out)
        for i in range(4):
            t1 = p.unpack_tpdo1(p.pack_tpdo1(0, meas_out[MEAS.x + i], meas_out[MEAS.spool + i]))
            t2 = p.unpack_tpdo2(p.pack_tpdo2(meas_out[MEAS.pa + i], meas_out[MEAS.pb + i]))
            meas_out[MEAS.x + i], meas_out[MEAS.spool + i] = t1.position_m, t1.spool
            meas_out[MEAS.pa + i], meas_out[MEAS.pb + i] = t2.p_a_pa, t2.p_b_pa

    def write(self, u_cmd, t, valve_out, bypass_out, hold_out):
        counts = [p.RPDO1.unpack(p.pack_rpdo1(0, float(u)))[1] for u in u_cmd]
        super().write(
            np.array([p.decode_spool(c) for c in counts]), t, valve_out, bypass_out, hold_out
        )


def errors(rows):
    return rows.x[:, STATE.slice("q")] - rows.ref[:, REFERENCE.slice("q")]


@pytest.fixture(scope="module")
def default_at_bus_rate() -> Scenario:
    """The default scenario (its torque step and its one cycle of
    computation delay included) at the CAN loop's rate, as hvsc hil runs it."""
    return with_rate(load_scenario(None)[0], HilParams().rate_hz)


@pytest.mark.slow
def test_default_scenario_direct_and_lockstep_runs_have_the_same_loop(default_at_bus_rate):
    sc = default_at_bus_rate
    assert sc.computation_delay  # the default carries the CAN loop's latency
    can = run_lockstep(sc, HilParams(), show_progress=False).run.rows
    rounded = run_closed_loop(
        sc, link=PdoRoundingLink(Plant(sc.plant), sc, sc.n_cycles), show_progress=False
    ).rows
    direct = run_closed_loop(sc, show_progress=False).rows
    # The bus's timing adds nothing to the loop the scenario has: the drives
    # sample at SYNC and apply the previous setpoint there, as the direct loop
    # samples at t_k and applies the command it held a cycle. With the
    # frames' rounding reproduced, the two runs are the same to the bit.
    for name in ("x", "meas", "u", "health", "diag"):
        np.testing.assert_array_equal(getattr(can, name), getattr(rounded, name), err_msg=name)
    # So all that parts a HIL run from `hvsc run` of the same scenario is the
    # effect of that rounding (1 kPa, 1/16384 spool) on the loop (README,
    # "Loop latency", quotes it); the loop latency is the same.
    assert np.array_equal(can.health, direct.health)
    assert not np.array_equal(errors(can), errors(direct))


def test_a_scenario_without_the_bus_latency_is_refused_before_start_up(default_at_bus_rate):
    sc = dataclasses.replace(default_at_bus_rate, duration_s=0.05, computation_delay=False)
    with pytest.raises(ParameterError, match="computation_delay.*next SYNC"):
        run_lockstep(sc, HilParams(), show_progress=False)


def test_a_sensor_latency_is_refused_over_can_before_start_up(default_at_bus_rate):
    # The drives sample at SYNC; the master's checks of the readings against
    # its setpoints assume fresh ones (with two periods of latency, tried, it
    # rejected some readings and held the last), so the loop would not be
    # the direct link's: refused, not run differently.
    sc = default_at_bus_rate
    sensors = dataclasses.replace(sc.plant.sensors, latency_s=2 * sc.period_s)
    sc = dataclasses.replace(
        sc, duration_s=0.05, plant=dataclasses.replace(sc.plant, sensors=sensors)
    )
    with pytest.raises(ParameterError, match="latency_s"):
        run_lockstep(sc, HilParams(), show_progress=False)


def test_hvsc_hil_refuses_it_in_one_line_exit_2(tmp_path, capsys):
    from hvsc.cli import main

    scen = tmp_path / "no_delay.toml"
    scen.write_text("duration_s = 0.05\ncomputation_delay = false\n")
    assert main(["hil", str(scen), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "computation_delay" in err[0]


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    mode=st.sampled_from(["realtime", "lockstep"]),
    period_ms=st.sampled_from([0.5, 1.0, 2.0, 5.0]),
    data=st.data(),
)
def test_hvsc_hil_refuses_a_sensor_latency_in_either_mode_before_start_up(
    tmp_path_factory, capsys, mode, period_ms, data
):
    """Any latency the strict loader takes (whole periods of the file's
    period, up to its 0.1 s range), with or without --rate: one line naming
    the field and the value, exit 2, and not even the output folder made
    (so no drive thread, process or socket was started either)."""
    from hvsc.cli import main

    n = data.draw(st.integers(1, int(round(100 / period_ms))), label="latency_periods")
    latency_s = n * period_ms * 1e-3
    rate = data.draw(st.sampled_from([[], ["--rate", "250"], ["--rate", "1000"]]), label="rate")
    folder = tmp_path_factory.mktemp("lat")
    scen = folder / "latency.toml"
    scen.write_text(
        f"duration_s = 0.05\nperiod_s = {period_ms * 1e-3!r}\n"
        f"[plant.sensors]\nlatency_s = {latency_s!r}\n"
    )
    out = folder / "out"
    status = main(["hil", str(scen), "--mode", mode, *rate, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1, err
    assert err[0].startswith("hvsc hil: error: plant.sensors.latency_s: ")
    assert f"{latency_s:g} s" in err[0]
    assert not out.exists()


def test_run_realtime_refuses_them_before_its_drive_side_starts(default_at_bus_rate, monkeypatch):
    from hil import realtime

    def no_start_up(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("the drive side was started")

    monkeypatch.setattr(realtime, "DriveSide", no_start_up)
    monkeypatch.setattr(realtime, "_Master", no_start_up)
    sc = dataclasses.replace(default_at_bus_rate, duration_s=0.05)
    sensors = dataclasses.replace(sc.plant.sensors, latency_s=sc.period_s)
    late = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, sensors=sensors))
    with pytest.raises(ParameterError, match="plant.sensors.latency_s"):
        realtime.run_realtime(late, HilParams())
    with pytest.raises(ParameterError, match="computation_delay.*next SYNC"):
        realtime.run_realtime(dataclasses.replace(sc, computation_delay=False), HilParams())
