"""A supply-pressure drop during a run ([supply]): the loader, the plant, the loops."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from engine.closed_loop import run_closed_loop
from engine.scenario import SupplyConfig, load_scenario
from plant.config import ConfigError
from plant.model import C, Plant, S
from plant.numpy_reference import derivatives as numpy_derivatives
from plant.numpy_reference import reference_params
from plant.params import PlantConfig
from plant.state import INPUTS, STATE, U

from .conftest import shortened

FIELDS = ("x", "meas", "diag", "u", "tau_ext", "bypass", "health", "legs")


def test_pressure_at_steps_and_ramps():
    step = SupplyConfig(time_s=5.0, pressure_pa=14e6)
    assert step.pressure_at(4.999, 21e6) == 21e6 and step.pressure_at(5.0, 21e6) == 14e6
    ramp = SupplyConfig(time_s=5.0, pressure_pa=14e6, ramp_s=0.2)
    assert ramp.pressure_at(5.1, 21e6) == pytest.approx(
        17.5e6, rel=1e-10
    )  # half way (t0 less EVENT_TOL_S)
    assert ramp.pressure_at(5.2, 21e6) == 14e6 and ramp.pressure_at(99.0, 21e6) == 14e6
    assert SupplyConfig().pressure_at(99.0, 21e6) == 21e6  # pressure_pa 0: no change


def _plant_at_supply(ps: float) -> Plant:
    cfg = PlantConfig()
    return Plant(
        dataclasses.replace(cfg, cylinder=dataclasses.replace(cfg.cylinder, supply_pressure_pa=ps))
    )


def test_dropped_supply_flow_follows_the_orifice_equation():
    """At rest, p_A = p_B (no cross leakage) and the spool open to A, the
    piston-side pressure rate is proportional to Q_A = K_v ((y + y0) sqrt(p_S -
    p_A) - y0 sqrt(p_A - p_T)) (sqrt with the laminar core of width p_cr,
    docs/model.md: sq(dp) = dp / (dp^2 + p_cr^2)^(1/4)): its ratio at 14 and
    21 MPa is that closed form's."""
    plant = Plant()
    c = plant.config.cylinder
    x = plant.equilibrium(np.zeros(3))
    x[S.w : S.w + 3] = 0.0
    y = 0.5
    x[S.y : S.y + 4] = y
    x[S.yd : S.yd + 4] = 0.0
    pa = 8e6
    x[S.pa : S.pa + 4] = pa
    x[S.pb : S.pb + 4] = pa
    u = INPUTS.pack(valve=[y] * 4, tau=[0.0] * 3, bypass=[0.0] * 4, hold=[0.0] * 4)
    rates = []
    for ps in (21e6, 14e6):
        plant.constants[C.ps] = ps  # the field the loops set each cycle
        rates.append(plant.derivatives(0.0, x, u)[S.pa : S.pa + 4])
    y0, pt, pcr = c.null_leak_opening, c.tank_pressure_pa, c.laminar_drop_pa

    def sq(dp: float) -> float:
        return dp / (dp * dp + pcr * pcr) ** 0.25

    def q_a(ps: float) -> float:
        return (y + y0) * sq(ps - pa) - y0 * sq(pa - pt)

    np.testing.assert_allclose(rates[1] / rates[0], q_a(14e6) / q_a(21e6), rtol=1e-9)
    assert abs(q_a(14e6) / q_a(21e6) - math.sqrt(6 / 13)) < 0.01  # ~ the turbulent law


def test_dropped_supply_matches_the_numpy_reference(rng):
    """The plant with its supply field set to 14 MPa is the independent numpy
    model of a machine built with a 14 MPa supply."""
    plant = Plant()
    plant.constants[C.ps] = 14e6
    params = reference_params(_plant_at_supply(14e6).config)
    for _ in range(10):
        x = plant.equilibrium(np.radians(rng.uniform(-5, 5, 3)))
        x[S.w : S.w + 3] = rng.normal(0, 0.05, 3)
        x[STATE.slice("y", "yd")] = rng.normal(0, 0.3, 8)
        x[STATE.slice("pa", "pb")] += rng.normal(0, 1e6, 8)
        u = np.zeros(INPUTS.size)
        u[U.valve : U.valve + 4] = rng.uniform(-1, 1, 4)
        u[U.tau : U.tau + 3] = rng.normal(0, 500, 3)
        np.testing.assert_allclose(
            plant.derivatives(0, x, u), numpy_derivatives(0, x, u, params), rtol=1e-10, atol=1e-9
        )


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    controller=st.sampled_from(["vsc", "pd", "pid"]),
    time_s=st.floats(0.0, 0.3),
    pressure=st.floats(5e6, 20e6),
    ramp=st.sampled_from([0.0, 0.05, 0.2]),
)
def test_compiled_loop_is_the_python_loop_with_a_supply_drop(
    default_scenario, controller, time_s, pressure, ramp
):
    sc = shortened(
        default_scenario, 0.4, controller=controller,
        supply=SupplyConfig(time_s=time_s, pressure_pa=pressure, ramp_s=ramp),
    )  # fmt: skip
    a = run_closed_loop(sc, show_progress=False, compiled=False)
    b = run_closed_loop(sc, show_progress=False)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a.rows, name), getattr(b.rows, name), err_msg=name)


def test_a_supply_drop_changes_the_run(default_scenario):
    """Not a no-op: the chambers feel the lower supply within the run."""
    sc = shortened(default_scenario, 0.6)
    dropped = dataclasses.replace(sc, supply=SupplyConfig(time_s=0.2, pressure_pa=14e6))
    a = run_closed_loop(sc, show_progress=False).rows.x
    b = run_closed_loop(dropped, show_progress=False).rows.x
    k = int(round(0.2 / sc.period_s))
    np.testing.assert_array_equal(a[: k + 1], b[: k + 1])  # the same until the drop
    assert np.max(np.abs(a[k + 50 :, S.pa :] - b[k + 50 :, S.pa :])) > 1e5  # Pa


BAD = [
    ("pressure_pa", -1.0, "outside"),
    ("pressure_pa", 80e6, "outside"),
    ("pressure_pa", 0.5e6, "1-70 MPa"),
    ("pressure_pa", 25e6, "relief"),  # above the 23 MPa relief setting
    ("time_s", -0.5, "outside"),
    ("time_s", 1e5, "outside"),
    ("ramp_s", -1.0, "outside"),
    ("pressure_pa", "'14 MPa'", ""),
    ("drop_pa", 14e6, "unknown key"),
]


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(BAD), st.floats(1.0, 1.9))
def test_bad_supply_keys_name_the_file_and_field(tmp_path_factory, case, scale):
    key, value, message = case
    if isinstance(value, float):
        value = value * scale if value > 0 else value * scale  # a generated value past the bound
    p = tmp_path_factory.mktemp("s") / "scenario.toml"
    p.write_text(f"[supply]\n{key} = {value}\n")
    with pytest.raises(ConfigError) as info:
        load_scenario(p)
    assert info.value.field.startswith("supply."), info.value
    assert key in info.value.field
    assert message in info.value.message
    assert str(p) in str(info.value) and "\n" not in str(info.value)
