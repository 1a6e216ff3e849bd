"""Generated hostile inputs for the loaders: every one ends in a ConfigError
that names the file (and the field, where there is one), or in a scenario
that is physically sane. Never another exception, never a hang."""

from __future__ import annotations

import math
import os
import string
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.reference import CsvTrajectory
from engine.scenario import load_scenario
from hvsc.parameter_docs import all_parameter_classes, document
from plant.config import ConfigError
from plant.params import load_plant_config

SETTINGS = settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

# Keys that exist, with the kinds of values TOML can carry.
SCENARIO_KEYS = {
    "": ["duration_s", "seed", "controller", "period_s", "computation_delay"],
    "reference": ["kind", "amplitude_deg", "frequency_hz", "phase_deg", "offset_deg", "ramp_s",
                  "path", "header"],
    "plant.payload": ["mass_kg", "com_m", "inertia_kg_m2"],
    "plant.cylinder": ["bore_m", "rod_m", "stroke_m", "bulk_modulus_pa", "supply_pressure_pa",
                       "relief_pressure_pa", "spool_frequency_hz", "rated_flow_l_per_min"],
    "plant.sensors": ["position_resolution_m", "pressure_noise_pa", "spool_noise"],
    "plant.simulation": ["step_s", "seed"],
    "plant.workspace": ["psi_deg", "theta_deg", "phi_deg"],
    "vsc": ["lambda_per_s", "switching_nm", "boundary_layer_rad_s", "derivative_cutoff_hz"],
    "vsc.force_loop": ["gain_per_kn", "preload_n", "force_margin"],
    "disturbance": ["torque_step_time_s", "torque_step_nm"],
    "fault": ["leg", "time_s", "valve"],
    "hil": ["rate_hz", "bitrate", "tx_queue_frames"],
    "log": ["chunk_size_bytes", "flush_every_cycles"],
}  # fmt: skip

numbers = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.sampled_from([0.0, -1.0, 1e-300, 1e308, -1e308, 1e-9, 1e9, 5e-324]),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
)
toml_values = st.one_of(
    numbers,
    st.booleans(),
    st.text(string.printable, max_size=12),
    st.lists(numbers, max_size=7),
    st.lists(st.text(max_size=3), max_size=3),
)


def toml_literal(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else "nan"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(toml_literal(x) for x in v) + "]"
    raise TypeError(v)


@st.composite
def scenario_texts(draw: st.DrawFn) -> str:
    lines: list[str] = []
    for table in draw(st.lists(st.sampled_from(sorted(SCENARIO_KEYS)), max_size=4, unique=True)):
        if table:
            lines.append(f"[{table}]")
        keys = draw(st.lists(st.sampled_from(SCENARIO_KEYS[table] + ["typo_key"]), max_size=3,
                             unique=True))  # fmt: skip
        for k in keys:
            lines.append(f"{k} = {toml_literal(draw(toml_values))}")
    return "\n".join(lines) + "\n"


def assert_clean_error(exc: ConfigError, path: Path) -> None:
    text = str(exc)
    assert str(path) in text and "\n" not in text and "Traceback" not in text


@SETTINGS
@given(text=scenario_texts())
def test_generated_scenarios_load_sane_or_fail_naming_the_field(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text(text)
    try:
        sc, _ = load_scenario(path)
    except ConfigError as exc:
        assert_clean_error(exc, path)
        assert exc.field or "TOML" in exc.message or "table" in exc.message
        return
    # Accepted: physically sane by construction of the ranges.
    assert 10 <= sc.n_cycles and 1e-4 <= sc.period_s <= 0.02
    c = sc.plant.cylinder
    assert 1e6 <= c.supply_pressure_pa < c.relief_pressure_pa and c.rod_m < c.bore_m
    assert all(0 <= f <= 20 for f in sc.reference.frequency_hz)


@SETTINGS
@given(data=st.binary(max_size=300))
def test_arbitrary_bytes_as_a_scenario_fail_cleanly(tmp_path, data):
    path = tmp_path / "s.toml"
    path.write_bytes(data)
    try:
        load_scenario(path)
    except ConfigError as exc:
        assert_clean_error(exc, path)


@SETTINGS
@given(
    rows=st.lists(
        st.lists(st.one_of(numbers.map(str), st.text(string.printable, max_size=6)), max_size=6),
        max_size=8,
    ),
    header=st.booleans(),
)
def test_generated_csv_trajectories_load_sane_or_name_line_and_column(tmp_path, rows, header):
    path = tmp_path / "t.csv"
    path.write_text("\n".join(",".join(r) for r in rows))
    try:
        traj = CsvTrajectory.load(path, header=header)
    except ConfigError as exc:
        assert_clean_error(exc, path)
        return
    assert len(traj.times_s) >= 2 and (traj.times_s[1:] > traj.times_s[:-1]).all()


def test_deeply_nested_toml_is_a_clean_error(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ConfigError, match="nested too deeply|invalid TOML") as info:
        load_scenario(path)
    assert_clean_error(info.value, path)


def test_invalid_utf8_names_the_offset(tmp_path):
    path = tmp_path / "s.toml"
    path.write_bytes(b"duration_s = 2.0\n# caf\xe9\n")
    with pytest.raises(ConfigError, match="not UTF-8 text .*0xE9 at offset 22"):
        load_scenario(path)


@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "folder", "nul", "missing", "huge"])
def test_files_that_are_not_regular_text_are_refused_without_reading(tmp_path, kind):
    path: str | Path
    if kind == "fifo":
        path = tmp_path / "fifo.toml"
        os.mkfifo(path)  # opening it for reading would block forever
    elif kind == "dev_zero":
        path = Path("/dev/zero")
    elif kind == "folder":
        path = tmp_path
    elif kind == "nul":
        path = str(tmp_path / "a\0b.toml")
    elif kind == "missing":
        path = tmp_path / "none.toml"
    else:
        path = tmp_path / "big.toml"
        with open(path, "wb") as fh:
            fh.truncate(65 * 2**20)  # sparse: 65 MiB of zeros, nothing written
    for loader in (load_scenario, load_plant_config, lambda p: CsvTrajectory.load(p)):
        with pytest.raises(ConfigError) as info:
            loader(path)
        assert "\n" not in str(info.value)


def test_the_parameter_range_page_is_current():
    page = Path(__file__).resolve().parents[2] / "docs" / "parameters.md"
    assert page.read_text() == document()
    assert len(all_parameter_classes()) == 19
