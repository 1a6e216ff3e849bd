"""The drive side of a real-time HIL run, in its own process: the machine
and its four drives on one bus, stepped by the master's SYNC frames (a
python-can notifier thread). hil.realtime starts it over SocketCAN as
``python -m hil.drive_side --bus ... --scenario ... --report-fd N``
(:class:`DriveProcess`).

The process writes no file: it says it listens, and at the end sends the
machine's state and inputs per cycle (its history, for the controller side's
log), through a pipe; what it prints goes through another pipe to the master,
which keeps it as ``drive_process.log`` in the output folder when there is
something in it, written whole or not at all (engine.outputs). A full disk
therefore cannot cut the history the run's log is made of, nor leave a
half-written file of the drive process.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import queue
import select
import signal
import subprocess
import sys
import threading
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.typechecking import CanFilter

from engine.outputs import WriteError, print_error, write_bytes_atomic
from engine.scenario import EVENT_TOL_S, Scenario, load_scenario
from hil import protocol as p
from hil.buses import FdNetwork, ScreenCounts, open_bus, screen
from hil.configuration import StartupError
from hil.drive import drive_emulators
from hil.machine import Machine
from plant.model import N_INPUTS
from plant.state import STATE


class DriveSide:
    """Machine and drives on one bus, driven by SYNC frames (notifier thread).

    ``history``: the arrays to record the machine's state (n + 1,
    STATE.size) and inputs (n + 1, N_INPUTS) per cycle into, and the SYNCs
    taken so far (1,) (:func:`history_arrays`: a live view's shared memory
    when the drive side is its own process), else its own.
    ``changes_fd``: a pipe the live changes come on, one JSON object a
    line (see :meth:`live_change`), read at each SYNC.
    """

    def __init__(
        self, bus_spec: str, scenario: Scenario, base_dir: str | None = None, fd: bool = False,
        history: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        changes_fd: int | None = None,
    ) -> None:  # fmt: skip
        self.scenario = scenario
        self.fd = fd
        """A CAN FD bus (``[hil] bus = "fd"``): the FD PDO mapping (hil.protocol)."""
        n = scenario.n_cycles
        self.machine = Machine.for_scenario(scenario, base_dir, spare=1)
        self.plant = self.machine.plant
        # Load the compiled kernels before the socket opens (see
        # engine.closed_loop.load_kernels), not inside the first SYNC.
        self.machine.sample(0)
        self.plant.advance(self.machine.x, self.machine.inputs, self.plant.step_s)
        self.raw = open_bus(bus_spec, fd)
        if bus_spec.startswith("socketcan"):
            # The drives' acceptance filter, in the kernel (a real drive's CAN
            # controller filters in hardware): every other node's frame was a
            # Python call per frame here, and beside a flood on an emulated
            # CPU the queue, and every SDO answer's delay with it, grew without
            # bound (start-up failed: no SDO answer from a drive for 7 s).
            self.raw.set_filters(acceptance_filters(drive_ids=(1, 2, 3, 4), fd=fd))
        self.net = FdNetwork(self.raw, fd)
        self.screen = ScreenCounts()
        self._notifier: can.Notifier | None = None
        self.net.subscribe(p.SYNC_ID, self._on_sync)  # before the drives: sample first
        self.drives = drive_emulators(
            self.net, self.machine, scenario.plant.cylinder.stroke_m, scenario.fault, fd
        )
        # A cycle's inputs are recorded when its setpoints arrive, which is
        # after its SYNC (the drives applied the previous ones then) and
        # before the next on the bus: the right row, however late this side
        # runs (the master recording them from its own thread hit the row
        # before whenever this side was a SYNC behind, and left zeros).
        for cob_id in p.setpoint_ids((1, 2, 3, 4), fd):
            self.net.subscribe(cob_id, self._on_setpoints)
        if history is None:
            history = history_arrays(bytearray(history_bytes(n)), n)
        self.history_x: np.ndarray = history[0]
        self.history_u: np.ndarray = history[1]
        self.progress: np.ndarray = history[2]
        """SYNCs taken so far (1,), set after each one's row is recorded
        (:func:`known_row`)."""
        self.changes: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()
        """Live changes handed over in this process (:meth:`live_change`)."""
        self._changes_fd = changes_fd
        self._changes_buf = b""
        self._pending: list[dict[str, Any]] = []
        self._live_torque: np.ndarray | None = None
        """A live torque step's torque (N m, 3), from when it applied on."""
        self._live_faults: list[int] = []
        """Legs a live fault latched, in the order they failed."""
        self.live_applied: list[dict[str, Any]] = []
        """Each live change as it applied: the request and ``t_applied`` (s,
        the time of the SYNC that applied it)."""
        self.k = 0
        self.n = n
        self.done = threading.Event()
        self.error: BaseException | None = None
        # The drives' own clock (s since power on, wall clock): their
        # watchdogs run on it between SYNCs too, which a silent master, a bus
        # off or a babbling node never send. One lock for frames and ticks.
        self.lock = threading.Lock()
        self.t_boot = time.perf_counter()
        self.t_first_sync = -1.0
        """Drive clock at the first SYNC (the master's t = 0, just after), s."""
        self._ticker: threading.Thread | None = None
        self._last_tick = 0.0

    def clock(self) -> float:
        return time.perf_counter() - self.t_boot

    def start(self) -> None:
        """Listen (every frame through the screen), power the drives on and
        tick their clocks every TICK_S."""
        listener = _ScreenListener(self)
        self.t_boot = time.perf_counter()
        with self.lock:
            for d in self.drives:
                d.boot(0.0)
        self._notifier = can.Notifier(self.raw, [listener], timeout=0.02)
        self._ticker = threading.Thread(target=self._tick_loop, daemon=True, name="drive-clock")
        self._ticker.start()

    def _tick_loop(self) -> None:
        while not self.done.wait(TICK_S):
            with self.lock:
                t = self.clock()
                if t - self._last_tick >= TICK_S:  # no SYNC ticked them meanwhile
                    self._last_tick = t
                    for d in self.drives:
                        d.tick(t)

    def fail_safe_events(self) -> list[tuple[int, float, str, float]]:
        """(node, drive clock s, why, since) of every fail-safe hold the
        drives took; ``since``: the drive clock its watchdog counted from
        (hil.drive.DriveEmulator.fail_safe_since)."""
        return [
            (d.id, t, why, since)
            for d in self.drives
            for (t, why), since in zip(d.fail_safe_at, d.fail_safe_since, strict=True)
        ]

    def _on_sync(self, can_id: int, data: bytearray, ts: float) -> None:
        try:
            sc = self.scenario
            k = self.k
            if k > self.n:
                self.done.set()
                return
            if k > 0:
                self.machine.advance(sc.steps_per_cycle)
            else:
                self.t_first_sync = self.clock()
            t = k * sc.period_s
            self._take_changes(t)
            tau = self._live_torque
            self.machine.set_torque(np.asarray(sc.disturbance.torque_nm(t)) if tau is None else tau)
            if sc.supply.pressure_pa:  # a drop scheduled
                self.machine.set_supply(
                    sc.supply.pressure_at(t, sc.plant.cylinder.supply_pressure_pa)
                )
            if sc.fault.failed_leg(t):
                self.drives[sc.fault.failed_leg(t) - 1].inject_fault()
            for leg in self._live_faults:  # latched as the scenario's fault is
                self.drives[leg - 1].inject_fault()
            self.machine.sample(k)
            self.history_x[k] = self.machine.x
            now = self._last_tick = self.clock()
            for d in self.drives:
                d.tick(now)
            self.k = k + 1
            self.progress[0] = self.k
        except BaseException as exc:  # a broken drive side must not hang the run
            self.error = exc
            self.done.set()

    def live_change(self, change: dict[str, Any]) -> str | None:
        """A change a live client asked for (hvsc.live, through hil.realtime),
        from the first SYNC at or after ``change["t"]`` (s) on:

        * ``{"kind": "torque_step", "tau_nm": [x, y, z]}``: the external
          torque (fixed frame, N m) replaces the scenario's;
        * ``{"kind": "drive_fault", "leg": 1..4}``: an internal fault of that
          drive, latched as the scenario's ``[fault]`` is (FAULT with its
          EMCY, its built fail-safe; every reset refused).

        This is the rig's own injection, on the drive side: the master learns
        of a fault from the bus alone, as of a real one. Applied at the SYNC
        (its thread), so a change handed over before that SYNC was sent
        applies at it."""
        self.changes.put(change)
        return None

    def _take_changes(self, t: float) -> None:
        """Take the changes handed over (and on the pipe: written before this
        SYNC was sent, they are in it now) and apply those due by ``t``."""
        while not self.changes.empty():
            self._pending.append(self.changes.get())
        fd = self._changes_fd
        while fd is not None and select.select([fd], [], [], 0.0)[0]:
            chunk = os.read(fd, 1 << 16)
            if not chunk:  # the master closed its end
                self._changes_fd = fd = None
                break
            *lines, self._changes_buf = (self._changes_buf + chunk).split(b"\n")
            self._pending += [json.loads(line) for line in lines if line.strip()]
        due = [t >= float(c["t"]) - EVENT_TOL_S for c in self._pending]
        if not any(due):
            return
        now = [c for c, d in zip(self._pending, due, strict=True) if d]
        self._pending = [c for c, d in zip(self._pending, due, strict=True) if not d]
        for c in now:
            if c["kind"] == "torque_step":
                self._live_torque = np.asarray(c["tau_nm"], dtype=float)
            elif c["kind"] == "drive_fault":
                self._live_faults.append(int(c["leg"]))
            self.live_applied.append({**c, "t_applied": t})

    def _on_setpoints(self, can_id: int, data: bytearray, ts: float) -> None:
        if self.k > 0:
            self.history_u[self.k - 1] = self.machine.inputs

    def caught_up(self, k: int, timeout_s: float) -> bool:
        """Wait until this side has taken SYNC ``k`` (every row before it
        recorded whole), at most ``timeout_s``; whether it has."""
        end = time.monotonic() + timeout_s
        while self.k <= k and not self.done.is_set() and time.monotonic() < end:
            time.sleep(0.001)
        return self.k > k

    def known_row(self) -> int | None:
        """See :func:`known_row`."""
        return known_row(self.progress)

    def stop(self) -> None:
        self.done.set()
        if self._notifier is not None:
            self._notifier.stop()
        if self._ticker is not None:
            self._ticker.join(timeout=1.0)
        self.raw.shutdown()


def acceptance_filters(drive_ids: tuple[int, ...], fd: bool = False) -> list[CanFilter]:
    """python-can filters (11-bit identifiers, exact) for what the drives
    consume: NMT, SYNC, the master's heartbeat, and per drive its RPDO1 (on
    a CAN FD bus, ``fd``: the one setpoint frame for all) and SDO requests
    (any producer: a second one is what the drives detect)."""
    ids = [p.NMT_ID, p.SYNC_ID, p.HEARTBEAT_BASE + p.MASTER_NODE_ID]
    ids += p.setpoint_ids(drive_ids, fd)
    ids += [p.SDO_RX_BASE + n for n in drive_ids]
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]  # exact, 11-bit


def known_row(progress: np.ndarray) -> int | None:
    """The newest row of a drive side's history that is whole, given the
    SYNCs it has taken (``progress``, (1,)): a row's state is recorded at its
    SYNC and its inputs when that cycle's setpoints arrive, which is before
    the next SYNC on the bus; so after SYNC j every row before j is whole
    (row j's inputs may not be yet). None before that. (The master having
    all the TPDOs of a cycle proves nothing: a cycle's may be late ones of
    the cycle before, from a drive side a SYNC behind.)"""
    row = int(progress[0]) - 2
    return row if row >= 0 else None


def logged_states(x: np.ndarray, vapour_pressure_pa: float) -> np.ndarray:
    """States of a drive side's history as a log has them (a copy): the
    chambers' pressures, not their pressure states; a chamber with a vapour
    void is at the vapour pressure, as engine.closed_loop logs it (logged
    raw, a real-time run's chambers read down to -30 MPa at 100 Hz)."""
    from plant.model import S, chamber_pressures

    out = np.array(x, dtype=np.float64)
    out[:, S.pa : S.pb + 4] = chamber_pressures(out, vapour_pressure_pa)
    return out


def history_arrays(buf: Any, n_cycles: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The state (n + 1, STATE.size) and inputs (n + 1, N_INPUTS) a drive
    side records and the SYNCs it has taken (1,), as views of one buffer of
    :func:`history_bytes` bytes (state rows, input rows as float64, then the
    count as int64): a shared memory block both processes map."""
    x = np.ndarray((n_cycles + 1, STATE.size), dtype=np.float64, buffer=buf)
    u = np.ndarray((n_cycles + 1, N_INPUTS), dtype=np.float64, buffer=buf, offset=x.nbytes)
    taken = np.ndarray((1,), dtype=np.int64, buffer=buf, offset=x.nbytes + u.nbytes)
    return x, u, taken


def history_bytes(n_cycles: int) -> int:
    return 8 * ((n_cycles + 1) * (STATE.size + N_INPUTS) + 1)


TICK_S = 0.01
"""How often the drives' clocks tick between frames (their watchdogs' resolution), s."""


class _ScreenListener(can.Listener):
    def __init__(self, side: DriveSide) -> None:
        self.side = side

    def on_message_received(self, msg: can.Message) -> None:
        side = self.side
        with side.lock:
            now = side.clock()
            for d in side.drives:
                d.now = now  # a frame's time on the drive's clock (setpoint received at)
            screen(side.net, msg, side.screen, side.fd)


PROG = "python -m hil.drive_side"
READY = b"ready\n"
"""What the drive process sends on its report pipe once its drives listen."""
LOG_NAME = "drive_process.log"
LOG_KEEP_BYTES = 1 << 20
"""The drive process's output kept for its log, at most (the end of it), bytes."""
READY_WAIT_S = 600.0
"""Imports and kernels can be slow under emulation."""
END_WAIT_S = 60.0
"""How long the drive process may take to send its history and exit, s."""


class DriveProcessError(RuntimeError):
    """The drive process ended without its history, or failed: the plant of the
    run is unknown. hil.realtime attaches the master's figures and frames
    (``hil_summary``, ``hil_records``), so that its verdict is still written."""


@dataclass
class DriveHistory:
    """What the drive process sends at its end."""

    x: np.ndarray
    """(n + 1, 22): the machine's state at each SYNC."""
    u: np.ndarray
    """(n + 1, N_INPUTS): its inputs over each cycle."""
    holds: list[tuple[int, float, str, float]]
    """(node, s from the first SYNC, why, since) of each fail-safe hold the
    drives took; ``since``: when (same clock) the expired watchdog counted from."""
    final_states: list[int]
    """Each drive's device state at the end (hil.protocol STATE_*)."""
    live_applied: list[dict[str, Any]] = field(default_factory=list)
    """Each live change as it applied (DriveSide.live_applied)."""


def encode_history(side: DriveSide) -> bytes:
    """What the drive process sends at its end (an npz archive of DriveHistory)."""
    holds = side.fail_safe_events()
    out = io.BytesIO()
    np.savez(out, x=side.history_x, u=side.history_u,
             hold_node=np.array([h[0] for h in holds], dtype=np.int64),
             hold_t=np.array([h[1] - side.t_first_sync for h in holds]),
             hold_why=np.array([h[2] for h in holds], dtype=str),
             hold_since=np.array([h[3] - side.t_first_sync for h in holds]),
             final_state=np.array([d.state for d in side.drives], dtype=np.int64),
             live_applied=np.array([json.dumps(c) for c in side.live_applied],
                                   dtype=str))  # fmt: skip
    return out.getvalue()


def decode_history(data: bytes) -> DriveHistory:
    """The DriveHistory of :func:`encode_history`'s bytes; a DriveProcessError
    saying what they are otherwise (cut short, or not an npz archive)."""
    try:
        with np.load(io.BytesIO(data)) as h:
            cols = (h["hold_node"].tolist(), h["hold_t"].tolist(), h["hold_why"].tolist(),
                    h["hold_since"].tolist())  # fmt: skip
            return DriveHistory(
                h["x"], h["u"],
                [(int(n), float(t), str(w), float(s)) for n, t, w, s in zip(*cols, strict=True)],
                [int(s) for s in h["final_state"]],
                [json.loads(str(c)) for c in h["live_applied"]],
            )  # fmt: skip
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise DriveProcessError(f"{len(data)} bytes: {why}") from None


class DriveProcess:
    """The drive side as its own process (``python -m hil.drive_side``), two
    pipes to it: its report (READY, then the history at its end) and its
    output (stdout and stderr, read by a thread into memory as it comes, so
    that a chatty drive process never blocks on a full pipe)."""

    def __init__(self, scenario: Scenario, bus_spec: str, scenario_file: Path,
                 fd: bool = False, shm_name: str | None = None) -> None:  # fmt: skip
        """``shm_name``: a live view's run, the history recorded into that
        shared memory (:func:`history_arrays`) and live changes taken from
        the process's stdin (``self.proc.stdin``)."""
        report_r, report_w = os.pipe()
        out_r, out_w = os.pipe()
        args = ["--bus", bus_spec, "--scenario", str(scenario_file),
                "--rate", str(1 / scenario.period_s), "--duration", str(scenario.duration_s),
                "--report-fd", str(report_w), *(["--fd"] if fd else []),
                *(["--live-shm", shm_name] if shm_name is not None else [])]  # fmt: skip
        # The same code as this process's, wherever it is started from (a
        # relative PYTHONPATH would resolve against another working folder).
        here = str(Path(__file__).resolve().parents[1])
        path = os.pathsep.join(x for x in (here, os.environ.get("PYTHONPATH", "")) if x)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "hil.drive_side", *args],
                stdin=subprocess.DEVNULL if shm_name is None else subprocess.PIPE,
                stdout=out_w, stderr=out_w, pass_fds=(report_w,),
                env={**os.environ, "PYTHONPATH": path},
            )  # fmt: skip
        except BaseException:
            for f in (report_r, out_r):
                os.close(f)
            raise
        finally:
            os.close(report_w)
            os.close(out_w)
        self._report = report_r
        self._output = bytearray()
        self._dropped = 0
        self._reader = threading.Thread(target=self._read_output, args=(out_r,), daemon=True,
                                        name="drive-process-output")  # fmt: skip
        self._reader.start()
        self.log_error: WriteError | None = None
        """Why ``drive_process.log`` could not be written (a full disk), if so."""

    def _read_output(self, fd: int) -> None:
        with os.fdopen(fd, "rb", buffering=0) as f:
            while chunk := f.read(65536):
                self._output += chunk
                if len(self._output) > LOG_KEEP_BYTES:
                    cut = len(self._output) - LOG_KEEP_BYTES
                    del self._output[:cut]
                    self._dropped += cut

    def last_line(self) -> str:
        """The last line the drive process printed (its error, when it failed)."""
        lines = bytes(self._output).decode("utf-8", "replace").strip().splitlines()
        return lines[-1].strip() if lines else "(it printed nothing)"

    def wait_ready(self, timeout_s: float = READY_WAIT_S) -> None:
        """Until the drive process's drives listen; a StartupError if it ends or hangs first."""
        got, deadline = b"", time.monotonic() + timeout_s
        while got != READY:
            if time.monotonic() > deadline:
                self.proc.kill()
                self.proc.wait()
                self.close()
                raise StartupError(f"the drive process did not get ready within {timeout_s:g} s")
            if select.select([self._report], [], [], 0.05)[0]:
                chunk = os.read(self._report, len(READY) - len(got))
                if not chunk:  # it exited
                    status = self.proc.wait()
                    self.close()
                    raise StartupError(f"the drive process exited with status {status}: "
                                       f"{self.last_line()}")  # fmt: skip
                got += chunk
                if not READY.startswith(got):  # not this process's protocol
                    self.proc.kill()
                    self.proc.wait()
                    self.close()
                    raise StartupError(f"the drive process sent {got!r}, not {READY!r}")

    def finish(self, log_dir: Path | None = None) -> DriveHistory:
        """End the drive process (SIGTERM: the run is over) and take its history.
        Its output, if any, goes to ``log_dir/drive_process.log`` first
        (``log_error`` says why not); a DriveProcessError if it sent no
        history or failed."""
        if self.proc.poll() is None:
            self.proc.terminate()
        data, deadline = bytearray(), time.monotonic() + END_WAIT_S
        while time.monotonic() < deadline:
            if select.select([self._report], [], [], 0.1)[0]:
                chunk = os.read(self._report, 1 << 20)
                if not chunk:
                    break
                data += chunk
        try:  # it closed the pipe: it is exiting (or hangs there)
            status = self.proc.wait(timeout=max(0.0, deadline - time.monotonic()) + 1.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            status = self.proc.wait()
        self.close()
        self.log_error = self._save_log(log_dir)
        kept = log_dir is not None and self._output and self.log_error is None
        where = f" (its output in {log_dir / LOG_NAME})" if kept and log_dir else ""
        if status != 0:
            raise DriveProcessError(
                f"the drive process failed (exit status {status}): {self.last_line()}{where}"
            )
        try:
            return decode_history(bytes(data))
        except DriveProcessError as exc:
            raise DriveProcessError(f"the drive process ended without sending its history "
                                    f"({exc}){where}") from None  # fmt: skip

    def close(self) -> None:
        """Close the report pipe and let the output thread finish (the process has ended)."""
        if self._report >= 0:
            os.close(self._report)
            self._report = -1
        self._reader.join(timeout=5.0)

    def _save_log(self, log_dir: Path | None) -> WriteError | None:
        if log_dir is None or not self._output:
            return None
        head = f"[the first {self._dropped} bytes left out]\n".encode() if self._dropped else b""
        try:
            write_bytes_atomic(log_dir / LOG_NAME, head + bytes(self._output))
        except WriteError as exc:
            return exc
        return None


SYNC_GONE_S = 5.0
"""Wall-clock time without a SYNC, once SYNCs came, after which the drive
process ends (the master ended the run without asking, or was stopped)."""


def _master_gone(report: select.poll) -> bool:
    """Whether the master closed its end of the report pipe (it ended or
    died): the write end of a pipe without a reader polls POLLERR."""
    return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in report.poll(0))


def _send(report: io.BufferedWriter, data: bytes) -> bool:
    """Write to the master's report pipe; False when the master is gone."""
    try:
        report.write(data)
        report.flush()
        return True
    except (BrokenPipeError, ValueError):
        return False


def _drives_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog=PROG)
    ap.add_argument("--bus", required=True)
    ap.add_argument("--scenario", type=Path)
    ap.add_argument("--rate", type=float, required=True)
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--report-fd", type=int, required=True,
                    help="pipe to the master: READY once the drives listen, the history at "
                    "the end")  # fmt: skip
    ap.add_argument("--fd", action="store_true", help="a CAN FD bus (its PDO mapping)")
    ap.add_argument("--live-shm", metavar="NAME",
                    help="a live view's run: record the history into this shared memory "
                    "(history_arrays' layout) and take live changes from stdin")  # fmt: skip
    args = ap.parse_args(argv)
    report = os.fdopen(args.report_fd, "wb")
    sc, base = load_scenario(args.scenario)
    sc = dataclasses.replace(sc, period_s=1 / args.rate, duration_s=args.duration)
    shm = None
    if args.live_shm:
        from multiprocessing import resource_tracker, shared_memory

        shm = shared_memory.SharedMemory(args.live_shm)
        # Python 3.11 registers a block it attaches to as if this process had
        # made it, and would unlink it at exit: the master owns it.
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    side = DriveSide(
        args.bus, sc, str(base), args.fd,
        history=None if shm is None else history_arrays(shm.buf, sc.n_cycles),
        changes_fd=sys.stdin.fileno() if shm is not None else None,
    )  # fmt: skip

    # The master ends the run: a Ctrl-C reaches the whole process group, and
    # the master, stopping between two cycles, still wants the history so
    # far; it asks with SIGTERM.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: side.done.set())
    side.start()
    _send(report, READY)
    # Before the first SYNC the drives wait as long as their master is there:
    # its start-up has its own bound (hil.realtime.STARTUP_POLLS), which a
    # fixed wait here (it was 30 s) could undercut on a slow machine.
    master = select.poll()
    master.register(report.fileno(), select.POLLOUT)
    last = time.monotonic()
    seen = 0
    while not side.done.is_set():
        time.sleep(0.05)
        if side.k != seen:
            seen, last = side.k, time.monotonic()
        elif time.monotonic() - last > SYNC_GONE_S and seen > 0:
            break
        elif _master_gone(master):
            print_error(PROG, f"the master closed its report pipe after {side.k} SYNC(s)")
            break
    side.stop()
    sent = _send(report, encode_history(side))
    try:
        report.close()
    except OSError:  # the master is gone: nobody to tell
        sent = False
    if side.error is not None:
        print_error(PROG, f"the drive side failed at SYNC {side.k}: {side.error!r}")
        return 1
    return 0 if sent else 1  # (the live view's block is unmapped at exit)


if __name__ == "__main__":
    sys.exit(_drives_main(sys.argv[1:]))
