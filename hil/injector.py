"""The ``[[hil.faults]]`` a real-time run can apply, and the injector that
sends the attacks among them.

A real-time run has no bus model: its frames cross a python-can virtual
bus or a SocketCAN channel as they are sent, so nothing can drop, delay,
corrupt or shorten them on the way, make a drive silent or bus-off, or
let a babbling node win arbitration (a virtual bus and vcan have none).
What it can do honestly:

* ``silent`` and ``bus_off`` of the master (node 0, every identifier):
  the master itself stops sending (and, bus-off, hearing) in the window
  (hil.realtime._Master);
* the attacks that are frames of another node at given times: ``foreign``,
  ``nmt``, ``sdo_write`` and ``spoof`` with ``period_s`` > 0 (a second
  producer of the forged frame). :class:`Injector` sends them from a bus
  connection of its own on the run's channel (a thread of the master's
  process; over SocketCAN its own socket), at their times on the wall
  clock from the run's t = 0 (the first SYNC), and hears the bus for the
  frames a spoof copies.

:func:`realtime_refusal` says why any other fault cannot be applied;
``hvsc hil --mode realtime`` and :func:`hil.realtime.run_realtime` refuse
such a scenario before anything starts (:func:`check_realtime_faults`).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import threading
import time
from collections.abc import Sequence
from typing import Any

import can

from engine.hil_params import BusFault
from hil import protocol as p
from hil.buses import open_bus
from hil.busmodel import foreign_frame, heard_setpoint, one_shot_frame, second_producer_frame
from plant.config import ParameterError

INJECTED_KINDS = ("foreign", "nmt", "sdo_write", "spoof")
"""Fault kinds the real-time injector sends (spoof: with ``period_s`` > 0)."""
MIN_PERIOD_S = 1e-4
"""The shortest ``period_s`` of a periodic attack in real time: a thread
sends at most 10 000 frames/s (the lockstep bus model takes 10 us, its
transmit queue dropping what the bus cannot carry)."""
NO_FRAME_ID = 0x1FFFFFFF
"""The (extended) identifier an injector that hears nothing filters for."""
WAIT_S = 0.05
"""Longest wait of the injector thread between looks at its stop flag."""

REALTIME_APPLIES = (
    "real time applies silent and bus_off of the master (node 0, cob_id -1) and injects "
    f"foreign, nmt, sdo_write and spoof with period_s >= {MIN_PERIOD_S * 1e6:g} us; "
    "the rest needs --mode lockstep"
)


def realtime_refusal(f: BusFault) -> str | None:
    """Why a real-time run cannot apply fault ``f`` (None: it can)."""
    if f.kind in ("drop", "delay", "corrupt", "wrong_dlc"):
        return "changing frames on the wire is the lockstep bus model's"
    if f.kind in ("silent", "bus_off"):
        if f.node != 0:
            what = "every node" if f.node < 0 else "a drive"
            return f"{what} {f.kind.replace('_', '-')} needs the lockstep bus model"
        if f.cob_id >= 0:
            return f"the master goes {f.kind.replace('_', '-')} for all its frames, not one cob_id"
        return None
    if f.kind == "babble":
        return "a babbling node wins arbitration only in the lockstep bus model (a virtual bus or vcan has none)"  # noqa: E501
    if f.kind == "spoof" and f.period_s == 0:
        return "altering every real frame on its way (period_s = 0) is the lockstep bus model's"
    if f.kind in ("foreign", "spoof") and f.period_s < MIN_PERIOD_S:
        return f"period_s {f.period_s:g} s is below real time's {MIN_PERIOD_S * 1e6:g} us"
    return None


def check_realtime_faults(faults: Sequence[BusFault]) -> None:
    """Refuse the first fault a real-time run cannot apply.

    Raises
    ------
    ParameterError
        naming ``hil.faults[i]``, its kind and node, why, and what real time applies.
    """
    for i, f in enumerate(faults):
        why = realtime_refusal(f)
        if why is not None:
            raise ParameterError(
                f"hil.faults[{i}]",
                f'kind "{f.kind}", node {f.node}: --mode realtime cannot apply it ({why}); '
                f"{REALTIME_APPLIES}",
            )


def injected(faults: Sequence[BusFault]) -> list[tuple[int, BusFault]]:
    """The faults (with their index) the injector sends."""
    return [(i, f) for i, f in enumerate(faults) if f.kind in INJECTED_KINDS]


@dataclasses.dataclass
class _Sent:
    """What the injector did for one fault."""

    index: int
    kind: str
    frames: int = 0
    skipped: int = 0
    """Periodic frames not sent: the thread woke more than a period late, or after ``end_s``."""
    first_s: float | None = None
    last_s: float | None = None
    """Run times (s, the wall clock from t = 0: frames.log's) of the first and last frame sent."""
    first_cycle_s: float | None = None
    last_cycle_s: float | None = None
    """The cycles they went out in (the time of the cycle's SYNC on the run's
    schedule, which hil.json's events use): behind ``first_s``/``last_s``
    by the schedule's slips (a machine that stalled the master)."""

    def summary(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _frames_in_window(f: BusFault) -> int:
    """How many times ``start_s + n * period_s`` lie before ``end_s``."""
    return max(0, math.ceil((f.end_s - f.start_s) / f.period_s))


class Injector:
    """The outside node of a real-time run: its own connection to the run's
    bus, and a thread that sends the injected faults' frames at their times
    (perf_counter ``t0`` + the fault's time in the run).

    Periodic frames (foreign, spoof) go out every ``period_s`` from
    ``start_s`` until ``end_s``; a frame the thread could send only more
    than a period late, or at ``end_s`` or after, is skipped and counted
    (the schedule is kept, not caught up in a burst, and the window ends
    when it says). ``nmt`` and ``sdo_write`` go out once at
    ``start_s``. A foreign range sends its identifiers in turn; a spoof
    forges the last real frame of its identifier the injector heard (with
    ``spoof_copy = "setpoint"`` also the master's last setpoint to that
    drive), nothing before the first.
    """

    def __init__(self, bus_spec: str, faults: Sequence[BusFault], fd_bus: bool) -> None:
        self.faults = injected(faults)
        self.fd_bus = fd_bus
        fd = fd_bus or any(f.frame_format == "fd" for _, f in self.faults)
        self.bus = open_bus(bus_spec, fd)
        self.sent = {i: _Sent(i, f.kind) for i, f in self.faults}
        self.log: list[tuple[int, float, can.Message, bytes | None]] = []
        """(fault index, run time s, frame, the real payload a spoof forged) of each frame sent."""
        self.heard: dict[int, bytes] = {}
        """The last payload heard on each identifier a spoof needs."""
        self._listen = self._listened_ids()
        # In the kernel over SocketCAN (python-can filters a virtual bus's
        # frames itself): only what a spoof copies; none, an extended
        # identifier no node of the run sends.
        self.bus.set_filters(
            [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._listen)]
            or [{"can_id": NO_FRAME_ID, "can_mask": 0x1FFFFFFF, "extended": True}]
        )
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0 = 0.0
        self.cycle_s = 0.0
        """The run's current cycle (its SYNC's time on the schedule), set by the control loop."""

    def _listened_ids(self) -> set[int]:
        ids: set[int] = set()
        for _, f in self.faults:
            if f.kind == "spoof":
                ids.add(f.cob_id)
                if f.spoof_copy == "setpoint":
                    ids.add(p.SETPOINTS_FD_ID if self.fd_bus else p.RPDO1_BASE + (f.cob_id & 0x7F))
        return ids

    def start(self, t0: float) -> None:
        """Send from now on, ``t0`` (perf_counter) being the run's t = 0."""
        self.t0 = t0
        self._thread = threading.Thread(target=self._run, name="hil-injector", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop sending (the thread ends within WAIT_S)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.bus.shutdown()

    def summary(self) -> list[dict[str, Any]]:
        return [s.summary() for s in self.sent.values()]

    # -- the thread -----------------------------------------------------------
    def _run(self) -> None:
        due: list[tuple[float, int, int]] = []  # (run time, fault index, frame number)
        by_index = dict(self.faults)
        for i, f in self.faults:
            if f.kind in ("nmt", "sdo_write") or _frames_in_window(f) > 0:
                heapq.heappush(due, (f.start_s, i, 0))
        try:
            while not self._stop.is_set():
                now = time.perf_counter() - self.t0
                if due and due[0][0] <= now:
                    t, i, n = heapq.heappop(due)
                    f = by_index[i]
                    if f.kind in ("foreign", "spoof"):
                        total = _frames_in_window(f)
                        late_by = int((now - t) // f.period_s)
                        if now >= f.end_s:  # the window is over: the rest is skipped
                            self.sent[i].skipped += total - n
                            continue
                        if late_by > 0:  # more than a period late: skip to the next
                            self.sent[i].skipped += min(late_by, total - n)
                            if n + late_by < total:
                                heapq.heappush(due, (f.start_s + (n + late_by) * f.period_s, i,
                                                     n + late_by))  # fmt: skip
                            continue
                        if n + 1 < total:
                            heapq.heappush(due, (f.start_s + (n + 1) * f.period_s, i, n + 1))
                    self._send(i, f, n)
                    continue
                left = (due[0][0] - now) if due else WAIT_S
                msg = self.bus.recv(min(max(left, 0.0), WAIT_S))  # also drains its queue
                if msg is not None and msg.arbitration_id in self._listen:
                    if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
                        self.heard[msg.arbitration_id] = bytes(msg.data)
        except BaseException as exc:  # noqa: BLE001  (reported by the run)
            self.error = exc

    def _send(self, i: int, f: BusFault, n: int) -> None:
        real = None
        if f.kind == "foreign":
            msg = self._foreign_frame(f, n)
        elif f.kind == "spoof":
            real = self.heard.get(f.cob_id)
            spoofed = self._spoof_frame(f, real)
            if spoofed is None:
                return  # nothing heard yet to forge
            msg = spoofed
        else:
            msg = one_shot_frame(f)
        t = time.perf_counter() - self.t0
        self.bus.send(msg)
        s = self.sent[i]
        s.frames += 1
        if s.first_s is None:
            s.first_s, s.first_cycle_s = t, self.cycle_s
        s.last_s, s.last_cycle_s = t, self.cycle_s
        self.log.append((i, t, msg, real))

    @staticmethod
    def _foreign_frame(f: BusFault, n: int) -> can.Message:
        last = f.cob_id_last if f.cob_id_last >= 0 else f.cob_id
        return foreign_frame(f, n % (last - f.cob_id + 1))

    def _spoof_frame(self, f: BusFault, real: bytes | None) -> can.Message | None:
        setpoint = heard_setpoint(self.heard, f.cob_id & 0x7F, self.fd_bus)
        return second_producer_frame(f, real, setpoint, self.fd_bus)
