"""The closed loop: plant, drive link, sampled controller, zero-order hold.

Per control cycle k at t_k = k T:

1. the link reads the drives: sensor readings of the plant state at t_k
   (at t_k - ``[plant.sensors] latency_s`` with a sensor latency; the
   direct link only) and each drive's health (a faulted or lost drive reads 0);
2. the controller computes four valve commands (timed on the wall clock);
3. the link delivers them (optionally one cycle late: computation delay);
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
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from controller.allocation import allocate
from controller.base import N_DIAG, CompiledController, SampledController
from controller.baselines import JointPidController, TaskPdController
from controller.nominal import M_FMAX, M_FMIN, NominalModel
from controller.reference import build_reference, check_inside_workspace
from controller.vsc import VariableStructureController
from engine.compiled_loop import controller_kind, pack_events, run_cycles
from engine.mcap_log import LogBlock
from engine.progress import progress_bar
from engine.scenario import Scenario
from engine.signals import STOP
from plant.kinematics import jacobian_rates, rate_map, rotation_matrix
from plant.model import N_INPUTS, Plant, SimulationError
from plant.rigid_body import gravity_torque
from plant.sensors import N_MEASUREMENTS, N_NOISE

F64 = NDArray[np.float64]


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

    def write_block(self, block: LogBlock) -> None: ...


class DriveLink(Protocol):
    """How the controller reaches the drives: directly, or over CAN (hil/)."""

    def read(self, x: F64, k: int, t: float, meas_out: F64, health_out: F64) -> None:
        """Readings (16,) and health (4,) of the drives at cycle k."""
        ...

    def write(self, u_cmd: F64, t: float, valve_out: F64, bypass_out: F64) -> None:
        """Valve commands and bypass openings the plant receives for this cycle."""
        ...


class DirectLink:
    """The controller wired straight to the drives (no bus), with the
    scenario's drive fault."""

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
        j = self._faulted(t)
        if j >= 0:  # the drive reports its fail-safe: a blocked cylinder is a rigid link
            health_out[j] = -1.0 if self.fault.fail_safe() == "block" else 0.0

    def write(self, u_cmd: F64, t: float, valve_out: F64, bypass_out: F64) -> None:
        valve_out[:] = u_cmd
        bypass_out[:] = 0.0
        j = self._faulted(t)
        if j >= 0:
            valve_out[j] = 0.0
            bypass_out[j] = 1.0 if self.fault.fail_safe() == "float" else 0.0


@dataclass
class RunResult:
    """Every cycle's row; see :class:`engine.mcap_log.LogBlock` for the fields."""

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
        model.constants[M_FMIN : M_FMIN + 4],
        model.constants[M_FMAX : M_FMAX + 4],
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
) -> RunResult:
    """Run one scenario; returns every cycle's row and logs them if ``log`` is given.

    With the direct link and a compiled controller the cycles run in one
    compiled kernel (engine.compiled_loop, the same result to the bit);
    ``compiled=False`` forces the Python loop (the reference it is checked
    against). ``x0`` replaces the initial plant state of :func:`initial_state`.
    """
    ctl = controller or make_controller(scenario)
    plant = Plant(scenario.plant)
    n = scenario.n_cycles
    t, ref = reference_samples(scenario, base_dir)
    drive = link or DirectLink(plant, scenario, n)
    x = initial_state(plant, ctl, ref[0, 0:3]) if x0 is None else np.array(x0, dtype=float)
    state = ctl.initial_state(ref[0, 0:3])

    rows = LogBlock(
        t=t,
        x=np.empty((n, 22)),
        ref=ref,
        meas=np.empty((n, N_MEASUREMENTS)),
        diag=np.empty((n, N_DIAG)),
        u=np.empty((n, 4)),
        tau_ext=np.empty((n, 3)),
        bypass=np.empty((n, 4)),
        health=np.empty((n, 4)),
        legs=np.empty((n, 8)),
        cycle_time_us=np.empty(n),
    )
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
        ctl.step(state.copy(), meas[:12], ref[0], health.copy(), u_cmd, diag)
    u_cmd[:] = 0.0
    buffers = u_cmd, u_prev, u_in, meas, health, diag
    kind = controller_kind(ctl) if link is None and compiled else -1
    if kind >= 0:
        blocks = _compiled_blocks(
            plant, ctl, kind, state, scenario, drive, t, x, ref, rows, buffers
        )
    else:
        blocks = _python_blocks(plant, ctl, state, scenario, drive, t, x, ref, rows, buffers)
    flush = scenario.log.flush_every_cycles if log is not None else max(1000, n // 100)
    last = 0
    bar = progress_bar(n, desc=f"run {ctl.name}") if show_progress else None
    try:
        while last < n:
            if STOP.requested:
                STOP.check()
            end = min(n, last + flush)
            try:
                blocks(last, end)
            except SimulationError as exc:
                if log is not None and exc.cycle > last:
                    log.write_block(_slice(rows, last, exc.cycle + 1))
                raise
            if log is not None:
                log.write_block(_slice(rows, last, end))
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
) -> Callable[[int, int], None]:
    """Cycles k0 .. k1-1 through the link, one Python call per component."""
    u_cmd, u_prev, u_in, meas, health, diag = buffers
    valve, bypass = u_in[0:4], u_in[7:11]
    steps = scenario.steps_per_cycle
    dist = scenario.disturbance
    step_ctl = ctl.step
    perf = time.perf_counter_ns

    def blocks(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            try:
                cycle(k)
            except SimulationError as exc:
                exc.cycle = k
                raise

    def cycle(k: int) -> None:
        tk = t[k]
        rows.x[k] = x
        plant.leg_motion_into(x, rows.legs[k])
        drive.read(x, k, tk, meas, health)
        c0 = perf()
        step_ctl(state, meas[:12], ref[k], health, u_cmd, diag)
        rows.cycle_time_us[k] = (perf() - c0) * 1e-3
        if scenario.computation_delay:
            drive.write(u_prev, tk, valve, bypass)
            u_prev[:] = u_cmd
        else:
            drive.write(u_cmd, tk, valve, bypass)
        u_in[4:7] = dist.torque_nm(tk)
        rows.meas[k] = meas
        rows.diag[k] = diag
        rows.u[k] = valve
        rows.bypass[k] = bypass
        rows.health[k] = health
        rows.tau_ext[k] = u_in[4:7]
        plant.advance_in_place(x, u_in, steps, tk)

    return blocks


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
) -> Callable[[int, int], None]:
    """Cycles k0 .. k1-1 in one compiled kernel (engine.compiled_loop)."""
    assert isinstance(ctl, CompiledController) and isinstance(drive, DirectLink)
    plant_args = plant.kernel_args(scenario.steps_per_cycle)
    ctl_args = (kind, state, *ctl.kernel_args())
    row_args = (
        rows.x, rows.meas, rows.diag, rows.u, rows.tau_ext, rows.bypass, rows.health, rows.legs,
        rows.cycle_time_us,
    )  # fmt: skip
    events = pack_events(scenario)

    def blocks(k0: int, k1: int) -> None:
        k, bad, step = run_cycles(
            k0, k1, t, x, plant_args, ctl_args, events, drive.noise, drive.history, ref,
            *buffers, row_args,
        )  # fmt: skip
        if bad >= 0:
            try:
                plant._raise(bad, t[k] + step * plant.step_s, x)
            except SimulationError as exc:
                exc.cycle = k
                raise

    return blocks


def _slice(b: LogBlock, a: int, z: int) -> LogBlock:
    return LogBlock(**{k: v[a:z] for k, v in vars(b).items()})
