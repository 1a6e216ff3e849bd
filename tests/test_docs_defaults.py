"""Defaults, limits and sizes docs/model.md and README.md quote, checked
against the code they come from (tests/test_docs.py holds the others), so
that changing a default or a layout without its doc fails here.

Each expected text is spelt from the code's value, not copied from the doc.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
MODEL = (ROOT / "docs" / "model.md").read_text()
CAN_FD = (ROOT / "docs" / "can_fd.md").read_text()


def _flat(text: str) -> str:
    return " ".join(text.split())


def _g(v: float) -> str:
    """A number as the docs print it (shortest round trip, no trailing zeros)."""
    return f"{v:g}"


def _e(v: float) -> str:
    """A number in the docs' short exponent form: 1e9, 2e6, 1e-3."""
    mantissa, exponent = f"{v:e}".split("e")
    return f"{float(mantissa):g}e{int(exponent)}"


def _table(text: str, header: str) -> dict[str, str]:
    """The two-column Markdown table under the line ``header``: first cell -> second."""
    block = text.split(header, 1)[1].split("\n\n", 2)[1]
    rows = [line.strip("|").split("|") for line in block.splitlines() if line.startswith("|")]
    return {r[0].strip(): r[1].strip() for r in rows[2:]}


def test_model_md_cylinder_table_is_the_cylinder_defaults() -> None:
    from plant.hydraulics import CylinderParams

    c = CylinderParams()
    mpa = 1e-6
    want = {
        "bore / rod": f"{_g(c.bore_m * 1e3)} mm / {_g(c.rod_m * 1e3)} mm",
        "stroke": f"{_g(c.stroke_m * 1e3)} mm (±{_g(c.stroke_m * 500)} mm about home)",
        "dead volume per chamber with hose": f"{_g(c.dead_volume_m3 * 1e3)} L",
        "bulk modulus β": f"{_g(c.bulk_modulus_pa * 1e-9)} GPa",
        "supply / tank / relief": f"{_g(c.supply_pressure_pa * mpa)} / "
        f"{_g(c.tank_pressure_pa * mpa)} / {_g(c.relief_pressure_pa * mpa)} MPa",
        "vapour pressure": f"{_g(c.vapour_pressure_pa * 1e-3)} kPa",
        "rated flow at rated drop": f"{_g(c.rated_flow_l_per_min)} L/min at "
        f"{_g(c.rated_drop_pa * mpa)} MPa",
        "laminar region p_cr": f"{_g(c.laminar_drop_pa * mpa)} MPa",
        "spool": f"{_g(c.spool_frequency_hz)} Hz, damping {_g(c.spool_damping)}",
        "internal leakage C_in": f"{_g(c.leakage_m3_per_s_pa)} m³/(s Pa)",
        "friction: viscous / Coulomb / Stribeck": f"{_g(c.viscous_n_s_per_m)} N s/m / "
        f"{_g(c.coulomb_n)} N / {_g(c.stribeck_peak_n)} N at "
        f"{_g(c.stribeck_velocity_m_per_s * 1e3)} mm/s",
        "end stops": f"{_e(c.end_stop_stiffness_n_per_m)} N/m, "
        f"{_e(c.end_stop_damping_n_s_per_m)} N s/m",
    }
    table = _table(MODEL, "Defaults (`CylinderParams`)")
    assert {k: table.get(k) for k in want} == want
    assert table["valve null leakage"].startswith(f"{_g(c.null_leakage_l_per_min)} (")
    assert f"typical {_g(c.supply_pressure_pa * 1e-5)} bar industrial servo hydraulics" in MODEL


def test_model_md_payload_sensors_step_and_periods_are_the_defaults() -> None:
    from engine.hil_params import HilParams
    from engine.scenario import load_scenario
    from plant.params import SimulationParams
    from plant.rigid_body import Payload
    from plant.sensors import SensorParams

    p, s, text = Payload(), SensorParams(), _flat(MODEL)
    com = ", ".join(f"{v:.2f}" if v else "0" for v in p.com_m)
    inertia = ", ".join(_g(v) for v in p.inertia_kg_m2[:3])
    assert p.inertia_kg_m2[3:] == (0.0, 0.0, 0.0)  # diagonal, as the doc writes it
    assert f"m = {_g(p.mass_kg)} kg, c^m = ({com}) m, I^m = diag({inertia}) kg m²" in text
    assert f"default {_g(SimulationParams().step_s * 1e3)} ms) resolves the spool" in text
    assert f"position ({_g(s.position_resolution_m * 1e6)} µm resolution)" in text
    assert f"default {_g(s.pressure_noise_pa * 1e-3)} kPa," in text
    assert f"spool position (noise {_e(s.spool_noise)})" in text
    assert f"`latency_s` (default {_g(s.latency_s)}," in text
    period_ms, can_ms = load_scenario(None)[0].period_s * 1e3, 1e3 / HilParams().rate_hz
    assert f"(period T, default {_g(period_ms)} ms; {_g(can_ms)} ms over CAN)" in text
    assert f"step `[simulation] step_s` (default {_e(SimulationParams().step_s)} s)" in (
        _flat(README)
    )


def test_model_md_controller_defaults_are_the_default_scenarios() -> None:
    from controller.vsc import VscGains
    from engine.scenario import load_scenario

    sc = load_scenario(None)[0]
    v, fl, text = sc.vsc, sc.vsc.force_loop, _flat(MODEL)
    assert v == VscGains()  # the scenario's are the dataclass defaults the doc names

    def per_axis(values: tuple[float, ...]) -> str:
        return "/".join(_g(x) for x in values)

    assert len(set(v.lambda_per_s)) == len(set(v.integral_per_s2)) == 1
    assert len(set(v.boundary_layer_rad_s)) == 1
    defaults = (
        f"Defaults Λ = {_g(v.lambda_per_s[0])} 1/s, Λ_I = {_g(v.integral_per_s2[0])} 1/s², "
        f"K = {per_axis(v.switching_nm)} N m, Φ = {_g(v.boundary_layer_rad_s[0])} rad/s"
    )
    assert defaults in text
    assert f"K_d = {per_axis(v.damping_nm_s)} N m s/rad, f_c = {_g(v.derivative_cutoff_hz)} Hz" in (
        text
    )
    assert v.observer_cutoff_hz == 0.0 and "off by default): a disturbance" in text
    assert f"internal preload (default {_g(fl.preload_n * 1e-3)} kN)" in text
    assert f"({_g(fl.gain_per_kn)} per kN)" in text
    assert f"(`friction_feedforward`, default {_g(fl.friction_feedforward)}:" in text
    assert f"(`feedforward_reference`, default {_g(fl.feedforward_reference)})" in text
    delay = sc.fault.diagnosis_delay_s
    assert f"(default {_g(delay * 1e3)} ms: the status word in the drive's next TPDO" in text


def test_model_md_singular_values_at_home_are_the_jacobians() -> None:
    """numpy's SVD of the home Jacobian, not plant.indices' own closed form."""
    from plant.geometry import Geometry
    from plant.kinematics import jacobian

    sv = np.linalg.svd(jacobian(Geometry(), np.zeros(3)), compute_uv=False)
    quoted = re.search(r"At home the singular values of J are ([0-9., ]+) m and\s+Q = ([0-9.]+)",
                       MODEL)  # fmt: skip
    assert quoted is not None
    values = [float(x) for x in quoted.group(1).replace(" ", "").strip(",").split(",")]
    np.testing.assert_allclose(values, sv, atol=5e-6)  # printed to 5 decimals
    assert float(quoted.group(2)) == pytest.approx(np.prod(sv), abs=5e-7)


def test_model_md_can_timing_and_frame_bits_are_the_protocols() -> None:
    from engine.hil_params import HilParams
    from hil import protocol as p

    text, rate = _flat(MODEL), HilParams().rate_hz
    assert f"NMT state, every {p.HEARTBEAT_MS} ms (0x1017)" in text
    assert f"setpoint watchdog (0x2000, {p.SETPOINT_TIMEOUT_MS} ms)" in text
    assert (
        f"(0x1016.1, node 0x{p.MASTER_NODE_ID:X}, {p.MASTER_HEARTBEAT_TIMEOUT_MS} ms; it sends "
        f"one every {p.MASTER_HEARTBEAT_MS} ms)"
    ) in text
    assert f"per node every {p.AUDIT_HEARTBEATS * p.HEARTBEAT_MS} ms" in text
    assert f"its watchdog puts it in HOLD within {p.SETPOINT_TIMEOUT_MS} ms" in text
    assert f"spool setpoint 0x6300.1 ({p.SPOOL_FULL_SCALE} = 100 %)" in MODEL
    # the bit-length formula the doc writes, for every classic length
    for n in range(9):
        assert p.frame_bits(n) == 8 * n + 47 + (34 + 8 * n - 1) // 4
    assert "8n + 47 + ⌊(34 + 8n − 1)/4⌋ bits" in text
    frames = p.cycle_frames()
    bits = sum(p.frame_bits(size) for _, _, size in frames)
    load = 100 * p.configured_bus_load(rate)
    assert (
        f"one cycle ({len(frames)} frames) takes {bits} bit times, so {_g(rate)} Hz loads the "
        f"bus to {load:.1f} % with heartbeats and audit and 1 kHz does not fit"
    ) in text
    assert p.configured_bus_load(1000.0) > 1.0


def test_readme_state_table_and_input_size_are_the_plants_layouts() -> None:
    from plant.state import INPUTS, STATE

    table = _table(README, "array the caller owns (layout `plant.state.STATE`):")
    slices = [tuple(int(v) for v in k.split(":")) for k in table]
    assert slices == [(o, o + n) for o, n in zip(STATE.offsets, STATE.sizes, strict=True)]
    assert f"the state is a plain ({STATE.size},)" in README
    assert f"`control.StateSpace` ({STATE.size} states, the {INPUTS.size} plant inputs" in README
    assert f"Inputs ({INPUTS.size},): four valve commands" in README
    assert [INPUTS.sizes[INPUTS.names.index(n)] for n in ("valve", "tau", "bypass", "hold")] == [
        4,
        3,
        4,
        4,
    ]  # fmt: skip  (four valve commands, the torque, four bypasses, four holding valves)


def test_readme_over_pressure_trip_and_stuck_readings_are_the_drives() -> None:
    from hil.drive import OVER_PRESSURE_SHARE, over_pressure_limit_pa
    from hil.plausibility import FROZEN_CYCLES, FROZEN_NOISE_FLOOR_PA
    from plant.hydraulics import CylinderParams

    text = _flat(README)
    share = {0.25: "1/4", 0.5: "half", 0.75: "3/4"}[OVER_PRESSURE_SHARE]
    limit = over_pressure_limit_pa(CylinderParams()) * 1e-6
    assert (
        f"The over-pressure trip sits {share} of the way from supply to relief pressure "
        f"({_g(limit)} MPa by default)"
    ) in text
    assert f"readings repeat bit for bit for {FROZEN_CYCLES} cycles" in text
    floor_kpa = _g(FROZEN_NOISE_FLOOR_PA * 1e-3)
    assert f"below the frozen-readings check's {floor_kpa} kPa" in text
    assert f"for sensors quieter than {floor_kpa} kPa" in _flat(CAN_FD)


def test_check_valve_cracking_pressure_is_the_cylinders() -> None:
    from plant.hydraulics import CylinderParams

    crack, r = CylinderParams().check_cracking_pa, CylinderParams.RANGES["check_cracking_pa"]
    assert f"`[cylinder] check_cracking_pa`, {_g(crack * 1e-6)} MPa;" in _flat(README)
    assert (
        f"`[cylinder] check_cracking_pa`, default {_g(crack * 1e-6)} MPa, "
        f"range {_g(r.lo * 1e-6)}–{_g(r.hi * 1e-6)} MPa)"
    ) in _flat(MODEL)


def test_can_fd_md_frame_times_and_loads_are_the_protocols() -> None:
    """docs/can_fd.md's arithmetic, from hil.protocol's frame model and the
    defaults ([hil] bitrate and data_bitrate)."""
    from engine.hil_params import HilParams
    from hil import protocol as p

    text, h = _flat((ROOT / "docs" / "can_fd.md").read_text()), HilParams()
    us = 1e6
    assert f"arbitration at `bitrate` ({_g(h.bitrate / 1e6)} Mbit/s)" in text
    assert f"(default {_g(h.data_bitrate / 1e6)} Mbit/s, 1-8 Mbit/s" in text

    def frame_us(n: int) -> float:
        return p.fd_frame_time_s(n, False, h.bitrate, h.data_bitrate, True) * us

    nominal = p.fd_frame_bits(16)[0]
    assert nominal == p.fd_frame_bits(64)[0]  # "whatever its length"
    assert f"rate: {nominal} bits, {_g(nominal / h.bitrate * us)} us at 1 Mbit/s" in text
    setpoints, tpdo = p.SETPOINTS_FD.size, p.TPDO_FD.size
    for n in (tpdo, setpoints):
        bits = p.fd_frame_bits(n)
        assert f"{n} bytes: {bits[0]} + {bits[1]}" in text
        assert f"{frame_us(n):.1f} us" in text
    sync = p.frame_bits(0) / h.bitrate * us
    frames = (sync, frame_us(setpoints), p.FD_NODES * frame_us(tpdo))
    one_frame = f"{_g(sync)} + {frame_us(setpoints):.1f} + {p.FD_NODES} x {frame_us(tpdo):.1f}"
    assert f"makes it {one_frame} = {sum(frames):.0f} us" in text
    load = 100 * p.configured_bus_load(1000.0, h.bitrate, fd=True, data_bitrate=h.data_bitrate)
    assert f"**{load:.1f} %** at 1 kHz" in text
    per_drive = sync + p.FD_NODES * (frame_us(8) + frame_us(tpdo))
    assert f"({_g(8)} bytes with counter and CRC, {frame_us(8):.1f} us each)" in text
    assert f"= {per_drive:.0f} us," in text


def test_threat_model_md_reactions_are_the_masters() -> None:
    from hil import protocol as p
    from hil.fault_report import CONTRADICTED_FAULT_CYCLES
    from hil.plausibility import FROZEN_CYCLES, RESPONSE_WINDOW_S, RESPONSE_WINDOWS
    from hil.recovery import FAULT_RESET_FIRST_S, RESTART_BACKOFF_MAX_S, RESTART_BACKOFF_MIN_S
    from plant.sensors import SensorParams

    text = _flat((ROOT / "docs" / "threat_model.md").read_text())
    back_off = f"{_g(RESTART_BACKOFF_MIN_S * 1e3)} ms … {_g(RESTART_BACKOFF_MAX_S)} s"
    assert f"with a growing back-off ({back_off}) instead of a cap" in text
    assert f"contradicts for {CONTRADICTED_FAULT_CYCLES} cycles" in text
    reset = (
        f"{_g(FAULT_RESET_FIRST_S * 1e3)} ms after the confirmation and then after doubling "
        f"intervals up to {_g(RESTART_BACKOFF_MAX_S)} s"
    )
    assert reset in text
    window = f"each chamber's commanded volume over {_g(RESPONSE_WINDOW_S * 1e3)} ms"
    assert window in text and RESPONSE_WINDOWS == 2 and "after two windows" in text
    noise = SensorParams().pressure_noise_pa
    assert f"readings bit-identical for {FROZEN_CYCLES} cycles: a drive's noisy sensors " in text
    assert f"({_g(noise * 1e-3)} kPa pressure noise, ten TPDO counts)" in text
    assert noise / 1e3 == 10  # ten counts of the TPDO's 1 kPa
    load = p.configured_bus_load(500.0)
    assert f"the 500 Hz cycle already uses {100 * load:.0f} % of 1 Mbit/s" in text
    # two more bytes in each of the four TPDO2s
    wider = load + 4 * 500 * (p.frame_bits(6) - p.frame_bits(4)) / 1e6
    assert f"TPDO2 from 4 to 6 bytes puts the 500 Hz cycle at {100 * wider:.1f} % of 1 Mbit/s" in (
        text
    )


def test_architecture_md_vector_sizes_are_the_layouts() -> None:
    from plant.sensors import MEASUREMENTS
    from plant.state import STATE

    text = _flat((ROOT / "docs" / "architecture.md").read_text())
    assert MEASUREMENTS.names == ("x", "pa", "pb", "spool")
    assert f"the measurement vector ({MEASUREMENTS.size}: positions, p_A, p_B, spool)" in text
    assert STATE.names == ("q", "w", "y", "yd", "pa", "pb")
    assert f"plant state x ({STATE.size}: q, ω, spool y and ẏ, p_A, p_B)" in text


def test_readme_describes_the_default_scenario_it_runs() -> None:
    """`make run`'s paragraph and the controllers' defaults, from the embedded
    default scenario (engine/data/default_scenario.toml) and the dataclasses."""
    from engine.hil_params import HilParams
    from engine.scenario import load_scenario

    sc, text = load_scenario(None)[0], _flat(README)
    ref, dist = sc.reference, sc.disturbance
    axis = "XYZ"[int(np.flatnonzero(dist.torque_step_nm)[0])]
    assert (
        ref.kind == "sine" and sc.controller == "vsc" and np.count_nonzero(dist.torque_step_nm) == 1
    )
    heavier = 100 * (sc.plant.payload.mass_kg / sc.nominal.payload.mass_kg - 1)
    paragraph = (
        f"{_g(sc.duration_s)} s of roll, pitch and yaw sines "
        f"({', '.join(_g(a) for a in ref.amplitude_deg)} deg at "
        f"{', '.join(_g(f) for f in ref.frequency_hz)} Hz after a {_g(ref.ramp_s)} s smooth start) "
        f"under the variable-structure controller, with the real payload {heavier:.0f} % heavier "
        f"than the controller's nominal one and a {_g(max(dist.torque_step_nm))} N m torque step "
        f"about {axis} at {_g(dist.torque_step_time_s)} s"
    )
    assert paragraph in text
    assert f"true payload ({_g(sc.plant.payload.mass_kg)} kg," in text
    assert f"(`ramp_s = {_g(ref.ramp_s)}`, the default)" in text
    assert f"they declare their period (default {_g(sc.period_s * 1e3)} ms)" in text
    (lam,), (lam_i,) = set(sc.vsc.lambda_per_s), set(sc.vsc.integral_per_s2)
    # e'' + Lambda e' + Lambda_I e = 0: damping Lambda / (2 sqrt(Lambda_I)).
    damping = lam / (2.0 * np.sqrt(lam_i))
    assert f"(Lambda = {_g(lam)}, Lambda_I = {_g(lam_i)} by default: the motion on the " \
        f"surface has damping {damping:.2f};" in text  # fmt: skip
    assert f"the wall clock at `--rate` (default {_g(HilParams().rate_hz)} Hz)" in text


def test_the_parity_threshold_and_the_smallest_offset_it_sees_are_the_quoted() -> None:
    """The residual of a leg-i sensor error d is |n_i| d, n the unit left null
    vector of J (numpy's SVD at home): the smallest offset the 0.5 mm threshold
    catches on legs 1-3 is threshold / |n_i|; leg 4 has no component."""
    from engine.hil_params import HilParams
    from plant.geometry import Geometry
    from plant.kinematics import jacobian

    n = np.linalg.svd(jacobian(Geometry(), np.zeros(3)).T)[2][-1]
    assert abs(n[3]) < 1e-12 and np.allclose(np.abs(n[:3]), np.abs(n[0]))
    threshold_mm = HilParams().consistency_threshold_m * 1e3
    smallest_mm = threshold_mm / abs(n[0])
    assert f"({smallest_mm:.2f} mm crosses the {_g(threshold_mm)} mm threshold)" in _flat(MODEL)
    assert f"(FK residual > {_g(threshold_mm)} mm for 2 cycles): offsets ≥ {smallest_mm:.2f} mm " \
        "at home" in README  # fmt: skip


def test_model_md_yaw_stiffness_of_a_common_tension_is_the_geometrys() -> None:
    """Legs 1-3 in tension T: the yaw moment's slope -d(J^T f)_yaw/dphi per kN,
    by a central difference of the Jacobian (not the controller's own law)."""
    from controller.allocation import FLOAT_TENSION_N
    from plant.geometry import Geometry
    from plant.kinematics import jacobian

    def yaw_moment(phi: float, tension_n: float) -> float:
        f = -tension_n * np.array([1.0, 1.0, 1.0, 0.0])  # positive f pushes: tension < 0
        return float((jacobian(Geometry(), np.array([0.0, 0.0, phi])).T @ f)[2])

    h = 1e-6
    per_kn = -(yaw_moment(h, 1e3) - yaw_moment(-h, 1e3)) / (2 * h)
    text = _flat(MODEL)
    assert f"restoring yaw moment as the platform yaws (+{per_kn:.0f} N m/rad per kN;" in text
    at_t = per_kn * FLOAT_TENSION_N / 1e6
    assert f"(T = {_g(FLOAT_TENSION_N / 1e3)} kN: +{at_t:.1f} kN m/rad)" in text


def test_model_md_structure_switching_constants_are_the_controllers() -> None:
    from controller import allocation as a
    from controller import structure as s

    text = _flat(MODEL)
    assert f"keeps a small weight ({_e(s.PASSIVE_SENSOR_WEIGHT)}) in the forward kinematics" in text
    assert f"(T ≥ |q̇_d| / {_g(s.HOLD_RETURN_ACC_RAD_S2)} rad/s²)" in text
    assert f"blend in from the held (measured) forces over {_g(s.REJOIN_S)} s" in text
    assert f"below {_g(a.LOCKED_MIN_FORCE_N / 1e3)} kN of compression" in text
    assert f"(by at most {_g(a.LOCKED_PRELOAD_SHIFT_N / 1e3)} kN, within" in text
    slew = a.LOCKED_SHIFT_SLEW_N_PER_S
    per_cycle = f"{_g(slew * 0.002)} N a cycle at 500 Hz"
    assert f"moves at most {_g(slew / 1e3)} kN/s (`LOCKED_SHIFT_SLEW_N_PER_S`, {per_cycle})" in text
    window = f"{_g(s.RETURN_MIN_S)}-{_g(s.RETURN_MAX_S)} s"
    assert f"T = |c|∞ / {_g(s.RETURN_RATE_RAD_S)} rad/s within {window}" in text


def test_readme_force_arrow_scale_is_the_scenes() -> None:
    from engine.scene import FORCE_ARROW_M_PER_KN

    text = _flat(README)
    scale = f"{_g(FORCE_ARROW_M_PER_KN * 1e3)} mm per kN (`engine.scene.FORCE_ARROW_M_PER_KN`"
    assert f"beyond the platform joint, pointing the way F pushes the joint, {scale}" in text


def test_readme_governor_and_flow_warning_are_the_controllers() -> None:
    from controller.governor import GovernorConfig
    from engine.envelope import FLOW_HEADROOM

    g, text = GovernorConfig(), _flat(README)
    assert f"less than {_g(FLOW_HEADROOM)} times the flow the reference needs" in text
    assert f"dt_ref/dt = s in [{_g(g.min_scale)}, 1]" in text
    window = f"over the next {_g(g.preview_s)} s"
    assert f"{_g(g.flow_headroom)} times the flow its reference velocity needs {window}" in text
    bounds = f"|ṡ| ≤ {_g(g.max_rate_per_s)} /s and |s̈| ≤ {_g(g.max_accel_per_s2)} /s²"
    assert bounds in text
    assert f"it returns to 1 with a {_g(g.release_s)} s time constant" in text


def test_readme_bus_load_warning_and_master_limits_are_the_hils() -> None:
    import inspect

    from hil import recovery
    from hil.link import CanDriveLink
    from hil.run import LOAD_WARNING

    text = _flat(README)
    assert f"warns above {_g(LOAD_WARNING * 100)} %" in text
    miss = inspect.signature(CanDriveLink).parameters["miss_limit"].default
    row = f"| TPDOs missing {miss} cycles / stale heartbeat | {miss} cycles / 1.5 heartbeat"
    assert row in text
    lo, hi = recovery.RESTART_BACKOFF_MIN_S, recovery.RESTART_BACKOFF_MAX_S
    assert f"a doubling back-off ({_g(lo * 1e3)} ms-{_g(hi)} s)" in text


def _usage_lines() -> dict[str, str]:
    """The README's command-line block: command -> its usage (continuation
    lines joined; "" the line of hvsc's own flags)."""
    block = README.split("## Command line", 1)[1].split("\n\n    hvsc --help\n", 1)[1]
    block = block.split("\n\n", 1)[0]
    usage: dict[str, str] = {}
    last = ""
    for line in block.splitlines():
        words = line.split()
        if words[0] == "hvsc":
            last = words[1] if words[1].isalpha() else ""  # "": hvsc's own flags
            last += f" {words[2]}" if last == "fmu" else ""
            usage[last] = line
        else:
            usage[last] += " " + line.strip()
    return usage


def test_readme_command_line_block_has_every_flag_of_every_command() -> None:
    """Each command's usage line in the README names exactly the long flags
    its argparse parser has (hvsc.cli), no more and no fewer."""
    import argparse
    import re

    from hvsc.cli import build_parser

    def flags(parser: argparse.ArgumentParser) -> set[str]:
        return {o for a in parser._actions for o in a.option_strings if o.startswith("--")} - {
            "--help"
        }

    top = build_parser()
    commands: dict[str, argparse.ArgumentParser] = {"": top}
    for action in top._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                nested = [a for a in sub._actions if isinstance(a, argparse._SubParsersAction)]
                for n in nested:
                    commands.update({f"{name} {k}": v for k, v in n.choices.items()})
                if not nested:
                    commands[name] = sub
    usage = _usage_lines()
    assert set(usage) == set(commands)
    for name, parser in commands.items():
        assert set(re.findall(r"--[a-z][a-z-]*", usage[name])) == flags(parser), name


def test_readme_fault_kinds_and_plots_are_the_codes() -> None:
    import typing

    from engine.hil_params import FaultKind
    from hvsc.run_plots import RUN_PLOTS

    assert f"# {' | '.join(typing.get_args(FaultKind))}\n" in README
    names = ", ".join(n.replace("_", " ") for n in RUN_PLOTS)
    assert f"and PNG plots ({names})." in _flat(README)


def test_readme_package_table_names_every_module() -> None:
    """Each module and sub-package of the five packages is named in its
    package's row of the README's table (`name`, or `*_cmd` for the commands)."""
    import fnmatch
    import re

    for package in ("plant", "controller", "engine", "hil", "hvsc"):
        row = next(line for line in README.splitlines() if line.startswith(f"| `{package}/` |"))
        named = set(re.findall(r"`([a-z0-9_*]+)/?`", row))
        folder = ROOT / package
        modules = {p.stem for p in folder.glob("*.py") if not p.stem.startswith("__")}
        modules |= {p.name for p in folder.iterdir() if p.is_dir() and p.name != "__pycache__"}
        missing = [m for m in sorted(modules) if not any(fnmatch.fnmatch(m, n) for n in named)]
        assert not missing, (package, missing)


def test_readme_fail_safes_pid_loop_and_mutant_count_are_the_codes() -> None:
    import importlib.util
    import sys

    from controller.baselines import PidGains
    from engine.scenario import DEFAULT_FAIL_SAFE

    text = _flat(README)
    floats = [leg for leg, kind in sorted(DEFAULT_FAIL_SAFE.items()) if kind == "float"]
    blocks = [leg for leg, kind in sorted(DEFAULT_FAIL_SAFE.items()) if kind == "block"]
    assert (floats, blocks) == ([1, 2, 3], [4])  # the README's wording below names them so
    assert "each drive's configured one: legs 1-3 float, leg 4 blocks" in text
    pid = PidGains()
    assert f"from {_g(pid.internal_force_n / 1e3)} kN is" in text
    assert f"with the loop at {_g(pid.internal_force_gain_per_kn)}/kN" in text
    spec = importlib.util.spec_from_file_location("mutants", ROOT / "tools" / "mutants.py")
    assert spec is not None and spec.loader is not None
    mutants = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mutants  # its dataclasses look their module up
    try:
        spec.loader.exec_module(mutants)
    finally:
        del sys.modules[spec.name]
    assert f"make mutants # {len(mutants.MUTANTS)} deliberate mutations" in text


def test_readme_live_view_and_scene_rates_are_the_codes() -> None:
    from engine.scene import SCENE_RATE_HZ
    from hvsc.live import FAST_BLOCKS, FAST_CPU_BUDGET, LIVE_GAINS

    text = _flat(README)
    assert f"The 3D scene (engine/scene.py) rides along at {_g(SCENE_RATE_HZ)} Hz" in text
    assert f"the loop runs in blocks of one {_g(SCENE_RATE_HZ)} Hz interval" in text
    block_ms = FAST_BLOCKS / SCENE_RATE_HZ * 1e3
    assert f"as possible in {_g(block_ms)} ms blocks" in text
    assert f"stays within {_g(FAST_CPU_BUDGET * 100)} % of the loop's own" in text
    assert "Foxglove parameters " + " and ".join(f"`vsc.{g}`" for g in LIVE_GAINS) in text


def test_readme_emcy_codes_and_heartbeats_are_the_protocols() -> None:
    from hil import protocol as p

    codes = (
        f"0x{p.EMCY_OVER_PRESSURE:04X} over-pressure, 0x{p.EMCY_END_STOP:04X} end stop, "
        f"0x{p.EMCY_SETPOINT_TIMEOUT:04X} setpoint timeout, 0x{p.EMCY_HEARTBEAT:04X} master "
        f"heartbeat lost, 0x{p.EMCY_SECOND_PRODUCER:04X} second setpoint producer"
    )
    heartbeats = (
        f"every 0x1017 ms ({p.HEARTBEAT_MS} ms as configured); the master's "
        f"0x{0x700 + p.MASTER_NODE_ID:03X} every {p.MASTER_HEARTBEAT_MS} ms"
    )
    assert f"| EMCY | 0x080+n | 8 | {codes} |" in README
    assert f"| heartbeat | 0x700+n | 1 | NMT state, {heartbeats} |" in README
