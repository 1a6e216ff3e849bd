"""A live Foxglove view of a running simulation or HIL run (``--live``).

The run serves the channels of its log (the rows' JSON channels and the 3D
scene, engine.scene) over the Foxglove WebSocket protocol (foxglove-sdk's
server) while it goes. Between two blocks of cycles the loop hands its rows
to :meth:`LiveView.after_block`, which

* first sleeps until the wall clock has caught up with the simulation
  time of the block's last row (paced to real time: a block is one
  decimation interval, 20 ms; the row goes out at its time);
  ``pace=False``: as fast as possible, in blocks of ``FAST_BLOCKS``
  intervals, publishing a block's last scene row only when 1 / rate_hz of
  wall time has passed since the last one (decimated in wall time: the
  view's rate, whatever the run's speed) and the view's CPU so far is
  within ``FAST_CPU_BUDGET`` of the loop's (its cost is a bounded share);
* then publishes the rows decimated to ``rate_hz`` (50 Hz: every channel's row at
  the scene's instants, each message as it is in the log: same topic, same
  JSON, log time as timestamp; in HIL the log's ``/can/frames``, each
  frame since the last row sent); each block ends just after such a row, so
  a row goes out as soon as it is computed; only channels a client
  subscribed to are encoded, nothing when nobody watches;
* applies the changes clients asked for since the last block: the gains
  declared safe to change live (``vsc.lambda_per_s``,
  ``vsc.boundary_layer_rad_s``, each within its range, as Foxglove
  parameters) and the services ``drive_fault`` (``{"leg": 2,
  "fail_safe": "float"}``) and ``torque_step`` (``{"tau_nm": [500, 0,
  0]}``), in HIL ``nmt`` (``{"command": "stop", "node": 2}``: start, stop,
  pre-operational, reset, reset-communication; node 0 = all). Each change
  takes effect at the next block and is logged as an event
  (``/live/events`` in the MCAP, the report's "Live changes").

Real-time HIL (hil.realtime, :meth:`LiveView.realtime_cycle`) is paced by
its SYNC schedule: after each cycle the view publishes the scene rows the
drive side has recorded whole (its history: in this process on the
virtual bus, in shared memory from the drive process over SocketCAN), and a
torque step or a drive fault goes to the drive side (hil.drive_side
``live_change``: its machine's torque, its drive's internal fault, at the
next SYNC), never to the master, which learns of a fault from the bus as of
a real one. A drive's fail-safe is its build: a fault asking for the other
one is refused.

The server sends from its own threads and drops the oldest data messages
of a client whose queue is full (the SDK's message backlog), so a slow or
vanished client never blocks the loop: publishing is a non-blocking call.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import threading
import time
from bisect import bisect_left
from dataclasses import replace
from typing import Any

import numpy as np
import orjson

from engine.closed_loop import EVENTS_SCHEMA, EVENTS_TOPIC, LiveControl
from engine.mcap_log import CHANNELS, LogBlock, channels_of_rows, json_schema
from engine.scene import SCENE_CHANNELS, SCENE_RATE_HZ, Scene, SceneSpec, scene_rows
from plant.state import INPUTS, LEGS

LIVE_GAINS = ("lambda_per_s", "boundary_layer_rad_s")
"""VSC gains safe to change while the platform moves (within their ranges)."""
NMT_COMMANDS = {
    "start": 0x01,
    "stop": 0x02,
    "pre-operational": 0x80,
    "reset": 0x81,
    "reset-communication": 0x82,
}
"""The ``nmt`` service's commands (CiA 301 command specifiers)."""
MAX_LIVE_FRAMES = 2000
"""HIL: frames sent with one row at most (the newest): at real time a
classic bus carries fewer than 200 in a row's 20 ms, as fast as possible a
row may come after thousands (its cost is within the CPU budget there).
The rest are counted in ``LiveView.frames_dropped``."""
FAST_BLOCKS = 5
"""As fast as possible: decimation intervals per block (fewer, longer
compiled blocks; a live change applies at the next block, 100 ms)."""
FAST_CPU_BUDGET = 0.03
"""As fast as possible: the view's CPU time (publishing, and the server's
threads) at most this fraction of the loop's own; a row that would exceed it
is skipped (the issue's target is 5 %: the rest is margin)."""


def live_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (argparse type); the host defaults to 127.0.0.1."""
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected [HOST:]PORT") from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: port must be in 0..65535")
    return host or "127.0.0.1", number


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--live", type=live_address, metavar="[HOST:]PORT",
                   help="serve the run live over the Foxglove WebSocket protocol, paced to "
                   "real time (open ws://HOST:PORT in Foxglove)")  # fmt: skip
    p.add_argument("--live-fast", action="store_true",
                   help="with --live: do not pace; run as fast as possible, decimated")  # fmt: skip


def _schema(name: str, schema: dict[str, Any]) -> Any:
    import foxglove

    return foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())


class LiveView:
    """The live hook of :func:`engine.closed_loop.run_closed_loop` (see module doc).

    Parameters
    ----------
    host, port : where the server listens (port 0: any free port, see ``port``).
    scenario : the run's scenario (its machine for the scene, its period).
    epoch_ns : absolute time of t = 0 (the log's ``start_epoch_ns``).
    pace : sleep to real time between blocks (False: as fast as possible).
    rate_hz : messages per channel per second of simulation time.
    record : keep (topic, log time ns, wall time ns) of every message sent,
        for the latency benchmark.
    hil : a run over CAN: the ``nmt`` service and the raw frames
        (``/can/frames``, see :meth:`watch_frames`).
    backlog : messages the server queues per client before it drops the
        oldest (None: the SDK's default, 1024).
    cpu_budget : ``pace=False``: the view's CPU at most this fraction of the
        loop's (None: no budget, only the wall-time rate; deterministic tests).
    """

    def __init__(self, host: str, port: int, scenario: Any, epoch_ns: int, *, pace: bool = True,
                 rate_hz: float = SCENE_RATE_HZ, record: bool = False,
                 services: bool = True, backlog: int | None = None, hil: bool = False,
                 cpu_budget: float | None = FAST_CPU_BUDGET) -> None:  # fmt: skip
        import foxglove
        from foxglove.websocket import Capability

        self.scenario, self.epoch_ns, self.pace, self.rate_hz = scenario, epoch_ns, pace, rate_hz
        interval = max(1, int(round(1.0 / (rate_hz * scenario.period_s))))
        self.block_cycles = interval * (1 if pace else FAST_BLOCKS)
        """Cycles per block (each ends one cycle after a multiple of it)."""
        self._last_sent = -math.inf
        self._row_cpu_s = 0.0
        """Fast mode: CPU time (s) the last row sent took (the next one's estimate)."""
        self._scene_t: Any = None
        self._scene_list: list[int] = []
        self.skipped = 0
        """Fast mode: scene rows not sent (less than 1 / rate_hz of wall time
        apart, or over the CPU budget)."""
        self.cpu_budget = cpu_budget
        self._cpu0: tuple[float, float] | None = None
        self.cpu_hook_s = 0.0
        """The loop thread's CPU time in :meth:`after_block` (s; its sleep is none)."""
        self.scene = Scene(SceneSpec(scenario.plant, scenario.period_s, rate_hz))
        self.requests: queue.SimpleQueue[tuple[str, dict[str, Any], str]] = queue.SimpleQueue()
        self.events: list[tuple[str, float, dict[str, Any]]] = []
        self.published: list[tuple[str, int, int]] = []
        self._record = record
        self._wall0: float | None = None
        self.wall0_ns = 0
        """Wall clock (ns since the epoch) of simulation time 0 when paced."""
        self._vsc = scenario.vsc if scenario.controller == "vsc" else None
        self._lock = threading.Lock()
        self.subscriptions = 0
        """Channel subscriptions made so far (by every client)."""
        self.subscribed = threading.Condition()
        self.context = foxglove.Context()
        self.channels: dict[str, Any] = {}
        for topic in CHANNELS:
            name = topic.strip("/").replace("/", ".")
            self._channel(topic, name, json_schema(topic))
        for topic, schema in SCENE_CHANNELS.items():
            self._channel(topic, schema["title"], schema)
        self._channel(EVENTS_TOPIC, "live.events", EVENTS_SCHEMA)
        self.hil = hil
        self._rt: _RealtimeControl | None = None
        self._rt_next = 0
        """Real time: the first row not yet looked at for publishing."""
        self._frames: list[Any] | None = None
        self._frames_sent = 0
        self.frames_dropped = 0
        """HIL: frames not sent (beyond ``MAX_LIVE_FRAMES`` since the last row sent)."""
        self._bus_t0 = 0.0
        """HIL: start of the next /can/bus interval (the end of the last one sent), s."""
        self._bus_pending: list[Any] = []
        """HIL: frames recorded, not yet in a /can/bus interval (they end after it)."""
        if hil:  # the log's own channels of the raw frames and of the bus
            from hil.framelog import BUS_SCHEMA, BUS_TOPIC, FRAMES_SCHEMA, FRAMES_TOPIC

            self._channel(FRAMES_TOPIC, str(FRAMES_SCHEMA["title"]), FRAMES_SCHEMA)
            self._channel(BUS_TOPIC, str(BUS_SCHEMA["title"]), BUS_SCHEMA)
        svc = self._services() if services else []
        caps = [Capability.Parameters] + ([Capability.Services] if svc else [])
        self.server = foxglove.start_server(
            name="hvsc", host=host, port=port, context=self.context, capabilities=caps,
            server_listener=_Listener(self),
            services=svc, supported_encodings=["json"], message_backlog_size=backlog,
        )  # fmt: skip

    def wait_for_subscriptions(self, count: int, timeout_s: float) -> bool:
        """Block until ``count`` channel subscriptions were made (or the
        timeout passed); whether they were."""
        with self.subscribed:
            return self.subscribed.wait_for(lambda: self.subscriptions >= count, timeout_s)

    @property
    def port(self) -> int:
        return int(self.server.port)

    def _channel(self, topic: str, name: str, schema: dict[str, Any]) -> None:
        import foxglove

        self.channels[topic] = foxglove.Channel(
            topic, schema=_schema(name, schema), message_encoding="json", context=self.context
        )

    # ---------------------------------------------------------- the loop side

    def block_end(self, k: int) -> int:
        """Blocks end one cycle after a multiple of ``block_cycles`` (the
        scene's rows at 1 kHz and 50 Hz: 0, 20, 40, ...): the row to show is
        its block's last."""
        m = self.block_cycles
        return -(-k // m) * m + 1

    def after_block(self, rows: LogBlock, a: int, b: int, control: LiveControl) -> None:
        """Pace to the block's last row, publish rows a .. b-1 decimated,
        then apply pending changes (from cycle b on)."""
        c0 = time.thread_time()
        try:
            self._after_block(rows, a, b, control)
        finally:
            self.cpu_hook_s += time.thread_time() - c0

    def _after_block(self, rows: LogBlock, a: int, b: int, control: LiveControl) -> None:
        if self.pace:
            t_last = float(rows.t[b - 1]) if b > a else float(control.t)
            now = time.perf_counter()
            if self._wall0 is None:
                self._wall0 = now - t_last
                self.wall0_ns = time.time_ns() - int(t_last * 1e9)
            ahead = self._wall0 + t_last - now
            if ahead > 0:
                time.sleep(ahead)  # the row goes out when its time has come
        self._publish(rows, a, b)
        self._apply_requests(control)

    def _apply_requests(self, control: LiveControl) -> None:
        """Apply the changes clients asked for since the last call (this
        thread alone takes from the queue: not empty means a get succeeds)."""
        while not self.requests.empty():
            kind, args, source = self.requests.get()
            self._apply(kind, args, source, control)

    def _scene_picks(self, t: Any, a: int, b: int) -> list[int]:
        """The scene rows among rows ``a`` .. ``b``-1 of the run's time grid
        ``t`` (engine.scene.scene_rows, picked once per grid: a run hands
        the view the same array, known up front, with every block; numpy on
        each block's slice cost ~100 us a block after a compiled block had
        the caches, the fast view's hook most of its CPU)."""
        if t is not self._scene_t:
            self._scene_t = t
            self._scene_list = scene_rows(t, self.scenario.period_s, self.rate_hz).tolist()
        found = self._scene_list
        return found[bisect_left(found, a) : bisect_left(found, b)]

    def _publish(self, rows: LogBlock, a: int, b: int) -> None:
        pick = self._scene_picks(rows.t, a, b)
        if not pick:
            return
        if self.pace:
            self._publish_rows(rows, pick)
            return
        # As fast as possible: the block's last scene row, if it is its turn.
        self.skipped += len(pick) - 1
        if not self._fast_turn():
            self.skipped += 1
            return
        c0 = time.thread_time()
        self._publish_rows(rows, pick[-1:])
        self._row_cpu_s = time.thread_time() - c0

    def _fast_turn(self) -> bool:
        """As fast as possible: whether this block's last scene row may go
        out, i.e. 1 / rate_hz of wall time has passed since the last one and
        the view's CPU so far (its hook on the loop's thread plus every
        other thread of the process: the server's) is within
        ``cpu_budget`` of the loop's own CPU time (the first row always goes
        out: the structure at t = 0)."""
        now = time.perf_counter()
        if now - self._last_sent < 1.0 / self.rate_hz:
            return False
        loop = time.thread_time()
        other = time.process_time() - loop
        if self._cpu0 is None:
            self._cpu0 = (loop, other)
            self._last_sent = now
            return True
        own = loop - self._cpu0[0] - self.cpu_hook_s
        spent = self.cpu_hook_s + other - self._cpu0[1]
        # With the row it would send (costed as the last one sent): the
        # budget is a bound, not a level crossed by one row each time.
        if self.cpu_budget is not None and spent + self._row_cpu_s > self.cpu_budget * own:
            return False
        self._last_sent = now
        return True

    def _publish_rows(self, rows: LogBlock, picked: list[int]) -> None:
        """Every channel's message of the rows ``picked`` (scene rows), in time order."""
        watched = {t for t, ch in self.channels.items() if ch.has_sinks()}
        if not watched:
            return  # nobody subscribed: nothing to encode
        scene = bool(watched.intersection(SCENE_CHANNELS))
        out: list[tuple[str, float, dict[str, Any]]] = []
        for p in picked:
            row = LogBlock(**{k: v[p : p + 1] for k, v in vars(rows).items()})  # views
            tj = float(row.t[0])
            out += [(t, tj, {k: v[0] for k, v in f.items()})
                    for t, f in channels_of_rows(row).items() if t in watched]  # fmt: skip
            if scene:  # the scene of exactly this row (a scene row)
                out += [m for m in self.scene.messages_of_block(self.epoch_ns, row)
                        if m[0] in watched]  # fmt: skip
        if self._frames is not None:
            out += self._frame_messages(watched, float(rows.t[picked[-1]]) + self.scenario.period_s)
        out.sort(key=lambda m: m[1])
        for topic, tj, msg in out:
            ns = self.epoch_ns + int(round(tj * 1e9))
            data = orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)
            self.channels[topic].base.log(data, ns, None)  # the SDK's own call, no wrapper
            if self._record:
                self.published.append((topic, ns, time.time_ns()))

    def realtime_cycle(self, k: int, t: Any, ref: Any, rows: Any, drives: Any, master: Any,
                       controller: Any) -> None:  # fmt: skip
        """Real-time HIL (hil.realtime), after cycle ``k``: the loop is paced
        by its SYNC schedule; publish the scene rows the drive side has
        recorded whole since the last call (``drives``: an in-process
        hil.drive_side.DriveSide, or the drive process's
        hil.realtime.DriveProcess; its ``known_row``), then apply the changes
        asked for: gains, ``nmt`` on the master's socket, a torque step and a
        drive fault handed to the drive side (from the next cycle on)."""
        if self._rt is None:
            self._rt = _RealtimeControl(controller, self.scenario, master, drives)
            self.epoch_ns = master.epoch_ns  # the log's t = 0 (hil.realtime sets it so)
        known = drives.known_row()
        if known is not None and known >= self._rt_next:
            pick = self._scene_picks(t, self._rt_next, known + 1)
            self._rt_next = known + 1
            if pick:
                self._publish_rows(self._realtime_block(pick, t, ref, rows, drives),
                                   list(range(len(pick))))  # fmt: skip
        self._rt.t = float(t[k + 1]) if k + 1 < len(t) else float(t[k] + self.scenario.period_s)
        self._apply_requests(self._rt)

    def _realtime_block(self, pick: list[int], t: Any, ref: Any, rows: Any,
                        drives: Any) -> LogBlock:  # fmt: skip
        """Rows ``pick`` as the log will have them: the plant as the drive
        side recorded it (copied: it may be another process's memory)."""
        from hil.drive_side import logged_states

        assert self._rt is not None
        x = logged_states(drives.history_x[pick], self.scenario.plant.cylinder.vapour_pressure_pa)
        hu = drives.history_u[pick]
        legs = np.zeros((len(pick), LEGS.size))
        for j in range(len(pick)):
            self._rt.plant.leg_motion_into(x[j], legs[j])
        return LogBlock(t=t[pick], x=x, ref=ref[pick], meas=rows.meas[pick],
                        diag=rows.diag[pick], u=hu[:, INPUTS.slice("valve")],
                        tau_ext=hu[:, INPUTS.slice("tau")], bypass=hu[:, INPUTS.slice("bypass")],
                        health=rows.health[pick], legs=legs, cycle_time_us=rows.cycle_us[pick],
                        governor=rows.governor[pick])  # fmt: skip

    def watch_frames(self, records: list[Any]) -> None:
        """The HIL run's frame records (hil.busmodel.FrameRecord, appended as
        the bus carries them): each row sent takes the ones since the last."""
        self._frames, self._frames_sent = records, len(records)

    def _frame_messages(
        self, watched: set[str], t1: float
    ) -> list[tuple[str, float, dict[str, Any]]]:
        """The frames recorded since the last row sent, each as the log has
        it on /can/frames (its message at its end time), the newest
        ``MAX_LIVE_FRAMES``; and the bus from the last row sent to ``t1``
        (the end of this row's cycle, s) as the log has it on /can/bus
        (hil.framelog.bus_message of the frames that ended in the interval,
        and in real time of those recorded too late for the last one)."""
        from hil.framelog import BUS_TOPIC, FRAMES_TOPIC, bus_message, frame_message

        assert self._frames is not None
        new = self._frames[self._frames_sent :]
        self._frames_sent += len(new)
        out: list[tuple[str, float, dict[str, Any]]] = []
        if t1 > self._bus_t0:  # (kept up unwatched too: a late subscriber's first interval)
            t0, pending = self._bus_t0, self._bus_pending + new
            # From t = 0 (start-up is before it) to t1: on the wall clock a
            # frame recorded after its interval went out counts in this one.
            inside = [r for r in pending if 0.0 <= r.t_end < t1]
            self._bus_pending = [r for r in pending if r.t_end >= t1]
            self._bus_t0 = t1
            if BUS_TOPIC in watched:
                out.append((BUS_TOPIC, t1, bus_message(inside, t0, t1)))
        if FRAMES_TOPIC not in watched:
            return out
        kept = sorted(new, key=lambda r: r.t_end)[-MAX_LIVE_FRAMES:]
        self.frames_dropped += len(new) - len(kept)
        return out + [(FRAMES_TOPIC, r.t_end, frame_message(r)) for r in kept]

    def _apply(self, kind: str, args: dict[str, Any], source: str, control: LiveControl) -> None:
        if kind == "parameter":
            error = control.set_gains(args["name"], args["value"])
        elif kind == "drive_fault":
            error = control.drive_fault(args["leg"], args["fail_safe"])
        elif kind == "nmt":
            error = control.nmt(NMT_COMMANDS[args["command"]], args["node"])
        else:
            error = control.torque_step(args["tau_nm"])
        detail = dict(args, **({"refused": error} if error else {}))
        msg = {"t": control.t, "kind": kind, "detail": json.dumps(detail), "source": source}
        with self._lock:
            self.events.append((EVENTS_TOPIC, control.t, msg))
        ns = self.epoch_ns + int(round(control.t * 1e9))
        self.channels[EVENTS_TOPIC].log(orjson.dumps(msg), log_time=ns)
        if kind == "parameter" and not error:
            self.server.publish_parameter_values(self.parameters())

    def take_events(self, t_end: float) -> list[tuple[str, float, dict[str, Any]]]:
        with self._lock:
            done = [e for e in self.events if e[1] < t_end]
            self.events = [e for e in self.events if e[1] >= t_end]
        return done

    def close(self) -> None:
        self.server.stop()

    # -------------------------------------------------------- the client side

    def parameters(self) -> list[Any]:
        import foxglove
        from foxglove import ParameterType

        if self._vsc is None:
            return []
        vsc = self._vsc
        return [foxglove.Parameter(f"vsc.{name}", value=[float(v) for v in getattr(vsc, name)],
                                   type=ParameterType.Float64Array)
                for name in LIVE_GAINS]  # fmt: skip

    def request_parameter(self, name: str, value: Any, source: str) -> str | None:
        """Check a parameter change now (its range), apply it at the next block."""
        from plant.config import ParameterError

        field = name.removeprefix("vsc.")
        if self._vsc is None or field not in LIVE_GAINS:
            return f"{name}: not a live parameter (live: vsc.{', vsc.'.join(LIVE_GAINS)})"
        try:
            values = tuple(float(v) for v in value)
            new = replace(self._vsc, **{field: values})
        except ParameterError as exc:
            return f"{name}: {exc.message}"
        except (TypeError, ValueError):
            return f"{name}: expected 3 numbers"
        if len(values) != 3:
            return f"{name}: expected 3 numbers"
        self._vsc = new
        self.requests.put(("parameter", {"name": field, "value": values}, source))
        return None

    def _services(self) -> list[Any]:
        import foxglove

        def service(name: str, handler: Any, request: dict[str, Any]) -> Any:
            schema = foxglove.ServiceSchema(
                name=f"hvsc.{name}",
                request=foxglove.MessageSchema(encoding="json",
                                               schema=_schema(f"hvsc.{name}.request", request)),
                response=foxglove.MessageSchema(encoding="json", schema=_schema(
                    f"hvsc.{name}.response", {"type": "object", "properties": {
                        "accepted": {"type": "boolean"}, "applies": {"type": "string"}}})),
            )  # fmt: skip
            return foxglove.Service(f"/{name}", schema=schema, handler=handler)

        def handle(kind: str, check: Any) -> Any:
            def handler(req: Any) -> bytes:
                args = json.loads(req.payload or b"{}")
                error = check(args)
                if error:
                    raise ValueError(error)  # the SDK answers the call with this message
                self.requests.put((kind, args, f"client {req.client_id}"))
                return json.dumps({"accepted": True, "applies": "at the next cycle"}).encode()

            return handler

        def fault_ok(a: dict[str, Any]) -> str | None:
            if a.get("leg") not in (1, 2, 3, 4) or a.get("fail_safe") not in ("float", "block"):
                return 'expected {"leg": 1..4, "fail_safe": "float" | "block"}'
            return None

        def torque_ok(a: dict[str, Any]) -> str | None:
            tau = a.get("tau_nm")
            ok = isinstance(tau, list) and len(tau) == 3
            if not ok or not all(isinstance(v, (int, float)) and abs(v) <= 1e6 for v in tau or []):
                return 'expected {"tau_nm": [x, y, z]} within 1e6 N m'
            return None

        def nmt_ok(a: dict[str, Any]) -> str | None:
            node = a.get("node")
            if a.get("command") not in NMT_COMMANDS or type(node) is not int or not 0 <= node <= 4:
                return f'expected {{"command": {" | ".join(NMT_COMMANDS)}, "node": 0 (all)..4}}'
            return None

        nmt_request = {"type": "object", "properties": {
            "command": {"type": "string", "enum": list(NMT_COMMANDS)},
            "node": {"type": "integer", "minimum": 0, "maximum": 4}}}  # fmt: skip
        nmt = [service("nmt", handle("nmt", nmt_ok), nmt_request)] if self.hil else []
        return nmt + [
            service("drive_fault", handle("drive_fault", fault_ok), {"type": "object",
                "properties": {"leg": {"type": "integer", "minimum": 1, "maximum": 4},
                               "fail_safe": {"type": "string", "enum": ["float", "block"]}}}),
            service("torque_step", handle("torque_step", torque_ok), {"type": "object",
                "properties": {"tau_nm": {"type": "array", "items": {"type": "number"},
                                          "minItems": 3, "maxItems": 3}}}),
        ]  # fmt: skip


def _listener_base() -> Any:
    from foxglove.websocket import ServerListener

    return ServerListener


class _Listener(_listener_base()):  # type: ignore[misc]
    """foxglove's ServerListener: subscriptions and parameters (its calls
    come on the server's threads)."""

    def __init__(self, view: LiveView) -> None:
        self.view = view

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self.view.subscribed:
            self.view.subscriptions += 1
            self.view.subscribed.notify_all()

    def on_get_parameters(self, client: Any, param_names: list[str],
                          request_id: str | None = None) -> list[Any]:  # fmt: skip
        params = self.view.parameters()
        return [p for p in params if not param_names or p.name in param_names]

    def on_set_parameters(self, client: Any, parameters: list[Any],
                          request_id: str | None = None) -> list[Any]:  # fmt: skip
        for p in parameters:
            error = self.view.request_parameter(p.name, p.get_value(), f"client {client.id}")
            if error:
                self.view.server.publish_status(error, _warning())
        return self.view.parameters()


def _warning() -> Any:
    from foxglove import StatusLevel

    return StatusLevel.Warning


def start_live(address: tuple[str, int] | None, scenario: Any, log: Any, fast: bool,
               prog: str, hil: bool = False) -> LiveView | None:  # fmt: skip
    """The live view a ``--live`` flag asks for (None without it); says where
    it listens on stderr and records it in the log's ``live`` metadata."""
    import sys

    if address is None:
        return None
    try:
        view = LiveView(address[0], address[1], scenario, log.epoch_ns, pace=not fast, hil=hil)
    except Exception as exc:  # the SDK raises its own error type for a taken port
        raise LiveError(f"--live {address[0]}:{address[1]}: cannot serve: {exc}") from None
    mode = "as fast as possible, decimated" if fast else "paced to real time"
    print(f"{prog}: live on ws://{address[0]}:{view.port} ({mode}, {view.rate_hz:g} Hz per "
          "channel): open it in Foxglove (Open connection)", file=sys.stderr)  # fmt: skip
    log.add_metadata("live", {"address": f"{address[0]}:{view.port}", "paced": str(not fast),
                              "rate_hz": str(view.rate_hz)})  # fmt: skip
    return view


class _RealtimeControl(LiveControl):
    """:class:`LiveControl` of a real-time HIL run: gains as in any run, an
    NMT command on the master's socket; a torque step and a drive fault go
    to the drive side, which owns the plant (``drives.live_change``: its
    machine's torque, a drive's internal fault), never through the master."""

    def __init__(self, controller: Any, scenario: Any, master: Any, drives: Any) -> None:
        from plant.model import Plant

        torque = [np.zeros(3), np.zeros(1)]  # never read: the drive side holds the torque
        super().__init__(controller, scenario, None, self, torque)  # type: ignore[arg-type]
        self.master, self.drives, self.plant = master, drives, Plant(scenario.plant)

    def live_nmt(self, command: int, node: int, t: float) -> str | None:
        from hil import protocol as p

        self.master.send(p.NMT_ID, bytes([command, node]))
        return None

    def drive_fault(self, leg: int, fail_safe: str) -> str | None:
        """Drive ``leg`` faults internally from the next cycle on. Its
        fail-safe is its build (the master read it at start-up): a request
        for the other one is refused."""
        if not (isinstance(leg, int) and 1 <= leg <= 4) or fail_safe not in ("float", "block"):
            return "drive_fault: leg 1-4 and fail_safe float or block"
        built = self.scenario.fault.fail_safe(leg)
        if fail_safe != built:
            return (f"drive_fault: drive {leg} is built to {built} on a fault (its fault "
                    f"reaction, read by the master at start-up), not to {fail_safe}")  # fmt: skip
        change = {"kind": "drive_fault", "leg": leg, "t": self.t}
        error: str | None = self.drives.live_change(change)
        return error

    def torque_step(self, tau_nm: list[float]) -> str | None:
        tau = np.asarray(tau_nm, dtype=float)
        if tau.shape != (3,) or not np.all(np.isfinite(tau)) or np.abs(tau).max() > 1e6:
            return "torque_step: tau_nm must be 3 finite values within 1e6 N m"
        change = {"kind": "torque_step", "tau_nm": tau.tolist(), "t": self.t}
        error: str | None = self.drives.live_change(change)
        return error


class LiveError(RuntimeError):
    """The live server could not start (one line naming the flag)."""
