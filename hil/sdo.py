"""A non-blocking SDO client (CiA 301 expedited download, expedited and
segmented upload) for the master.

canopen's own SDO client blocks its caller and waits on the wall clock,
which a lockstep run cannot have (its time is the simulation's). This one
only builds request frames, matches responses and times requests out by
the time its owner passes in, so the same code runs in lockstep (simulation
time) and in real time (wall clock). One request per node is in flight at
a time, as the protocol requires; further requests queue.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from hil import protocol as p

# Command specifiers (byte 0) of CiA 301.
_UPLOAD_INIT = 0x40
_UPLOAD_SEGMENT = 0x60
_ABORT = 0x80
_DOWNLOAD_INIT_RESPONSE = 0x60


@dataclass
class SdoJob:
    """One SDO transfer; ``done`` is called with the job once it ends."""

    node: int
    index: int
    subindex: int
    write: bytes | None = None
    """Bytes to download (expedited, 1-4), or None for an upload."""
    done: Callable[[SdoJob], None] | None = None
    result: bytes | None = None
    error: str | None = None
    sent_at: float = 0.0
    tries: int = 0
    _buffer: bytearray | None = None
    _toggle: int = 0

    @property
    def value(self) -> int:
        """The uploaded bytes as an unsigned little-endian integer."""
        return int.from_bytes(self.result or b"", "little")


class SdoClient:
    """Queues SDO jobs per node, sends them through ``send(cob_id, data)``."""

    def __init__(
        self,
        send: Callable[[int, bytes], None],
        timeout_s: float = 0.05,
        retries: int = 2,
        backoff: float = 1.0,
    ) -> None:
        self.send = send
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff = backoff
        """Each retry waits ``backoff`` times longer than the try before: a
        server on a loaded bus (or a starved machine) that answers late is
        given the time, instead of being asked again as fast as it lags.
        A late answer to an earlier try is taken (the same object)."""
        self._queue: dict[int, deque[SdoJob]] = {}
        self._active: dict[int, SdoJob] = {}
        self.timeouts = 0
        self.aborts = 0

    def upload(
        self, node: int, index: int, subindex: int = 0, done: Callable[[SdoJob], None] | None = None
    ) -> SdoJob:
        return self._add(SdoJob(node, index, subindex, None, done))

    def download(
        self,
        node: int,
        index: int,
        subindex: int,
        data: bytes,
        done: Callable[[SdoJob], None] | None = None,
    ) -> SdoJob:
        if not 1 <= len(data) <= 4:
            raise ValueError("expedited download carries 1-4 bytes")
        return self._add(SdoJob(node, index, subindex, bytes(data), done))

    def _add(self, job: SdoJob) -> SdoJob:
        self._queue.setdefault(job.node, deque()).append(job)
        return job

    def busy(self, node: int | None = None) -> bool:
        if node is not None:
            return node in self._active or bool(self._queue.get(node))
        return bool(self._active) or any(self._queue.values())

    def cancel(self, node: int) -> None:
        """Forget every job of a node (it rebooted: its server forgot them too)."""
        self._active.pop(node, None)
        self._queue.pop(node, None)

    def expects(self, node: int) -> bool:
        """Whether a response from ``node``'s server is awaited."""
        return node in self._active

    def poll(self, now: float) -> None:
        """Time out overdue requests (retrying them) and start queued ones."""
        for node, job in list(self._active.items()):
            window = self.window_s(job.tries)
            if now - job.sent_at > window + 1e-12:
                if job.tries <= self.retries:
                    self._start(job, now)
                else:
                    self.timeouts += 1
                    waited = sum(self.window_s(k) for k in range(1, job.tries + 1))
                    self._finish(
                        job,
                        f"no SDO response from node {node} to {job.tries} tries "
                        f"within {waited * 1e3:g} ms",
                    )
        for node, q in self._queue.items():
            if q and node not in self._active:
                self._start(q.popleft(), now)

    def patience_s(self) -> float:
        """How long a request waits for its answer over all its tries, s: how
        late a server may answer before it is given up."""
        return sum(self.window_s(k) for k in range(1, self.retries + 2))

    def window_s(self, tries: int) -> float:
        """How long the ``tries``-th try of a request waits for its answer, s."""
        return self.timeout_s * self.backoff ** max(0, tries - 1)

    def _start(self, job: SdoJob, now: float) -> None:
        job.tries += 1
        job.sent_at = now
        job._buffer, job._toggle = None, 0
        self._active[job.node] = job
        mux = job.index.to_bytes(2, "little") + bytes([job.subindex])
        if job.write is None:
            frame = bytes([_UPLOAD_INIT]) + mux + bytes(4)
        else:
            n = 4 - len(job.write)
            frame = bytes([0x23 | (n << 2)]) + mux + job.write + bytes(n)
        self.send(p.SDO_RX_BASE + job.node, frame)

    def _finish(self, job: SdoJob, error: str | None = None) -> None:
        job.error = error
        self._active.pop(job.node, None)
        if job.done is not None:
            job.done(job)

    def on_response(self, node: int, data: bytes, now: float) -> bool:
        """Handle a frame from ``node``'s SDO server; False when nobody asked for it."""
        job = self._active.get(node)
        if job is None or len(data) != 8:
            return False
        cs = data[0]
        mux = job.index.to_bytes(2, "little") + bytes([job.subindex])
        if cs == _ABORT:
            # An abort names the object of the transfer it ends: one for another
            # object answers another client's request (a shared bus), not ours.
            if data[1:4] != mux:
                return False
            self.aborts += 1
            code = int.from_bytes(data[4:8], "little")
            self._finish(job, f"SDO abort 0x{code:08X} from node {node}")
            return True
        if job._buffer is not None:  # a segmented upload in progress
            if cs & 0xE0 != 0x00 or (cs >> 4) & 1 != job._toggle:
                return False
            n = (cs >> 1) & 0x07
            job._buffer += data[1 : 8 - n]
            if cs & 0x01:
                job.result = bytes(job._buffer)
                self._finish(job)
            else:
                job._toggle ^= 1
                job.sent_at = now
                self.send(
                    p.SDO_RX_BASE + node, bytes([_UPLOAD_SEGMENT | (job._toggle << 4)]) + bytes(7)
                )
            return True
        if data[1:4] != mux:
            return False
        if job.write is not None:
            if cs != _DOWNLOAD_INIT_RESPONSE:
                return False
            self._finish(job)
            return True
        if cs & 0xE0 != 0x40:
            return False
        expedited, sized = cs & 0x02, cs & 0x01
        if expedited:
            n = (cs >> 2) & 0x03 if sized else 0
            job.result = bytes(data[4 : 8 - n])
            self._finish(job)
        else:
            job._buffer, job._toggle = bytearray(), 0
            job.sent_at = now
            self.send(p.SDO_RX_BASE + node, bytes([_UPLOAD_SEGMENT]) + bytes(7))
        return True


def is_download_request(data: bytes) -> tuple[int, int] | None:
    """(index, subindex) when ``data`` starts an SDO download (a write), else None."""
    if len(data) == 8 and data[0] >> 5 == 1:
        return int.from_bytes(data[1:3], "little"), data[3]
    return None
