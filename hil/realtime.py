"""Real-time HIL: controller and drive emulators on the wall clock.

The drive side (the machine and its four drives) reacts to SYNC: it
advances the plant by one period with the valve inputs applied at the
previous SYNC, samples the sensors, and the drives answer with their
TPDOs. The controller side produces SYNC on an absolute wall-clock
schedule, waits for the TPDOs, runs the controller and sends the
setpoints. Both sides run either as two threads on the python-can
``virtual`` bus, or as two processes over SocketCAN
(the drive side is hil.drive_side; over SocketCAN its own process).

Measured: cycle jitter (SYNC send time against its schedule), SYNC-to-TPDO
latency (until the last TPDO of the cycle arrived) and overruns (a cycle
whose TPDOs did not all arrive in time, or whose work ended after the next
SYNC was due).

Each cycle's computation (:class:`ControlStep`) is the other loops': the
reference governor (controller.governor, as in engine.closed_loop's
compiled and Python loops and the lockstep run) from the measurements
the TPDOs brought, then the controller on the governed reference.
"""

from __future__ import annotations

import contextlib
import gc
import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from controller import governor as gov
from controller.base import N_DIAG, N_MEAS, D
from engine.closed_loop import (
    governor_args,
    load_kernels,
    make_controller,
    reference_samples,
    start_controller,
)
from engine.hil_params import HilParams
from engine.mcap_log import LogBlock
from engine.scenario import Scenario
from engine.signals import STOP, RunStopped
from hil import protocol as p
from hil.buses import open_bus, protocol_message
from hil.busmodel import FrameRecord
from hil.drive_side import DriveProcess, DriveProcessError, DriveSide, known_row, logged_states
from hil.framelog import FrameLog
from hil.injector import Injector, check_realtime_faults, injected
from hil.link import CanDriveLink, StartupError  # noqa: F401  (callers catch realtime's)
from hil.plausibility import ParityCheck, PlausibilityLimits
from plant.model import Plant
from plant.sensors import N_MEASUREMENTS
from plant.state import LEGS, U


def wall_minus_perf_s(samples: int = 16) -> float:
    """The wall clock (``time.time``) minus ``time.perf_counter``, in s.

    One pair of readings is off by however long the thread was pre-empted
    between them (milliseconds on a loaded machine); like NTP, take the pair
    bracketed most tightly by two wall-clock readings."""
    best_gap, offset = float("inf"), 0.0
    for _ in range(samples):
        w0, perf, w1 = time.time(), time.perf_counter(), time.time()
        if w1 - w0 < best_gap:
            best_gap, offset = w1 - w0, 0.5 * (w0 + w1) - perf
    return offset


@dataclass
class RealtimeResult:
    t_sched: np.ndarray
    t_sync: np.ndarray
    latency_s: np.ndarray
    overrun: np.ndarray
    link: CanDriveLink
    cycles: int
    slips_s: np.ndarray
    """Stalls longer than a cycle after which the schedule was re-based."""
    records: list[FrameRecord]
    """Every frame the master sent or received, stamped with the run's time."""
    final_mode: int
    """The controller's structure mode in the last cycle (controller.base MODE_*)."""
    drive_holds: list[tuple[int, float, str, float]]
    """(node, time s, why, since) of each fail-safe hold a drive's own
    watchdogs took, on the drive's clock from the first SYNC it received;
    ``since``: when (same clock) the expired watchdog counted from (the last
    setpoint the drive took, the master's last heartbeat it heard)."""
    drive_final_states: list[int]
    """Each drive's device state (hil.protocol STATE_*) when the run ended."""
    write_errors: list[Any] = field(default_factory=list)
    """Files of the run the disk refused (engine.outputs.WriteError): the drive process's log."""
    drive_live_changes: list[dict[str, Any]] = field(default_factory=list)
    """Each live change the drive side applied (hil.drive_side.DriveSide.live_change):
    the request with ``t`` (s, when asked to apply) and ``t_applied`` (its SYNC's time)."""
    injected: list[dict[str, Any]] = field(default_factory=list)
    """Per injected attack (hil.injector): its fault index and kind, frames
    sent and skipped, and the run times (s) of the first and last sent
    (the wall clock from t = 0) and of the cycles they went out in (the
    schedule's, as the events': behind after a slip)."""
    injector_log: list[tuple[int, float, can.Message, bytes | None]] = field(default_factory=list)
    """Each frame the injector sent (hil.injector.Injector.log)."""

    def summary(self) -> dict[str, Any]:
        jitter = np.abs(self.t_sync - self.t_sched) * 1e6
        jitter = jitter if jitter.size else np.zeros(1)  # stopped before the first cycle
        lat = self.latency_s[np.isfinite(self.latency_s)] * 1e6
        period = np.diff(self.t_sync) * 1e6
        st = self.link.stats
        late = cycle_start_latency_us(self.t_sync, self.t_sched)
        n = self.cycles  # the run's wall time: n cycles of the scheduled period
        run_s = float(self.t_sched[-1] - self.t_sched[0]) * n / (n - 1) if n > 1 else 0.0
        return {
            "cycles": self.cycles,
            # cyclictest's figures of the cycle start: how late SYNC went out
            "cycle_latency_p50_us": float(np.percentile(late, 50)),
            "cycle_latency_p99_us": float(np.percentile(late, 99)),
            "cycle_latency_max_us": float(late.max()),
            "overruns_per_min": 60.0 * float(self.overrun.sum()) / run_s if run_s else 0.0,
            "jitter_median_us": float(np.median(jitter)),
            "jitter_p99_us": float(np.percentile(jitter, 99)),
            "jitter_max_us": float(jitter.max()),
            "period_min_us": float(period.min()) if period.size else 0.0,
            "period_max_us": float(period.max()) if period.size else 0.0,
            # None: no cycle's TPDOs all came back (nothing to measure)
            "sync_to_tpdo_median_us": float(np.median(lat)) if lat.size else None,
            "sync_to_tpdo_p99_us": float(np.percentile(lat, 99)) if lat.size else None,
            "sync_to_tpdo_max_us": float(lat.max()) if lat.size else None,
            "overruns": int(self.overrun.sum()),
            "schedule_slips": int(self.slips_s.size),
            "schedule_slip_max_ms": float(self.slips_s.max() * 1e3) if self.slips_s.size else 0.0,
            "malformed_at_controller": st.malformed_frames,
            "implausible_at_controller": st.implausible_frames,
            "unknown_at_controller": st.unknown_frames,
            "frames": len(self.records),
            **self.link.summary(),
            "drive_fail_safe": [{"node": n, "t": t, "why": w, "since": s}
                                for n, t, w, s in self.drive_holds],
            "drive_final_states": self.drive_final_states,
            **({"live_changes_at_drives": self.drive_live_changes}
               if self.drive_live_changes else {}),
            **({"injected": self.injected} if self.injected else {}),
        }  # fmt: skip


def cycle_start_latency_us(t_start: np.ndarray, t_sched: np.ndarray) -> np.ndarray:
    """How late each cycle started against its schedule (us; cyclictest's
    latency: wake-up time minus the time asked for), at least 0; one zero
    for a run without cycles."""
    late = np.maximum(np.asarray(t_start) - np.asarray(t_sched), 0.0) * 1e6
    return late if late.size else np.zeros(1)


STARTUP_POLLS = 60_000
"""Polls of the bus (each at least 1 ms of wall clock) the start-up may take
for each of its two steps (boot-up; SDO configuration). A drive that does
not answer fails its SDO jobs sooner (three tries, 1 + 2 + 4 s); this bounds
a configuration that goes on slowly: in the VM a drive process on the one
emulated CPU answers hundreds of ms late (it reads setpoints 0.36 s late in
a run), and 10 000 polls ended a start-up with "drive(s) [4]: configuration
did not finish" on a lightly loaded host (the polls went faster) where the
same run's start-up had finished at load 8. That was not the drive's pace
but its heartbeat: one it sent before it took the NMT start took it down,
and it was configured again, and again (hil.recovery.on_heartbeat passes
over such a heartbeat now). Measured in the VM before that fix: start-ups
of 6 and 19 s with 3 and 8 such restarts; the SDO answers came 20-50 ms
after their requests (medians per drive; at most 0.57 s), none retried.
A drive process waits for its first SYNC as long as its master holds the
report pipe open (hil.drive_side), not a fixed 30 s as it did, which a
start-up within this bound could outlast."""
SETPOINT_CYCLES = 5
"""The drives' setpoint timeout in control cycles, at least (see _Master)."""


def sleep_until(t: float) -> None:
    """Sleep to 0.5 ms before ``t`` (perf_counter time), then spin to it."""
    while True:
        left = t - time.perf_counter()
        if left <= 0:
            return
        if left > 0.0006:
            time.sleep(left - 0.0005)


def run_realtime(
    scenario: Scenario,
    hil: HilParams,
    bus_spec: str = "virtual",
    *,
    kind: str | None = None,
    log: Any = None,
    base_dir: str | None = None,
    out_dir: Path | None = None,
    scenario_file: Path | None = None,
    live: Any = None,
) -> RealtimeResult:
    """Run on the wall clock at ``hil.rate_hz``; on a virtual bus the drive
    side is a thread of this process, on SocketCAN it is a separate process."""
    from hil.run import check_loop_over_can, with_rate

    check_loop_over_can(scenario)  # before any thread, process or socket
    check_realtime_faults(hil.faults)
    scenario = with_rate(scenario, hil.rate_hz)
    controller = make_controller(scenario, kind)
    t_grid, ref = reference_samples(scenario, base_dir)
    load_kernels(scenario, kind, base_dir)  # before any socket opens
    drive_side: DriveSide | None = None
    proc: DriveProcess | None = None
    remote: RemoteDriveSide | None = None
    fd = hil.bus == "fd"
    if not bus_spec.startswith("virtual"):  # (python-can's virtual bus is in-process)
        proc, remote = _spawn_drive_process(
            scenario, bus_spec, scenario_file, fd, live=live is not None
        )
    else:
        drive_side = DriveSide(bus_spec, scenario, base_dir, fd)
        drive_side.start()
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)  # let the other thread in quickly
    master = _Master(open_bus(bus_spec, fd), scenario, hil)
    injector: Injector | None = None
    try:
        if injected(hil.faults):  # the attacks: frames of another node on the bus
            injector = Injector(bus_spec, hil.faults, fd)
        master.start_up()
        if live is not None:  # hvsc.live: publishes and applies changes after each cycle
            live.watch_frames(master.records)
        rows = _control_loop(master, controller, scenario, t_grid, ref, drive_side, live,
                             remote, injector)  # fmt: skip
    except BaseException:
        if proc is not None:  # the run failed: end the drive process, keep its output
            with contextlib.suppress(DriveProcessError):
                proc.finish(out_dir)
        master.raw.shutdown()
        raise
    finally:
        gc.enable()
        gc.unfreeze()
        sys.setswitchinterval(old_switch)
        if injector is not None:
            injector.close()
        if drive_side is not None:
            drive_side.stop()
        if remote is not None:
            remote.close()
    write_errors: list[Any] = []
    try:
        if proc is not None:
            # The drive process would wait 5 s for another SYNC: the run is over.
            try:
                history = proc.finish(out_dir)
            except DriveProcessError as exc:
                master.record_unread()
                # No plant to log, but the master's own figures and frames stand:
                # they go with the error to whoever writes hil.json and frames.log.
                exc.hil_summary = _result(master, rows, [], []).summary()  # type: ignore[attr-defined]
                exc.hil_records = master.records  # type: ignore[attr-defined]
                exc.write_errors = [e for e in (proc.log_error,) if e]  # type: ignore[attr-defined]
                raise
            write_errors = [e for e in (proc.log_error,) if e]
        master.record_unread()  # the other nodes on the bus have stopped: the rest of it
    finally:
        master.raw.shutdown()
    if proc is not None:
        hx, hu, holds, final_states = history.x, history.u, history.holds, history.final_states
        applied = history.live_applied
    else:
        assert drive_side is not None
        hx, hu = drive_side.history_x, drive_side.history_u
        t_sync = drive_side.t_first_sync
        holds = [(n, t - t_sync, w, s - t_sync) for n, t, w, s in drive_side.fail_safe_events()]
        final_states = [d.state for d in drive_side.drives]
        applied = drive_side.live_applied
    n = rows.n
    if log is not None:
        if hasattr(log, "set_epoch"):  # log times on candump's clock: the wall clock at t = 0
            log.set_epoch(master.epoch_ns)
        _write_log(log, scenario, master.records, rows, t_grid[:n], ref[:n], hx[:n], hu[:n])
    result = _result(master, rows, holds, final_states, applied)
    result.write_errors = write_errors
    if injector is not None:
        result.injected, result.injector_log = injector.summary(), injector.log
    try:
        STOP.check()  # a requested stop ends here, with the log written
    except RunStopped as exc:
        # The frames and figures so far go with it to whoever writes
        # frames.log and hil.json (as a stopped lockstep run's do).
        exc.hil_summary = {**result.summary(), "stopped_at_s": n * scenario.period_s}  # type: ignore[attr-defined]
        exc.hil_records = master.records  # type: ignore[attr-defined]
        raise
    return result


def _result(master: _Master, rows: _Rows, holds: list[tuple[int, float, str, float]],
            final_states: list[int],
            applied: list[dict[str, Any]] | None = None) -> RealtimeResult:  # fmt: skip
    n = rows.n
    return RealtimeResult(
        rows.t_sched[:n], rows.t_sync[:n], rows.latency[:n], rows.overrun[:n], master.link, n,
        np.array(rows.slips), master.records, int(rows.diag[n - 1, D.mode]) if n else 0,
        sorted(holds, key=lambda h: h[1]), final_states, drive_live_changes=applied or [],
    )  # fmt: skip


def _spawn_drive_process(
    scenario: Scenario,
    bus_spec: str,
    scenario_file: Path | None,
    fd: bool = False,
    live: bool = False,
) -> tuple[DriveProcess, RemoteDriveSide | None]:
    """Start the drive process (``python -m hil.drive_side``) and wait until
    its drives listen; ``live``: with its history in shared memory and its
    live changes on a pipe to its stdin (:class:`RemoteDriveSide`)."""
    if scenario_file is None:
        raise ValueError("a separate drive process needs the scenario file")
    shm = None
    if live:
        from multiprocessing import shared_memory

        from hil.drive_side import history_bytes

        shm = shared_memory.SharedMemory(create=True, size=history_bytes(scenario.n_cycles))
    try:
        proc = DriveProcess(scenario, bus_spec, scenario_file, fd,
                            shm_name=None if shm is None else shm.name)  # fmt: skip
        remote = None if shm is None else RemoteDriveSide(proc.proc, shm, scenario.n_cycles)
    except BaseException:
        if shm is not None:
            shm.close()
            shm.unlink()
        raise
    try:
        proc.wait_ready()
    except BaseException:
        if remote is not None:
            remote.close()
        raise
    return proc, remote


class RemoteDriveSide:
    """A live view's reach into the drive process (hil.drive_side in its own
    process): the history it records, in shared memory, and the pipe to its
    stdin its live changes go on (hil.drive_side.DriveSide.live_change).
    The same calls as an in-process DriveSide's."""

    def __init__(self, proc: subprocess.Popen[bytes], shm: Any, n_cycles: int) -> None:
        from hil.drive_side import history_arrays

        self.proc, self.shm = proc, shm
        self.history_x, self.history_u, self.progress = history_arrays(shm.buf, n_cycles)

    def live_change(self, change: dict[str, Any]) -> str | None:
        """Written whole (one line, far below PIPE_BUF) before the next SYNC
        goes out: the drive process reads it at that SYNC. A one-line error
        when the drive process is gone."""
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(json.dumps(change).encode() + b"\n")
            self.proc.stdin.flush()
        except (OSError, ValueError) as exc:  # a broken pipe, or closed already
            return f"{change['kind']}: the drive process does not take it ({exc})"
        return None

    def known_row(self) -> int | None:
        """As an in-process drive side's (hil.drive_side.known_row)."""
        return known_row(self.progress)

    def close(self) -> None:
        """Close the pipe and free the block (the drive process has its own
        mapping until it exits)."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except OSError:  # the drive process is gone
                pass
        if self.shm is not None:
            self.history_x = self.history_u = self.progress = np.zeros((0, 0))  # release the views
            try:
                self.shm.close()
            except BufferError:  # a view still held: unmapped when it goes
                pass
            self.shm.unlink()
            self.shm = None


@dataclass
class _Rows:
    """What the control loop measured and logged, per cycle."""

    n: int
    t_sched: np.ndarray
    t_sync: np.ndarray
    latency: np.ndarray
    overrun: np.ndarray
    meas: np.ndarray
    diag: np.ndarray
    health: np.ndarray
    cycle_us: np.ndarray
    slips: list[float]
    governor: np.ndarray
    """(n, 2): the governor's time scale s and reference time (s) per cycle (GOVERNOR_ROW)."""

    @classmethod
    def empty(cls, n: int) -> _Rows:
        return cls(
            n, np.zeros(n), np.zeros(n), np.full(n, np.nan), np.zeros(n, dtype=bool),
            np.zeros((n, N_MEASUREMENTS)), np.zeros((n, N_DIAG)), np.zeros((n, 4)), np.zeros(n),
            [], np.zeros((n, gov.GOVERNOR_ROW.size)),
        )  # fmt: skip


class ControlStep:
    """One cycle's computation once the TPDOs are in: the reference governor,
    then the controller, exactly as engine.closed_loop's Python loop does it.

    ``ref`` (N, 9) is the run's reference: each cycle writes its governed row
    into it (so the log's reference is what the controller tracked), from
    the original kept in :func:`engine.closed_loop.governor_args`.
    """

    def __init__(self, controller: Any, scenario: Scenario, t_grid: np.ndarray,
                 ref: np.ndarray) -> None:  # fmt: skip
        self.controller = controller
        self.t_grid, self.ref = t_grid, ref
        self.governed = governor_args(scenario, ref)
        self.governing = bool(self.governed[1][gov.GP.on] != 0.0)
        # From the start pose, joining the reference as the direct run does.
        self.state = start_controller(controller, scenario, ref)

    def warm_up(self, meas: np.ndarray, health: np.ndarray, u: np.ndarray,
                diag: np.ndarray) -> None:  # fmt: skip
        """A throwaway controller step (its first call may compile), state untouched."""
        self.controller.step(self.state.copy(), meas[:N_MEAS], self.ref[0].copy(),
                             health.copy(), u, diag)  # fmt: skip
        u[:] = 0.0

    def __call__(self, k: int, meas: np.ndarray, health: np.ndarray, u: np.ndarray,
                 diag: np.ndarray, governed_out: np.ndarray) -> float:  # fmt: skip
        """Cycle ``k``: valve commands into ``u``, [s, t_ref] into
        ``governed_out`` (2,); returns the controller's time (us)."""
        if self.governing:
            gov.governor_cycle(*self.governed, meas, health, self.ref[k], governed_out)
        else:
            governed_out[0], governed_out[1] = 1.0, self.t_grid[k]
        c0 = time.perf_counter()
        self.controller.step(self.state, meas[:N_MEAS], self.ref[k], health, u, diag)
        return (time.perf_counter() - c0) * 1e6


def _control_loop(
    master: _Master,
    controller: Any,
    scenario: Scenario,
    t_grid: np.ndarray,
    ref: np.ndarray,
    drive_side: DriveSide | None,
    live: Any = None,
    remote: RemoteDriveSide | None = None,
    injector: Injector | None = None,
) -> _Rows:
    """SYNC on an absolute schedule, TPDOs in, controller, setpoints out."""
    n, period, link = scenario.n_cycles, scenario.period_s, master.link
    rows = _Rows.empty(n)
    meas, health, u, diag = np.zeros(N_MEASUREMENTS), np.ones(4), np.zeros(4), np.zeros(N_DIAG)
    step = ControlStep(controller, scenario, t_grid, ref)
    step.warm_up(meas, health, u, diag)
    # A full garbage collection stops every thread for tens of ms: collect
    # now, move what exists out of the collector's sight, and pause it.
    gc.collect()
    gc.freeze()
    gc.disable()
    start = time.perf_counter() + 0.05
    for k in range(n):
        if STOP.requested:
            rows.n = k  # log the cycles run so far, then stop
            break
        rows.t_sched[k] = start + k * period
        behind = time.perf_counter() - rows.t_sched[k]
        if behind > period:
            # The machine stalled us by more than a cycle: count the slip and
            # re-base the schedule instead of firing missed cycles back to back.
            rows.slips.append(behind)
            start += behind
            rows.t_sched[k] += behind
        master.receive_until(None)  # heartbeats, EMCY and stragglers since the last cycle
        sleep_until(rows.t_sched[k])
        if k == 0:
            # The run's time: 0 at the first SYNC (start-up before it), for the
            # master's clock and the injector's. Taken here, just before it: a
            # stall before the first SYNC moves it (taken before the loop, in
            # a VM run the first SYNC came between 0.49 and 0.80 s of it, and
            # forged setpoints of 0.3-0.5 s went out before it).
            late = time.perf_counter() - start
            if late > period:
                rows.slips.append(late)
                start += late
                rows.t_sched[0] += late
            master.rebase(start)
        if injector is not None:
            injector.cycle_s = float(t_grid[k])  # (what it sends from now on: this cycle's)
        link.begin_cycle(t_grid[k])
        rows.t_sync[k] = time.perf_counter()
        link.sync()
        if k == 0 and injector is not None:
            # After the first SYNC, not before it: starting the thread held
            # that SYNC back 2-5 ms at 500 Hz, and an attack due at t = 0
            # went out before it.
            injector.start(start)
        n_tpdo, t_last = master.receive_until(rows.t_sync[k] + 0.6 * period)
        got = n_tpdo >= master.expected
        if got:
            rows.latency[k] = t_last - rows.t_sync[k]
        link.collect(meas, health)
        rows.cycle_us[k] = step(k, meas, health, u, diag, rows.governor[k])
        link.send_setpoints(u)
        rows.meas[k], rows.diag[k], rows.health[k] = meas, diag, health
        rows.overrun[k] = (not got) or time.perf_counter() > rows.t_sched[k] + period
        if live is not None:  # the drive side's history and live changes, wherever it runs
            live.realtime_cycle(k, t_grid, ref, rows, drive_side or remote, master, controller)
        if drive_side is not None and drive_side.error is not None:
            raise RuntimeError(f"drive side failed: {drive_side.error!r}")
        if injector is not None and injector.error is not None:
            raise RuntimeError(f"fault injector failed: {injector.error!r}")
    if injector is not None:
        injector.stop()  # (the frames it sent after the last cycle's reading went unheard)
    link.sync()  # the drives advance the plant over the last cycle
    time.sleep(5 * period)
    if drive_side is not None:  # (a drive process is asked to end: it saves its rows first)
        drive_side.caught_up(rows.n, timeout_s=1.0)  # the last row's inputs recorded
    return rows


def _write_log(
    log: Any,
    scenario: Scenario,
    records: list[FrameRecord],
    rows: _Rows,
    t: np.ndarray,
    ref: np.ndarray,
    hx: np.ndarray,
    hu: np.ndarray,
) -> None:
    """The run's rows (the plant as the drive side recorded it) and its frames."""
    n = rows.n
    plant = Plant(scenario.plant)
    hx = logged_states(hx, scenario.plant.cylinder.vapour_pressure_pa)
    legs = np.zeros((n, LEGS.size))
    for k in range(n):
        plant.leg_motion_into(hx[k], legs[k])
    block = LogBlock(
        t=t, x=hx, ref=ref, meas=rows.meas[:n], diag=rows.diag[:n], u=hu[:, U.valve : U.valve + 4],
        tau_ext=hu[:, U.tau : U.tau + 3], bypass=hu[:, U.bypass : U.bypass + 4],
        health=rows.health[:n], legs=legs,
        cycle_time_us=rows.cycle_us[:n], governor=rows.governor[:n],
    )  # fmt: skip
    frames = FrameLog(log, records)
    step = scenario.log.flush_every_cycles
    for a in range(0, n, step):
        frames.write_block(LogBlock(**{f: v[a : a + step] for f, v in vars(block).items()}))
    frames.flush_frames()


UNREAD_MAX_S = 1.0
"""The longest the master reads frames left in its socket after the run's
last cycle (``_Master.record_unread``), s: bounds it on a bus whose frames
carry no receive stamp."""


class _Master:
    """The master's socket and link: sends and receives, records both with
    the run's time (the wall clock from the first SYNC), and runs the
    start-up on the wall clock."""

    def __init__(self, raw: can.BusABC, scenario: Scenario, hil: HilParams) -> None:
        self.raw = raw
        self.fd = hil.bus == "fd"
        """A CAN FD bus: the FD PDO mapping (one TPDO per drive, one setpoint frame)."""
        # A silent master ([[hil.faults]] kind "silent", node 0): from start_s
        # of the run (after start-up) it sends nothing, until end_s. (Of a
        # drive, any node or one cob_id, real time refuses it: hil.injector.)
        self.silent = [(f.start_s, f.end_s) for f in hil.faults
                       if f.kind == "silent" and f.node == 0]  # fmt: skip
        # A master bus-off (kind "bus_off", node 0), what of it a virtual or
        # vcan bus can show: its controller neither sends nor receives from
        # start_s to end_s (what it sends, and every frame received, is
        # recorded with fate "bus_off" and not handed on), then it is back.
        # Not modelled: the error frames and error counters that lead to it,
        # the 128 x 11 recessive bits of the recovery, another node's errors.
        self.bus_off = [(f.start_s, f.end_s) for f in hil.faults
                        if f.kind == "bus_off" and f.node == 0]  # fmt: skip
        self.running = False
        self.t0 = time.perf_counter()
        # Received frames carry the kernel's receive time on the wall clock
        # (CLOCK_REALTIME, as candump prints it): the offset maps it onto
        # perf_counter, the run's clock (both tick at the same rate).
        self.wall_minus_perf = wall_minus_perf_s()
        self.records: list[FrameRecord] = []
        self.link = CanDriveLink(
            self.send,
            PlausibilityLimits.for_cylinder(scenario.plant.cylinder, scenario.plant.sensors),
            ParityCheck(scenario.plant.geometry, hil.consistency_threshold_m),
            # On the wall clock a drive process on a loaded (or emulated) machine
            # may answer late; lockstep runs keep 50 ms of simulation time.
            sdo_timeout_s=1.0,
            # The drives' setpoint watchdog on their own clock: at least
            # SETPOINT_CYCLES cycles, or a slow rate (50 Hz under emulation)
            # would time out between two setpoints on time.
            setpoint_timeout_ms=max(
                p.SETPOINT_TIMEOUT_MS, int(np.ceil(SETPOINT_CYCLES * scenario.period_s * 1e3))
            ),
            fd=self.fd,
        )
        # ... and later still on a loaded one: each retry waits twice as long
        # (1, 2, 4 s), as the drive's queue may hold another node's flood.
        self.link.sdo.backoff = 2.0
        nodes = self.link.node_ids
        bases = (p.TPDO_FD_BASE,) if self.fd else (p.TPDO1_BASE, p.TPDO2_BASE)
        self.tpdo_ids = {b + n for b in bases for n in nodes}
        self.expected = len(self.tpdo_ids)

    def now(self) -> float:
        return time.perf_counter() - self.t0

    @property
    def epoch_ns(self) -> int:
        """The wall clock (ns since the Unix epoch) at the run's t = 0."""
        return int(round((self.t0 + self.wall_minus_perf) * 1e9))

    def _stamp(self, msg: can.Message) -> float:
        """A received frame's time in the run: its kernel receive stamp
        (python-can's ``timestamp``, wall clock), or now without one."""
        if msg.timestamp > 0:
            return msg.timestamp - self.wall_minus_perf - self.t0
        return self.now()

    def rebase(self, t0: float) -> None:
        """Make perf_counter time ``t0`` the run's zero; frames so far move before it."""
        shift = t0 - self.t0
        self.running = True
        for r in self.records:
            r.t_submit -= shift
            r.t_start -= shift
            r.t_end -= shift
        self.t0 = t0

    def _off(self, t: float) -> bool:
        return self.running and any(a <= t < b for a, b in self.bus_off)

    def send(self, cob_id: int, data: bytes) -> None:
        t = self.now()
        quiet = "bus_off" if self._off(t) else ""
        if not quiet and self.running and any(a <= t < b for a, b in self.silent):
            quiet = "silent"
        if quiet:
            self.records.append(FrameRecord(t, t, t, cob_id, bytes(data), 0, quiet))
            return
        msg = protocol_message(cob_id, data, self.fd)
        self.raw.send(msg)
        self.records.append(FrameRecord(t, t, t, cob_id, bytes(data), 0, "ok", fd=msg.is_fd))

    def receive(self, msg: can.Message) -> str:
        t = self._stamp(msg)
        if self._off(t):  # a bus-off controller hears nothing
            self.records.append(FrameRecord(t, t, t, msg.arbitration_id, bytes(msg.data),
                                            msg.arbitration_id & 0x7F, "bus_off"))  # fmt: skip
            return "bus_off"
        cls = self.link.receive(msg)
        self.records.append(
            FrameRecord(t, t, t, msg.arbitration_id, bytes(msg.data), msg.arbitration_id & 0x7F,
                        "ok" if cls == "valid" else cls, msg.is_extended_id, msg.is_remote_frame,
                        msg.is_fd, msg.is_error_frame, msg.dlc if msg.is_remote_frame else -1)
        )  # fmt: skip
        return cls

    def record_unread(self) -> None:
        """Record the frames still queued in the socket after the run's last
        cycle (fate ``unread``, not handed to the link): frames.log is the
        bus while the master was on it (issue 26), the drives' answers to
        the last SYNC and what a drive process that read the bus behind it
        sent until it ended (VM: three cycles' TPDOs) included. Only frames
        the bus delivered before the call are taken: another node that keeps
        sending (a flood) cannot hold the run's end in this loop, and what it
        sends afterwards is not the run's."""
        end = time.time()  # the receive stamps' clock (CLOCK_REALTIME)
        while (msg := self.raw.recv(0.0)) is not None:
            if msg.timestamp > end or time.time() > end + UNREAD_MAX_S:
                break  # sent after the run was over (or a bus that stamps nothing)
            t = self._stamp(msg)
            self.records.append(
                FrameRecord(t, t, t, msg.arbitration_id, bytes(msg.data),
                            msg.arbitration_id & 0x7F, "unread", msg.is_extended_id,
                            msg.is_remote_frame, msg.is_fd, msg.is_error_frame,
                            msg.dlc if msg.is_remote_frame else -1)
            )  # fmt: skip

    def receive_until(self, deadline: float | None) -> tuple[int, float]:
        """Dispatch frames: until all TPDOs of the cycle are in (or the
        deadline passes), or, with no deadline, whatever is queued. Returns
        the TPDOs counted and the time of the last."""
        n_tpdo, t_last = 0, 0.0
        while True:
            if deadline is None:
                timeout = 0.0
            else:
                timeout = deadline - time.perf_counter()
                if timeout <= 0 or n_tpdo >= self.expected:
                    return n_tpdo, t_last
            msg = self.raw.recv(timeout)
            if msg is None:
                return n_tpdo, t_last
            if self.receive(msg) == "valid" and msg.arbitration_id in self.tpdo_ids:
                n_tpdo += 1
                t_last = time.perf_counter()

    def start_up(self) -> None:
        """Configure and enable the drives (STARTUP_POLLS polls of at least 1 ms each)."""
        self.t0 = time.perf_counter()

        def poll() -> float:
            self.receive_until(time.perf_counter() + 1e-3)
            # Judge the SDO timeouts at a time by which every frame received
            # is read: on a slow (emulated) CPU the master reads behind the
            # socket's queue, and an answer waiting in it behind heartbeats
            # timed out (VM: 190 answers per drive on candump, "no SDO response").
            now = self.now()
            self.receive_until(None)
            self.link.sdo.poll(now)
            return self.now()

        self.link.now = self.now()
        self.link.start_up(poll, max_polls=STARTUP_POLLS)
        for cw in (p.CW_ENABLE, p.CW_ENABLE | p.CW_ACTIVE):
            self.link.send_control_word(cw)
            for _ in range(10):
                poll()
