"""Classic-CAN bus model and fault injection around any python-can bus.

``ModeledBus`` is a ``can.BusABC`` that wraps a real bus (virtual, SocketCAN,
...). Its frames do not go out at once: they go to the segment's
``Arbiter``, which puts them on the wire one at a time in simulated bus
time: each frame occupies the bus for its length with worst-case bit
stuffing at the configured bitrate, and among the frames pending when the
bus falls idle the lowest identifier wins arbitration. The arbiter counts
the busy time (bus load), timestamps deliveries, records every frame, and
applies the configured faults on the way.

Faults (``BusFault``), each for a time window and optionally one node or
one identifier: drop (probability, burst), delay (+ jitter), payload
corruption, wrong DLC, a node falling silent, a babbling node flooding a
high-priority identifier, bus-off of a node for a period.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Any

import can

from hil.params import BusFault
from hil.protocol import frame_bits
from plant.config import require_positive


@dataclass(frozen=True)
class BusParams:
    bitrate: float = 1e6
    faults: tuple[BusFault, ...] = field(default_factory=tuple)
    seed: int = 0

    def __post_init__(self) -> None:
        require_positive("bitrate", self.bitrate)


@dataclass
class FrameRecord:
    """One frame as it crossed (or failed to cross) the bus."""

    t_submit: float
    t_start: float
    t_end: float
    cob_id: int
    data: bytes
    node: int
    fate: str  # "ok", "dropped", "corrupted", "wrong_dlc", "delayed", "babble"


def node_of(cob_id: int, from_controller: bool) -> int:
    if from_controller:
        return 0
    return cob_id & 0x7F


class _WireMessage(can.Message):
    """A delivered frame. python-can's virtual bus deep-copies every frame
    for every receiver, and the generic deep copy of a Message is its most
    expensive step in a lockstep run; this copy is exact and several times
    cheaper."""

    __slots__ = ()

    def __deepcopy__(self, memo: Any) -> can.Message:
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            channel=self.channel,
            dlc=self.dlc,
            data=bytes(self.data),
            check=False,
        )


class Arbiter:
    """Shared wire of one simulated bus segment (single process)."""

    def __init__(self, params: BusParams | None = None) -> None:
        self.params = params or BusParams()
        self.rng = random.Random(self.params.seed)
        self.bus_free_s = 0.0
        self.busy_s = 0.0
        self.t0: float | None = None
        # (ready time, identifier, submission order, message, target bus, node, fate)
        self._pending: list[tuple[float, int, int, Any, Any, int, str]] = []
        self._seq = 0
        self.records: list[FrameRecord] = []
        self._burst_left: dict[int, int] = {}
        self.passthrough = True
        self.counts: dict[str, int] = {}

    def _record(
        self, t_submit: float, start: float, end: float, msg: can.Message, node: int, fate: str
    ) -> None:
        self.records.append(
            FrameRecord(t_submit, start, end, msg.arbitration_id, bytes(msg.data), node, fate)
        )

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def submit(self, target: ModeledBus, msg: can.Message, now: float) -> None:
        node = node_of(msg.arbitration_id, target.is_controller)
        if self.passthrough:
            target.inner.send(msg)
            return
        ready = now
        fate = "ok"
        for f in self.params.faults:
            if not f.applies(now, node, msg.arbitration_id):
                continue
            if f.kind in ("silent", "bus_off"):
                self._record(now, now, now, msg, node, f.kind)
                self._count(f.kind)
                return
            if f.kind == "drop":
                left = self._burst_left.get(id(f), 0)
                if left > 0 or self.rng.random() < f.probability:
                    self._burst_left[id(f)] = (left if left > 0 else f.burst) - 1
                    self._record(now, now, now, msg, node, "dropped")
                    self._count("dropped")
                    return
            elif f.kind == "delay":
                ready += f.delay_s + f.jitter_s * self.rng.random()
                fate = "delayed"
            elif f.kind == "corrupt" and msg.dlc and self.rng.random() < f.probability:
                data = bytearray(msg.data)
                k = self.rng.randrange(len(data))
                data[k] ^= 1 << self.rng.randrange(8)
                msg = can.Message(
                    arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False
                )
                fate = "corrupted"
                self._count("corrupted")
            elif f.kind == "wrong_dlc" and msg.dlc and self.rng.random() < f.probability:
                msg = can.Message(
                    arbitration_id=msg.arbitration_id,
                    data=bytes(msg.data[:-1]),
                    is_extended_id=False,
                )
                fate = "wrong_dlc"
                self._count("wrong_dlc")
        self._seq += 1
        self._pending.append((ready, msg.arbitration_id, self._seq, msg, target, node, fate))

    def babble(self, now: float, until: float) -> None:
        """Babbling nodes fill the bus between now and ``until`` with their identifier."""
        for f in self.params.faults:
            if f.kind != "babble" or not f.applies(now, f.node if f.node >= 0 else 0, f.babble_id):
                continue
            bits = frame_bits(8)
            t = max(self.bus_free_s, now)
            n = 0
            while t < until:
                t += bits / self.params.bitrate
                n += 1
            self.busy_s += t - max(self.bus_free_s, now)
            self.bus_free_s = t
            self.counts["babble"] = self.counts.get("babble", 0) + n
            self.records.append(
                FrameRecord(now, now, t, f.babble_id, bytes(8), f.node, f"babble x{n}")
            )

    def flush(self, until: float | None = None) -> list[FrameRecord]:
        """Put pending frames on the wire in arbitration order; deliver those
        whose transmission ends by ``until`` (all if None)."""
        delivered = []
        bitrate = self.params.bitrate
        while self._pending:
            # Among frames ready when the bus is free, the lowest identifier wins.
            free = self.bus_free_s
            ready = [e for e in self._pending if e[0] <= free]
            if ready:
                entry = min(ready, key=lambda e: (e[1], e[2]))
            else:
                entry = min(self._pending, key=lambda e: (e[0], e[1], e[2]))
            ready_t, cob, _, msg, target, node, fate = entry
            start = max(free, ready_t)
            end = start + frame_bits(msg.dlc) / bitrate
            if until is not None and end > until + 1e-12:
                break
            self._pending.remove(entry)
            self.bus_free_s = end
            self.busy_s += end - start
            if self.t0 is None:
                self.t0 = start
            msg.timestamp = end
            msg.__class__ = _WireMessage
            target.inner.send(msg)
            rec = FrameRecord(ready_t, start, end, cob, bytes(msg.data), node, fate)
            self.records.append(rec)
            delivered.append(rec)
        return delivered

    def load(self, now: float) -> float:
        if self.t0 is None or now <= self.t0:
            return 0.0
        return self.busy_s / (now - self.t0)


class ModeledBus(can.BusABC):
    """A python-can bus whose transmissions go through a segment's Arbiter."""

    def __init__(
        self,
        inner: can.BusABC,
        arbiter: Arbiter,
        is_controller: bool,
        clock: Any = None,
        **kwargs: Any,
    ) -> None:
        self.inner = inner
        self.arbiter = arbiter
        self.is_controller = is_controller
        self.clock = clock or (lambda: 0.0)
        self.channel_info = f"modeled({inner.channel_info})"
        super().__init__(channel=self.channel_info, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.arbiter.submit(self, msg, self.clock())

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()
