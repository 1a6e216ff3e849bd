"""A small Foxglove WebSocket client (the subset of the protocol the tests
and bench/live.py use), written from the protocol's specification on the
``websockets`` package: independent of the SDK that serves.

Text frames are JSON with an ``op``; binary frames start with an opcode
byte: 0x01 message data (u32 subscription id, u64 timestamp ns, payload),
0x02 service call request, 0x03 service call response (u32 service id, u32
call id, u32 encoding length, encoding, payload); little-endian.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
"""The SDK server speaks the Foxglove WebSocket protocol under this name
(its older name, foxglove.websocket.v1, is refused)."""


@dataclass
class Received:
    topic: str
    log_time: int
    data: bytes
    wall_ns: int


@dataclass
class FoxgloveClient:
    """Connects, subscribes to every channel and collects messages on a thread."""

    url: str
    read: bool = True
    """False: a client that never reads (a slow client)."""
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)
    services: dict[str, dict[str, Any]] = field(default_factory=dict)
    messages: list[Received] = field(default_factory=list)
    texts: list[dict[str, Any]] = field(default_factory=list)
    responses: dict[int, bytes] = field(default_factory=dict)
    subscribed: threading.Event = field(default_factory=threading.Event)
    closed: threading.Event = field(default_factory=threading.Event)

    def start(self) -> FoxgloveClient:
        # Entered by hand: the connection outlives this call (closed in close()).
        self.ws = connect(self.url, subprotocols=[SUBPROTOCOL], max_size=2**26).__enter__()
        self._subs: dict[int, int] = {}
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        try:
            while True:
                if not self.read and self.subscribed.is_set():
                    time.sleep(0.05)  # a slow client: never reads again
                    continue
                frame = self.ws.recv()
                now = time.time_ns()
                if isinstance(frame, str):
                    self._text(json.loads(frame))
                else:
                    self._binary(frame, now)
        except Exception:  # the server went away
            pass
        finally:
            self.closed.set()

    def _text(self, msg: dict[str, Any]) -> None:
        self.texts.append(msg)
        if msg["op"] == "advertise":
            subs = []
            for ch in msg["channels"]:
                self.channels[ch["id"]] = ch
                sid = len(self._subs) + 1
                self._subs[sid] = ch["id"]
                subs.append({"id": sid, "channelId": ch["id"]})
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            self.subscribed.set()
        elif msg["op"] == "advertiseServices":
            for s in msg["services"]:
                self.services[s["name"]] = s

    def _binary(self, frame: bytes, now: int) -> None:
        op = frame[0]
        if op == 0x01:
            sid, ts = struct.unpack_from("<IQ", frame, 1)
            topic = self.channels[self._subs[sid]]["topic"]
            self.messages.append(Received(topic, ts, bytes(frame[13:]), now))
        elif op == 0x03:
            _, call, n = struct.unpack_from("<III", frame, 1)
            self.responses[call] = bytes(frame[13 + n :])

    def call(self, service: str, request: dict[str, Any], call_id: int) -> None:
        sid = self.services[service]["id"]
        enc = b"json"
        payload = json.dumps(request).encode()
        self.ws.send(struct.pack("<BIII", 0x02, sid, call_id, len(enc)) + enc + payload)

    def set_parameter(self, name: str, value: list[float]) -> None:
        self.ws.send(json.dumps({"op": "setParameters", "id": "set-1", "parameters": [
            {"name": name, "value": value, "type": "float64_array"}]}))  # fmt: skip

    def get_parameters(self, names: list[str]) -> None:
        self.ws.send(json.dumps({"op": "getParameters", "id": "get-1", "parameterNames": names}))

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=30)
