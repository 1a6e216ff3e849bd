"""Opening python-can buses from a ``--bus`` spec, and the drive side's
screen in front of canopen.

canopen's ``Network.notify`` knows only identifiers: it would hand a 29-bit,
remote or CAN FD frame on a drive's identifier to the drive as if it were
the protocol's frame. Every frame for the emulated drives passes
:func:`screen` first.
"""

from __future__ import annotations

import copy
import os
import re
import socket
import time
from dataclasses import dataclass, field
from typing import Any

import can
import canopen

from hil import protocol as p


class BusSpecError(ValueError):
    """A ``--bus`` value that names no usable bus."""


def open_bus(spec: str, fd: bool = False) -> can.BusABC:
    """``virtual`` / ``virtual:NAME`` or ``socketcan:CHANNEL``; ``fd``: a CAN FD
    bus (a SocketCAN socket opened for FD frames; the virtual bus carries them
    anyway). For tests, not the command line: ``udp:PORT``, a bus between
    processes of this host without a CAN interface (:class:`HostUdpBus`)."""
    kind, _, channel = spec.partition(":")
    if kind == "virtual":
        return can.Bus(interface="virtual", channel=channel or "hvsc", preserve_timestamps=True)
    if kind == "udp":
        return HostUdpBus(int(channel), fd)
    if kind == "socketcan":
        if not channel:
            raise BusSpecError("socketcan needs a channel, e.g. --bus socketcan:vcan0")
        if not os.path.exists(f"/sys/class/net/{channel}"):
            raise BusSpecError(f"no CAN interface {channel!r} on this machine (see hvsc vcan)")
        try:
            bus = can.Bus(interface="socketcan", channel=channel, fd=fd)
        except (OSError, can.CanError) as exc:
            raise BusSpecError(f"cannot open socketcan:{channel}: {exc}") from None
        _enlarge_receive_queue(bus)
        return bus
    raise BusSpecError(f"unknown bus {spec!r}: use virtual[:NAME] or socketcan:CHANNEL")


def _udp_base() -> type:
    from can.interfaces.udp_multicast import UdpMulticastBus

    return UdpMulticastBus


class HostUdpBus(_udp_base()):  # type: ignore[misc]
    """python-can's UDP multicast bus kept on this host (TTL 0) and made to
    behave to its users as a SocketCAN socket does: it does not hear its own
    frames (python-can's hears them: each frame is tagged with its sender
    and the sender drops its own). So a real-time run's master and its drive
    process (two processes, as over vcan0) can be tested where no CAN
    interface exists; receive times are the kernel's, on the wall clock."""

    def __init__(self, port: int, fd: bool = False) -> None:
        super().__init__(channel=self.DEFAULT_GROUP_IPv4, port=port, hop_limit=0, fd=fd)
        self._tag = f"hvsc-{os.getpid()}-{id(self):x}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        tagged = copy.copy(msg)
        tagged.channel = self._tag
        super().send(tagged, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if end is None else max(0.0, end - time.monotonic())
            msg, filtered = super()._recv_internal(left)
            if msg is None or msg.channel != self._tag:  # (own frames skipped, then the next)
                if msg is not None:
                    msg.channel = None
                return msg, filtered


RECEIVE_QUEUE_BYTES = 8 << 20
"""Socket receive buffer asked for on a SocketCAN bus: about 10 000 frames
(the kernel charges each one its buffer overhead), so that a pause of the
reading process beside a flooding node does not drop the protocol's frames."""
SO_RCVBUFFORCE = 33  # Linux; beyond net.core.rmem_max, with CAP_NET_ADMIN


def _enlarge_receive_queue(bus: can.BusABC) -> None:
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return
    for option in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, RECEIVE_QUEUE_BYTES)
            return
        except OSError:  # not permitted: the plain option, capped at rmem_max
            continue


ARPHRD_CAN = 280
"""Link type of a CAN interface in /sys/class/net/NAME/type (linux/if_arp.h)."""


def _link_type(channel: str) -> int | None:
    try:
        with open(f"/sys/class/net/{channel}/type") as fh:
            return int(fh.read())
    except (OSError, ValueError):
        return None


def check_bus_spec(spec: str) -> None:
    """Raise BusSpecError for a spec that cannot work, without opening it."""
    kind, _, channel = spec.partition(":")
    if kind == "virtual":
        return
    if kind == "socketcan":
        if not channel:
            raise BusSpecError("socketcan needs a channel, e.g. --bus socketcan:vcan0")
        if not re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,14}", channel) or channel == "..":
            raise BusSpecError(f"{channel!r} is not a network interface name")
        if not os.path.exists(f"/sys/class/net/{channel}"):
            raise BusSpecError(f"no CAN interface {channel!r} on this machine (see hvsc vcan)")
        if _link_type(channel) not in (None, ARPHRD_CAN):
            raise BusSpecError(f"{channel!r} is a network interface, not a CAN one")
        return
    raise BusSpecError(f"unknown bus {spec!r}: use virtual[:NAME] or socketcan:CHANNEL")


CANFD_MTU = 72
"""MTU of a Linux CAN interface that carries CAN FD frames (``ip link set vcan0 mtu 72``)."""


def check_fd_bus_spec(spec: str) -> None:
    """Raise BusSpecError for a SocketCAN interface that cannot carry CAN FD
    frames (``[hil] bus = "fd"``); call after :func:`check_bus_spec`."""
    kind, _, channel = spec.partition(":")
    if kind != "socketcan":
        return
    try:
        mtu = int(open(f"/sys/class/net/{channel}/mtu").read())
    except (OSError, ValueError):
        return
    if mtu < CANFD_MTU:
        raise BusSpecError(
            f"{channel!r} carries classic CAN only (mtu {mtu}); CAN FD needs mtu {CANFD_MTU}: "
            f"ip link set {channel} mtu {CANFD_MTU}"
        )


_DLC = {cid: n for cid in range(0x800) if (n := p.expected_dlc(cid)) is not None}
_DLC_FD = {cid: n for cid in range(0x800) if (n := p.expected_dlc(cid, True)) is not None}


@dataclass
class ScreenCounts:
    """Frames the drive side did not hand to canopen, by reason."""

    counts: dict[str, int] = field(default_factory=dict)

    def add(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def protocol_message(cob_id: int, data: bytes, fd_bus: bool = False) -> can.Message:
    """The frame the protocol sends on ``cob_id``: a CAN FD frame with the
    bit-rate switch on :data:`hil.protocol.FD_IDS` of an FD bus (``fd_bus``),
    a classic 11-bit data frame elsewhere."""
    fd = fd_bus and cob_id in p.FD_IDS
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                       is_fd=fd, bitrate_switch=fd)  # fmt: skip


class FdNetwork(canopen.Network):
    """A canopen network on a real bus that sends the protocol's PDOs as CAN
    FD frames (``fd_bus``; canopen's own ``send_message`` sends classic ones)."""

    def __init__(self, bus: can.BusABC, fd_bus: bool) -> None:
        super().__init__(bus)
        self.fd_bus = fd_bus

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if remote or not self.fd_bus:
            super().send_message(can_id, data, remote)
            return
        if self.bus is None:
            raise RuntimeError("Not connected to CAN bus")
        msg = protocol_message(can_id, bytes(data), True)
        with self.send_lock:
            self.bus.send(msg)
        self.check()


def screen(net: canopen.Network, msg: Any, counts: ScreenCounts, fd: bool = False) -> bool:
    """Hand one frame to the drives' canopen network if it is a frame of the
    format (classic 11-bit data, or CAN FD on an FD bus's PDO identifiers,
    ``fd``) and length the protocol uses for its identifier (``msg``: a
    ``can.Message`` or anything with its frame attributes); count it
    otherwise. A handler that fails on odd content is counted too. Never
    raises; returns whether the frame was handed on."""
    cid = msg.arbitration_id
    # protocol.frame_format_ok and expected_dlc, inline: every frame passes here.
    if (
        msg.is_extended_id
        or msg.is_remote_frame
        or msg.is_error_frame
        or bool(msg.is_fd) != (fd and cid in p.FD_IDS)
    ):
        counts.add("foreign")
        return False
    want = (_DLC_FD if fd else _DLC).get(cid)
    if want is not None and msg.dlc != want:
        counts.add("malformed")
        return False
    callbacks = net.subscribers.get(cid)
    if not callbacks:
        return True
    try:
        # canopen's Network.notify without its node scanner (unused here).
        data, t = bytearray(msg.data), msg.timestamp
        for callback in callbacks:
            callback(cid, data, t)
    except Exception:  # a malformed payload must never stop the drives
        counts.add("malformed")
        return False
    return True
