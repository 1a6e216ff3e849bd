"""Digests of lockstep HIL runs, to prove that a speed-up changed nothing:
``python tools/hil_digest.py [--write FILE | --check FILE] [NAME ...]``.

Each NAME is a scenario (``default``, the bench's 500 Hz default scenario,
or an example's file name under examples/); without names, every one of
:data:`CASES`. For each it runs the lockstep HIL over the virtual bus and
prints one ``NAME: rows=SHA frames=SHA log=SHA summary=SHA`` line:

* rows: every logged array of every cycle, byte for byte, except the
  controller's wall-clock cycle time (``cycle_time_us``, the one column no
  run repeats);
* frames: frames.log as ``hvsc hil`` writes it (candump -L, epoch 0);
* log: every message of the MCAP log besides the rows, in order
  (``/can/frames`` and ``/can/bus``), topic, time and the JSON bytes the
  MCAP holds;
* summary: hil.json (the bus and master summary) as JSON.

``--write FILE`` stores the digests (JSON), ``--check FILE`` compares
against them and exits 1 naming every digest that differs. The stored file,
tests/hil/lockstep_digests.json, was written on main before the lockstep
speed-up of issue 26 (commit 9e7aa90) and checked after it (9 of 9 equal);
it was written again when the locked-leg rejoin of issue 20 (forces the
legs hold, not the three-leg solution) changed three cases on purpose
(hil_bus_faults, hil_hostile_bus, hil_attack_rpdo_injection: rows, frames
and log; the other six cases were still equal), and again for the
re-derived VSC defaults of issue 21 (every case's rows, frames and log)
together with the master's fault-reset record in hil.json (every summary),
and again when the estimator began to leave a locked leg's refreshed held
position out of the rate (issues 20, 22): the four cases with a locked leg
(hil_bus_faults, hil_hostile_bus, hil_attack_rpdo_injection: rows, frames
and log; hil_attack_nmt_stop_then_start_all: rows, the safe hold's
diagnostics only); the other five were still equal.
It was written again when the log digest came to hash each message's time
by value (``repr(float(t))``; before, ``repr(t)``, which spells a numpy
scalar ``np.float64(0.6)`` and a float ``0.6``), first on 6479bfc's code
(only the log digests changed; rows, frames and summary of all nine cases
stayed: the lockstep's times became Python floats, the same numbers, in
issue 26), then on the merge of both changes: each case's rows, frames and
summary are those of the estimator's rewrite, its log digest the new hash.
On a fresh installation the next day (numpy 2.4.6, scipy 1.17.1, numba
0.68.1, llvmlite 0.50.0, a znver5 CPU) every case's rows differed on the
same commit while frames, log and summary were equal (see EXACT_ONLY): the
file now records its environment, and was written again in this one for the
slew-limited shift that loads a locked leg (issue 20), which changed the
five cases with a locked leg (hil_bus_faults, hil_hostile_bus,
hil_attack_rpdo_injection and both hidden_locked_leg4: rows, frames and
log); the other four cases' frames, log and summary were still equal.
It was written again when the controller began to predict a healthy leg's
held readings (issue 22, controller.structure.HELD_PREDICT_CYCLES): the
five cases in which a drive's TPDOs go missing or are replayed for a cycle
or two while the master still reports it healthy changed (hil_bus_faults,
hil_hostile_bus and both hidden_locked_leg4: rows, frames and log;
hil_attack_babble: rows only); default, hil_attack_rpdo_injection,
hil_attack_sdo_write_0x1800 and hil_attack_nmt_stop_then_start_all were
equal, and every summary.
It was written again when a locked leg's command fade came to last by the
command it fades from and the force blend after a locked phase by the
lock's length (issue 22, controller.structure.locked_fade_s, rejoin_s): the
three cases with a leg locked and back changed (hil_bus_faults,
hil_hostile_bus, hil_attack_rpdo_injection: rows, frames and log; peak
tracking error 0.825 -> 0.813, 0.620 -> 0.628, 1.189 -> 1.192 deg, chambers
3.61-16.52 -> 3.38-16.89, 2.92-16.08 -> 2.92-16.09, 4.63-16.39 ->
4.63-16.21 MPa); the other six cases and every summary were equal.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import orjson

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CASES = (
    "default",
    "hil_bus_faults.toml",
    "hil_hostile_bus.toml",
    "hil_attack_babble.toml",
    "hil_attack_rpdo_injection.toml",
    "hil_attack_sdo_write_0x1800.toml",
    "hil_attack_nmt_stop_then_start_all.toml",
    "hil_attack_hidden_locked_leg4.toml",
    "hil_attack_fd_hidden_locked_leg4.toml",
)
"""The default scenario (the bench's) and HIL examples with bus faults,
attacks and a drive fault, classic and CAN FD."""


class _DigestLog:
    """A run log that hashes what it is given instead of writing it."""

    def __init__(self) -> None:
        self.rows = hashlib.sha256()
        self.log = hashlib.sha256()

    def add_channel(self, topic: str, schema: dict[str, Any]) -> None:
        self.log.update(json.dumps([topic, schema], sort_keys=True).encode())

    def write_block(self, block: Any, extra: Any = None) -> None:
        for f in dataclasses.fields(block):
            if f.name != "cycle_time_us":
                self.rows.update(f.name.encode())
                self.rows.update(getattr(block, f.name).tobytes())
        self.write_messages(extra)

    def write_messages(self, msgs: Any) -> None:
        from engine.mcap_log import message_list  # (a HIL run's frames come as a FrameBatch)

        for topic, t, msg in message_list(msgs):
            # The bytes engine.mcap_log writes for the message (key order counts).
            # The time by value (as the MCAP's log time is): a numpy scalar and
            # a float of one number are one time (repr tells them apart).
            self.log.update(f"{topic} {float(t)!r} ".encode())
            self.log.update(orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY))


def digests(name: str) -> dict[str, str]:
    """The four digests (hex) of one case's lockstep run."""
    from engine.hil_params import HilParams
    from engine.scenario import load_scenario
    from hil.framelog import write_candump
    from hil.run import run_lockstep, with_rate

    if name == "default":
        sc, base = load_scenario(None)
        sc, hil = with_rate(sc, 500.0), HilParams()
    else:
        sc, base = load_scenario(ROOT / "examples" / name)
        hil = sc.hil
    log = _DigestLog()
    res = run_lockstep(sc, hil, log=log, base_dir=str(base), show_progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.log"
        write_candump(res.segment.arbiter.records, path)
        frames = hashlib.sha256(path.read_bytes()).hexdigest()
    summary = json.dumps(res.summary(), sort_keys=True, default=str).encode()
    return {
        "rows": log.rows.hexdigest(),
        "frames": frames,
        "log": log.log.hexdigest(),
        "summary": hashlib.sha256(summary).hexdigest(),
    }


KINDS = ("rows", "frames", "log", "summary")
"""The digests of a case (:func:`digests`)."""
EXACT_ONLY = ("rows",)
"""Digests of floating-point values, bit for bit: they hold across commits on
one installation, not across installations. On this project's CI machines
the rows of every case came out different the day after they were written,
on the same commit, with frames, log and summary (quantised into CAN
payloads) still equal: a fresh install (newer numpy, scipy, numba or
llvmlite) or another CPU (numba compiles for the host) rounds differently.
So the file records the :func:`environment` it was written in, and rows are
compared only under the same one."""


def environment() -> dict[str, str]:
    """What floating-point results depend on besides the code: Python, the
    numerical packages' versions, the CPU numba compiles for."""
    import platform
    from importlib.metadata import version

    import llvmlite.binding as llvm

    env = {"python": platform.python_version(), "machine": platform.machine(),
           "cpu": llvm.get_host_cpu_name()}  # fmt: skip
    for package in ("numpy", "scipy", "numba", "llvmlite"):
        env[package] = version(package)
    return env


def compared(stored_env: dict[str, str] | None) -> tuple[tuple[str, ...], str]:
    """The digests that can be compared with ones written in ``stored_env``
    and, when rows cannot, why (the entries that differ)."""
    here = environment()
    if stored_env == here:
        return KINDS, ""
    differ = ", ".join(f"{k} {(stored_env or {}).get(k, '?')} there, {v} here"
                       for k, v in here.items() if (stored_env or {}).get(k) != v)  # fmt: skip
    why = f"rows not compared: written in another environment ({differ})"
    return tuple(k for k in KINDS if k not in EXACT_ONLY), why


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("names", nargs="*", help=f"cases (default: all of {', '.join(CASES)})")
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--write", type=Path, help="store the digests in this JSON file")
    group.add_argument("--check", type=Path, help="compare with the digests in this JSON file")
    args = ap.parse_args(argv)
    names = args.names or list(CASES)
    stored: dict[str, dict[str, str]] = {}
    kinds: tuple[str, ...] = ()
    if args.check is not None:
        try:
            stored = json.loads(args.check.read_text())
        except (OSError, ValueError) as exc:
            print(f"--check {args.check}: {exc}", file=sys.stderr)
            return 2
        missing = [n for n in names if n not in stored]
        if missing:
            print(f"--check {args.check}: no digests for {', '.join(missing)}", file=sys.stderr)
            return 2
        kinds, why = compared(stored.get("environment"))
        if why:
            print(f"--check {args.check}: {why}", file=sys.stderr)
    got: dict[str, dict[str, str]] = {}
    bad: list[str] = []
    for name in names:
        if name != "default" and not (ROOT / "examples" / name).is_file():
            print(f"{name}: not 'default' nor a file in examples/", file=sys.stderr)
            return 2
        got[name] = d = digests(name)
        print(f"{name}: " + " ".join(f"{k}={v[:16]}" for k, v in d.items()), flush=True)
        if args.check is not None:
            bad += [f"{name} {k}" for k, v in d.items() if k in kinds and stored[name].get(k) != v]
    if args.write is not None:
        written = {"environment": environment(), **got}
        args.write.write_text(json.dumps(written, indent=1, sort_keys=True) + "\n")
    if bad:
        print("digests differ: " + ", ".join(bad), file=sys.stderr)
        return 1
    if args.check is not None:
        print(f"all {len(names)} cases identical to {args.check} ({', '.join(kinds)})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
