"""The closed loop: plant, drive link, sampled controller, zero-order hold.

Per control cycle k at t_k = k T:

1. the link reads the drives: sensor readings of the plant state at t_k
   (at t_k - ``[plant.sensors] latency_s`` with a sensor latency; the
   direct link only) and each drive's health (a faulted or lost drive reads 0);
2. the controller computes four valve commands (timed on the wall clock);
3. the link delivers them; with ``computation_delay`` (the default: the
   CAN loop's latency) one cycle late: the loop holds them a cycle over the
   direct link, a CAN link's RPDOs act from the next SYNC by themselves;
   a faulted drive ignores commands and goes to its fail-safe (float:
   bypass open, or block: spool centred);
4. the plant integrates over [t_k, t_k + T] with the commands and the
   external torque held;
5. the row of cycle k (state and reference at t_k, what the controller saw
   and did) is logged; every ``flush_every_cycles`` rows go to the MCAP file.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from controller import governor as gov
from controller.allocation import allocate
from controller.base import N_DIAG, N_MEAS, REF, CompiledController, SampledController
from controller.baselines import JointPidController, TaskPdController
from controller.nominal import M, NominalModel
from controller.reference import build_reference, check_inside_workspace
from controller.vsc import VariableStructureController
from engine.compiled_loop import controller_kind, pack_events, run_cycles
from engine.mcap_log import LogBlock
from engine.progress import progress_bar
from engine.scenario import Scenario
from engine.signals import STOP
from plant.config import ParameterError
from plant.kinematics import jacobian_rates, rate_map, rotation_matrix
from plant.model import N_INPUTS, C, Plant, S, SimulationError, chamber_pressures
from plant.rigid_body import gravity_torque
from plant.sensors import N_MEASUREMENTS, N_NOISE
from plant.state import INPUTS, LEGS, STATE, U
from plant.types import F64


def make_controller(scenario: Scenario, kind: str | None = None) -> SampledController:
    """The controller a scenario asks for, on its nominal model.

    ``kind`` "vsc", "pd", "pid", or ``fmu:PATH[,MAPPING]``: a co-simulation
    FMU (controller.fmu) with an optional mapping file of variable names.
    """
    kind = kind or scenario.controller
    if kind.startswith("fmu:"):
        from controller.fmu import FmuController

        path, _, mapping = kind[4:].partition(",")
        return FmuController(path, scenario.period_s, mapping or None)
    if kind == "vsc":
        model = NominalModel.from_config(scenario.nominal, scenario.vsc.force_loop.force_margin)
        return VariableStructureController(model, scenario.vsc, scenario.period_s)
    if kind == "pd":
        model = NominalModel.from_config(scenario.nominal, scenario.pd.force_loop.force_margin)
        return TaskPdController(model, scenario.pd, scenario.period_s)
    if kind == "pid":
        return JointPidController(
            NominalModel.from_config(scenario.nominal), scenario.pid, scenario.period_s
        )
    raise ValueError(f"unknown controller {kind!r} (choose vsc, pid or pd)")


class RunLog(Protocol):
    """Where rows go: engine.mcap_log.RunLogWriter or engine.log_process.BackgroundRunLog."""

    def write_block(
        self, block: LogBlock, extra: list[tuple[str, float, dict[str, Any]]] | None = None
    ) -> None: ...

    def add_channel(self, topic: str, schema: dict[str, Any]) -> Any: ...


class LiveHook(Protocol):
    """A live view of the run (hvsc.live): called between blocks of cycles."""

    def block_end(self, k: int) -> int:
        """The cycle the block that starts at cycle ``k`` ends before (> k):
        the view decides its blocks (short ones lag less)."""
        ...

    def after_block(self, rows: LogBlock, a: int, b: int, control: LiveControl) -> None:
        """Rows a .. b-1 are done: publish them, pace, apply pending changes."""
        ...

    def take_events(self, t_end: float) -> list[tuple[str, float, dict[str, Any]]]:
        """Event messages (topic, t, message) of changes made before ``t_end``."""
        ...


EVENTS_TOPIC = "/live/events"
EVENTS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "live.events",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "simulation time the change took effect, s"},
        "kind": {"type": "string", "description": "parameter, drive_fault, torque_step, nmt"},
        "detail": {"type": "string", "description": "what changed, as JSON"},
        "source": {"type": "string", "description": "who asked (the live client)"},
    },
    "required": ["t", "kind", "detail", "source"],
}


class LiveControl:
    """What a live view may change in a running loop, between two blocks:
    gains the controller declares safe to change live, a drive fault and a
    torque step from now on. Each method applies the change to the arrays the
    loop (compiled or Python) reads, and returns a one-line error or None."""

    def __init__(self, ctl: SampledController, scenario: Scenario, events: F64 | None,
                 drive: DriveLink, torque: list[F64]) -> None:  # fmt: skip
        self.ctl, self.scenario, self.events, self.drive = ctl, scenario, events, drive
        self._torque = torque  # [tau (3,) N m, t_on s] the Python loop reads
        self.t = 0.0
        """Simulation time of the next cycle (s): when a change takes effect."""

    def set_gains(self, name: str, value: Any) -> str | None:
        """Replace one field of the controller's gains (checked by its strict
        dataclass: a value outside its range is refused)."""
        from plant.config import ParameterError

        gains = getattr(self.ctl, "gains", None)
        if gains is None or not hasattr(self.ctl, "pack_gains"):
            return f"controller {self.ctl.name} has no live gains"
        try:
            new = replace(gains, **{name: type(getattr(gains, name))(value)})
        except ParameterError as exc:
            return f"{name}: {exc.message}"
        except (TypeError, ValueError) as exc:
            return f"{name}: {exc}"
        ctl: Any = self.ctl  # a CompiledController: its packed gains are what the loop reads
        ctl.gains = new
        ctl._gains[:] = ctl.pack_gains()
        return None

    def drive_fault(self, leg: int, fail_safe: str) -> str | None:
        """Drive ``leg`` (1-4) fails from now on to ``fail_safe`` (float, block)."""
        from engine.compiled_loop import EV
        from engine.scenario import FaultConfig

        if not (isinstance(leg, int) and 1 <= leg <= 4) or fail_safe not in ("float", "block"):
            return "drive_fault: leg 1-4 and fail_safe float or block"
        delay_s = self.scenario.fault.diagnosis_delay_s  # learnt as a scenario fault is
        hold = self.scenario.fault.load_holding  # the drives' build
        fault = FaultConfig(leg=leg, time_s=self.t, valve=fail_safe, diagnosis_delay_s=delay_s,  # type: ignore[arg-type,unused-ignore]
                            load_holding=hold)  # fmt: skip
        if not isinstance(self.drive, DirectLink):
            # Over CAN (hil.lockstep): the drive faults, the master learns it on the bus.
            on_bus = getattr(self.drive, "live_drive_fault", None)
            if on_bus is None:
                return "drive_fault: not over this link"
            error: str | None = on_bus(leg, fail_safe, self.t)
            return error
        self.drive.fault = fault
        if self.events is not None:
            self.events[EV.fault_leg], self.events[EV.fault_t] = leg, self.t - 1e-9
            self.events[EV.fault_float] = 1.0 if fail_safe == "float" else 0.0
            self.events[EV.fault_hold] = 1.0 if fail_safe == "block" and hold else 0.0
            self.events[EV.diag_t] = self.t + delay_s - 1e-9
        return None

    def nmt(self, command: int, node: int) -> str | None:
        """An NMT command (CiA 301 command specifier) to ``node`` (0: all) at
        the next cycle; over CAN only: the link sends it (``live_nmt``)."""
        send = getattr(self.drive, "live_nmt", None)
        if send is None:
            return "nmt: only over CAN (hvsc hil)"
        error: str | None = send(command, node, self.t)
        return error

    def torque_step(self, tau_nm: list[float]) -> str | None:
        """The external torque (fixed frame, N m, 3) from now on."""
        from engine.compiled_loop import EV

        tau = np.asarray(tau_nm, dtype=float)
        if tau.shape != (3,) or not np.all(np.isfinite(tau)) or np.abs(tau).max() > 1e6:
            return "torque_step: tau_nm must be 3 finite values within 1e6 N m"
        self._torque[0][:] = tau
        self._torque[1][0] = self.t
        if self.events is not None:
            self.events[EV.dist_t] = self.t - 1e-9
            self.events[EV.dist_tau : EV.dist_tau + 3] = tau
        return None


class DriveLink(Protocol):
    """How the controller reaches the drives: directly, or over CAN (hil/).

    ``command_delay_cycles``: the cycles a command waits in the link before
    the valves get it (a CAN loop: 1, the RPDO acts from the next SYNC). The
    loop adds only what the scenario's ``computation_delay`` asks beyond it,
    so a run has the same loop latency over every link.
    """

    command_delay_cycles: int

    def read(self, x: F64, k: int, t: float, meas_out: F64, health_out: F64) -> None:
        """Readings (16,) and health (4,) of the drives at cycle k."""
        ...

    def write(self, u_cmd: F64, t: float, valve_out: F64, bypass_out: F64, hold_out: F64) -> None:
        """Valve commands, bypass openings and load-holding valve states (1:
        closed) the plant receives for this cycle."""
        ...


class DirectLink:
    """The controller wired straight to the drives (no bus), with the
    scenario's drive fault."""

    command_delay_cycles = 0

    def __init__(self, plant: Plant, scenario: Scenario, n_cycles: int) -> None:
        self.plant = plant
        self.fault = scenario.fault
        self.noise = plant.sensor_noise(scenario.seed, n_cycles)
        self.latency = scenario.latency_cycles
        #: the last latency + 1 samples (slot k mod size: sample k), see sample_into
        self.history = np.zeros((self.latency + 1, N_MEASUREMENTS))

    def _faulted(self, t: float) -> int:
        return self.fault.failed_leg(t) - 1

    def read(self, x: F64, k: int, t: float, meas_out: F64, health_out: F64) -> None:
        self.plant.measure_into(x, self.noise[k], self.history[k % self.history.shape[0]])
        meas_out[:] = self.history[max(k - self.latency, 0) % self.history.shape[0]]
        health_out[:] = 1.0
        j = self.fault.diagnosed_leg(t) - 1  # known after the diagnosis delay
        if j >= 0:  # the drive reports its fail-safe: a blocked cylinder is a rigid link
            health_out[j] = -1.0 if self.fault.fail_safe() == "block" else 0.0

    def write(self, u_cmd: F64, t: float, valve_out: F64, bypass_out: F64, hold_out: F64) -> None:
        valve_out[:] = u_cmd
        bypass_out[:] = 0.0
        hold_out[:] = 0.0
        j = self._faulted(t)
        if j >= 0:
            valve_out[j] = 0.0
            block = self.fault.fail_safe() == "block"
            bypass_out[j] = 0.0 if block else 1.0
            hold_out[j] = 1.0 if block and self.fault.load_holding else 0.0


@dataclass
class RunResult:
    """Every cycle's row; see :class:`engine.mcap_log.LogBlock` for the fields (the
    chamber pressures in ``x`` are pressures: a void's at the vapour pressure)."""

    rows: LogBlock
    controller: str

    @property
    def cycle_time_us(self) -> F64:
        return self.rows.cycle_time_us


def reference_samples(scenario: Scenario, base_dir: str | None = None) -> tuple[F64, F64]:
    """Controller sample times (N,) and the reference rows (N, 9) of a scenario."""
    from pathlib import Path

    ref = build_reference(scenario.reference, scenario.plant.workspace, Path(base_dir or "."))
    t: F64 = np.arange(scenario.n_cycles, dtype=np.float64) * scenario.period_s
    q, qd, qdd = ref.evaluate(t)
    check_inside_workspace(q, scenario.plant.workspace, "scenario")
    return t, np.hstack([q, qd, qdd])


def start_pose(scenario: Scenario, ref: F64) -> F64:
    """The true pose (3,) rad at t = 0: ``initial_pose_deg`` if the scenario
    sets one, else the first row of the reference ``ref`` (N, 9)."""
    if scenario.initial_pose_deg is not None:  # off the reference: a bumpless start
        return np.radians(np.asarray(scenario.initial_pose_deg, dtype=float))
    return np.array(ref[0, REF.q : REF.q + 3], dtype=float)


def start_controller(ctl: SampledController, scenario: Scenario, ref: F64) -> F64:
    """The controller's state at t = 0: started from the start pose, and, off
    the reference, joining it smoothly (every loop starts it so)."""
    q0 = start_pose(scenario, ref)
    state = ctl.initial_state(q0)
    if scenario.initial_pose_deg is not None and isinstance(ctl, CompiledController):
        ctl.join_reference(state, q0 - ref[0, REF.q : REF.q + 3])
    return state


def initial_state(plant: Plant, controller: SampledController, q0: F64) -> F64:
    """The plant at rest at the first reference pose, with the leg forces the
    controller's allocation asks for there (gravity and internal preload), so
    the run does not start with a force transient. Controllers without an
    allocation (the PID) start from the minimum-norm holding forces."""
    force_loop = getattr(getattr(controller, "gains", None), "force_loop", None)
    model = getattr(controller, "model", None)
    if force_loop is None or model is None:
        return plant.equilibrium(q0)
    tau_g = gravity_torque(plant.config.payload, rotation_matrix(q0))
    f, _, _, _ = allocate(
        jacobian_rates(plant.config.geometry, q0),
        -rate_map(q0).T @ tau_g,
        model.constants[M.fmin : M.fmin + 4],
        model.constants[M.fmax : M.fmax + 4],
        force_loop.preload_n,
    )
    return plant.equilibrium(q0, f)


def run_closed_loop(
    scenario: Scenario,
    controller: SampledController | None = None,
    *,
    log: RunLog | None = None,
    link: DriveLink | None = None,
    base_dir: str | None = None,
    show_progress: bool = True,
    compiled: bool = True,
    x0: F64 | None = None,
    live: LiveHook | None = None,
) -> RunResult:
    """Run one scenario; returns every cycle's row and logs them if ``log`` is given.

    With the direct link and a compiled controller the cycles run in one
    compiled kernel (engine.compiled_loop, the same result to the bit);
    ``compiled=False`` forces the Python loop (the reference it is checked
    against). ``x0`` replaces the initial plant state of :func:`initial_state`.
    ``live`` (hvsc.live) runs the cycles in its short blocks and is called
    after each; the log still gets the same blocks of rows.
    """
    ctl = controller or make_controller(scenario)
    plant = Plant(scenario.plant)
    n = scenario.n_cycles
    t, ref = reference_samples(scenario, base_dir)
    drive = link or DirectLink(plant, scenario, n)
    q0 = start_pose(scenario, ref)
    x = initial_state(plant, ctl, q0) if x0 is None else np.array(x0, dtype=float)
    state = start_controller(ctl, scenario, ref)

    # Zeros, not np.empty: a run that fails logs the failing cycle's row,
    # and no part of a logged row may be whatever the memory held before.
    rows = LogBlock(
        t=t,
        x=np.zeros((n, STATE.size)),
        ref=ref,
        meas=np.zeros((n, N_MEASUREMENTS)),
        diag=np.zeros((n, N_DIAG)),
        u=np.zeros((n, 4)),
        tau_ext=np.zeros((n, 3)),
        bypass=np.zeros((n, 4)),
        health=np.zeros((n, 4)),
        legs=np.zeros((n, LEGS.size)),
        cycle_time_us=np.zeros(n),
        governor=np.zeros((n, gov.GOVERNOR_ROW.size)),
    )
    governed = governor_args(scenario, ref)
    u_cmd = np.zeros(4)
    u_prev = np.zeros(4)
    u_in = np.zeros(N_INPUTS)
    meas = np.empty(N_MEASUREMENTS)
    health = np.ones(4)
    diag = np.zeros(N_DIAG)
    # Warm-up on throwaway copies: the first call loads the compiled kernel,
    # which would otherwise show up as the run's slowest controller cycle.
    plant.measure_into(x, np.zeros(N_NOISE), meas)  # not through the link: no side effects
    if isinstance(ctl, CompiledController):  # (an FMU's step is not free of side effects)
        ctl.step(state.copy(), meas[:N_MEAS], ref[0], health.copy(), u_cmd, diag)
    u_cmd[:] = 0.0
    buffers = u_cmd, u_prev, u_in, meas, health, diag
    kind = controller_kind(ctl) if link is None and compiled else -1
    torque = [np.zeros(3), np.array([np.inf])]  # a live torque step: tau, from t
    events = pack_events(scenario) if kind >= 0 else None
    if events is not None:
        blocks = _compiled_blocks(
            plant, ctl, kind, state, scenario, drive, t, x, ref, rows, buffers, events, governed
        )
    else:
        blocks = _python_blocks(
            plant, ctl, state, scenario, drive, t, x, ref, rows, buffers, torque, governed
        )
    pvap = plant.config.cylinder.vapour_pressure_pa
    flush = scenario.log.flush_every_cycles if log is not None else max(1000, n // 100)
    step = flush
    control = LiveControl(ctl, scenario, events, drive, torque) if live is not None else None
    if live is not None and log is not None:
        log.add_channel(EVENTS_TOPIC, EVENTS_SCHEMA)
    last = logged = 0
    bar = progress_bar(n, desc=f"run {ctl.name}") if show_progress else None

    def write_log(a: int, z: int) -> None:
        if log is None or z <= a:
            return
        extra = live.take_events(t[z - 1] + 0.5 * scenario.period_s) if live else []
        if extra:
            log.write_block(_slice(rows, a, z), extra)
        else:
            log.write_block(_slice(rows, a, z))

    if live is not None and control is not None:
        live.after_block(rows, 0, 0, control)  # changes asked for before the start apply at t = 0
    try:
        while last < n:
            if STOP.requested:
                STOP.check()
            end = min(n, last + step if live is None else max(last + 1, live.block_end(last)))
            try:
                blocks(last, end)
            except SimulationError as exc:
                # The rows up to the diverged cycle (its row too, unless it
                # is the block's first), then the error.
                _log_pressures(rows, last, exc.cycle + 1, pvap)
                write_log(logged, exc.cycle + 1 if exc.cycle > last else last)
                logged = n
                raise
            _log_pressures(rows, last, end, pvap)
            if live is not None and control is not None:
                control.t = float(t[end]) if end < n else float(t[-1] + scenario.period_s)
                live.after_block(rows, last, end, control)
            if end - logged >= flush or end == n:
                write_log(logged, end)
                logged = end
            if bar is not None:
                bar.update(end - last)
            last = end
    finally:
        if bar is not None:
            bar.close()
        if controller is None:
            ctl.close()
    return RunResult(rows, ctl.name)


def load_kernels(scenario: Scenario, kind: str | None = None, base_dir: str | None = None) -> None:
    """Compile (or load from numba's cache) every kernel the Python loop of
    this scenario calls, on a throwaway ten-cycle run through the direct link.

    A run over a real bus calls it before it opens its sockets: a first
    compile takes seconds (minutes on an emulated CPU), and frames other
    nodes send meanwhile would fill the sockets' receive queues.
    """
    if kind is not None and kind.startswith("fmu:"):
        kind = None  # an FMU is not numba's to compile: load the plant's kernels only
    short = replace(scenario, duration_s=10 * scenario.period_s)
    run_closed_loop(short, make_controller(short, kind), base_dir=base_dir, show_progress=False,
                    compiled=False)  # fmt: skip


Buffers = tuple[F64, F64, F64, F64, F64, F64]
GovernorArgs = tuple[F64, F64, F64, F64, F64]


def governor_args(scenario: Scenario, ref: F64) -> GovernorArgs:
    """What controller.governor.governor_cycle reads besides the cycle's
    measurements: (state, constants, the original reference (N, 9), the
    preview tables (N, 4) twice). ``ref`` stays the
    log's reference: each cycle writes the governed row into it. Disabled:
    empty tables (the loop passes the rows through)."""
    cfg = scenario.governor
    p = gov.pack_params(cfg, scenario.nominal.cylinder, scenario.period_s)
    if not cfg.enabled:
        empty = np.zeros((1, 4))
        return gov.initial_state(), p, ref[:1].copy(), empty, empty
    preview = int(round(cfg.preview_s / scenario.period_s))
    vplus, vminus = gov.preview_tables(scenario.nominal.geometry, ref, preview)
    return gov.initial_state(), p, ref.copy(), vplus, vminus


def _python_blocks(
    plant: Plant,
    ctl: SampledController,
    state: F64,
    scenario: Scenario,
    drive: DriveLink,
    t: F64,
    x: F64,
    ref: F64,
    rows: LogBlock,
    buffers: Buffers,
    torque: list[F64],
    governed: GovernorArgs,
) -> Callable[[int, int], None]:
    """Cycles k0 .. k1-1 through the link, one Python call per component;
    ``torque`` = [tau (3,), from t (1,)]: a live torque step replaces the
    scenario's disturbance from that time."""
    u_cmd, u_prev, u_in, meas, health, diag = buffers
    valve, bypass, hold = u_in[U.valve : U.valve + 4], u_in[U.bypass : U.bypass + 4], u_in[U.hold :]
    steps = scenario.steps_per_cycle
    dist = scenario.disturbance
    supply, ps0 = scenario.supply, scenario.plant.cylinder.supply_pressure_pa
    added_delay = loop_delay_added(scenario, getattr(drive, "command_delay_cycles", 0))
    step_ctl = ctl.step
    perf = time.perf_counter_ns
    g_state, g_par, g_ref, g_up, g_down = governed
    governing = g_par[gov.GP.on] != 0.0
    g_rows = rows.governor
    assert g_rows is not None

    def blocks(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            try:
                cycle(k)
            except SimulationError as exc:
                exc.cycle = k
                log_row(k)  # the failing cycle's row is logged: what it had got to
                raise

    def log_row(k: int) -> None:
        """Row k from the cycle's buffers. A cycle that failed in its step
        (a controller FMU's error) leaves in them its own reading, and the
        commands, diagnostics and torque of the cycle before (a failed step
        sends no commands)."""
        rows.meas[k] = meas
        rows.diag[k] = diag
        rows.u[k] = valve
        rows.bypass[k] = bypass
        rows.health[k] = health
        rows.tau_ext[k] = u_in[INPUTS.slice("tau")]

    def cycle(k: int) -> None:
        tk = t[k]
        rows.x[k] = x
        plant.leg_motion_into(x, rows.legs[k])
        drive.read(x, k, tk, meas, health)
        if governing:
            gov.governor_cycle(g_state, g_par, g_ref, g_up, g_down, meas, health, ref[k], g_rows[k])
        else:
            g_rows[k, gov.GR.scale], g_rows[k, gov.GR.t_ref] = 1.0, tk
        c0 = perf()
        step_ctl(state, meas[:N_MEAS], ref[k], health, u_cmd, diag)
        rows.cycle_time_us[k] = (perf() - c0) * 1e-3
        if added_delay:
            drive.write(u_prev, tk, valve, bypass, hold)
            u_prev[:] = u_cmd
        else:
            drive.write(u_cmd, tk, valve, bypass, hold)
        u_in[INPUTS.slice("tau")] = torque[0] if tk >= torque[1][0] else dist.torque_nm(tk)
        log_row(k)
        if supply.pressure_pa:  # a drop scheduled: as engine.compiled_loop
            plant.constants[C.ps] = supply.pressure_at(tk, ps0)
        plant.advance_in_place(x, u_in, steps, tk)

    return blocks


def loop_delay_added(scenario: Scenario, link_delay_cycles: int) -> int:
    """Cycles of command delay the loop adds to a link's own
    (``command_delay_cycles``) so that the loop has the scenario's
    (``computation_delay``: one cycle); a scenario asking for less than the
    link has cannot be run over it."""
    added = int(scenario.computation_delay) - link_delay_cycles
    if added < 0:
        raise ParameterError(
            "computation_delay",
            f"false, but this link applies each command {link_delay_cycles} cycle(s) late "
            "(over CAN a setpoint acts from the next SYNC): set computation_delay = true "
            "(the default), so that direct and HIL runs of the scenario have the same loop "
            "latency",
        )
    return added


def _compiled_blocks(
    plant: Plant,
    ctl: SampledController,
    kind: int,
    state: F64,
    scenario: Scenario,
    drive: DriveLink,
    t: F64,
    x: F64,
    ref: F64,
    rows: LogBlock,
    buffers: Buffers,
    events: F64,
    governed: GovernorArgs,
) -> Callable[[int, int], None]:
    """Cycles k0 .. k1-1 in one compiled kernel (engine.compiled_loop); a
    live view may change ``events`` (a fault, a torque step) between blocks."""
    assert isinstance(ctl, CompiledController) and isinstance(drive, DirectLink)
    plant_args = plant.kernel_args(scenario.steps_per_cycle)
    ctl_args = (kind, state, *ctl.kernel_args())
    row_args = (
        rows.x, rows.meas, rows.diag, rows.u, rows.tau_ext, rows.bypass, rows.health, rows.legs,
        rows.cycle_time_us, rows.governor,
    )  # fmt: skip

    def blocks(k0: int, k1: int) -> None:
        k, bad, step = run_cycles(
            k0, k1, t, x, plant_args, ctl_args, events, drive.noise, drive.history, ref,
            *buffers, row_args, governed,
        )  # fmt: skip
        if bad >= 0:
            try:
                plant._raise(bad, t[k] + step * plant.step_s, x)
            except SimulationError as exc:
                exc.cycle = k
                raise

    return blocks


def _log_pressures(rows: LogBlock, a: int, z: int, vapour_pressure_pa: float) -> None:
    """Rows a .. z-1 log the chambers' pressures, not their pressure states:
    a chamber with a vapour void is at the vapour pressure (plant.model)."""
    x = rows.x[a:z]
    x[:, S.pa : S.pb + 4] = chamber_pressures(x, vapour_pressure_pa)


def _slice(b: LogBlock, a: int, z: int) -> LogBlock:
    return LogBlock(**{k: v[a:z] for k, v in vars(b).items()})
