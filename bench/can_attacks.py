"""Attacks and faults from one node on the bus, and what the drives and the
CANopen master make of them.

Each attack is a scenario file, examples/hil_attack_<name>.toml (the default
scenario for 3 s without the torque step, the attack from 1 s), run in
lockstep at 500 Hz. Per attack it prints

* ``<name>_detected_after``: from the attack's start to the first thing
  the master or a drive noticed (a master event, an EMCY a drive sent, a
  drive's fail-safe), s (-1: nothing noticed);
* ``<name>_reaction``: the controller's structure at the end and the
  drives' device states (as the emulated drives are, not as reported);
* ``<name>_max_angle``: the largest |angle| of the run, deg;
* ``<name>_chamber_min`` / ``_chamber_max``: the chamber pressure range, MPa;
* ``<name>_chamber_min_driven``: the same without the chambers of a leg the
  scenario's ``[fault]`` floats (the fault itself vents them to tank), MPa;
* ``<name>_drives_lost_at_end``: drives the master does not follow at the end;

then the number of attacks that ended safe (inside the workspace box + 0.5 deg,
driven chambers within [0.5 MPa, relief)) last.

First the fuzz: 200 000 random frames from 1 s, ten per cycle, then quiet
(``fuzz_2e5_frames_sent``, ``fuzz_2e5_drives_back``: drives followed at the
end; the test keeps a 15 000-frame fuzz).

Run: python bench/can_attacks.py [name ...]   (names without the hil_attack_ prefix;
"fuzz" for the fuzz alone)
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from controller.base import D  # noqa: E402
from engine.scenario import Scenario, load_scenario  # noqa: E402
from hil import protocol as p  # noqa: E402
from plant.state import STATE, S  # noqa: E402

T_ATTACK = 1.0
RATE_HZ = 500.0
WORKSPACE_TOLERANCE_DEG = 0.5
MODE_NAMES = {0: "four legs", 1: "three legs", 2: "hold", 3: "locked leg"}


EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
PREFIX = "hil_attack_"


def attacks() -> dict[str, Path]:
    """Name -> scenario file of every attack (examples/hil_attack_*.toml, the one home)."""
    return {f.stem[len(PREFIX) :]: f for f in sorted(EXAMPLES.glob(PREFIX + "*.toml"))}


def scenario(path: Path) -> Scenario:
    sc = load_scenario(path)[0]
    return dataclasses.replace(sc, period_s=1 / RATE_HZ)


def measure(path: Path) -> dict[str, Any]:
    from hil.link import StartupError
    from hil.run import run_lockstep

    sc = scenario(path)
    try:
        r = run_lockstep(sc, dataclasses.replace(sc.hil, rate_hz=RATE_HZ), show_progress=False)
    except StartupError as exc:
        return {"error": str(exc)}
    s = r.summary()
    rows = r.run.rows
    noticed = [e["t"] for e in s["events"] if e["t"] >= T_ATTACK - 1e-9]
    for d in r.segment.drives:
        noticed += [t for t, _ in d.emcy_sent if t >= T_ATTACK - 1e-9]
        noticed += [t for t, _ in getattr(d, "fail_safe_at", []) if t >= T_ATTACK - 1e-9]
    states = "/".join(p.STATE_NAMES[d.state] for d in r.segment.drives)
    chambers = rows.x[:, S.pa : S.pb + 4]
    floated = sc.fault.leg - 1 if sc.fault.leg > 0 and sc.fault.valve == "float" else -1
    driven = [c for c in range(8) if c % 4 != floated]
    ws = sc.plant.workspace
    qdeg = np.degrees(rows.x[:, STATE.slice("q")])
    beyond = max(
        max(qdeg[:, i].max() - ws.bounds_deg(a)[1], ws.bounds_deg(a)[0] - qdeg[:, i].min())
        for i, a in enumerate(("psi", "theta", "phi"))
    )
    return {
        "beyond_workspace": float(beyond),
        "detected_after": min(noticed) - T_ATTACK if noticed else -1.0,
        "reaction": f"{MODE_NAMES.get(int(rows.diag[-1, D.mode]), '?')}, drives {states}",
        "max_angle": float(np.degrees(np.abs(rows.x[:, STATE.slice("q")])).max()),
        "chamber_min": float(chambers.min() / 1e6),
        "chamber_min_driven": float(chambers[:, driven].min() / 1e6),
        "chamber_max": float(chambers.max() / 1e6),
        "drives_lost_at_end": len(s["unrecovered_drives"]),
        "relief_mpa": sc.plant.cylinder.relief_pressure_pa / 1e6,
    }


FUZZ_FRAMES = 200_000
FUZZ_PER_CYCLE = 10


def fuzz(n_frames: int = FUZZ_FRAMES, seed: int = 8) -> dict[str, Any]:
    """``n_frames`` random frames from an outside node, FUZZ_PER_CYCLE per
    cycle (random identifiers with the protocol's among them, DLC 0-8,
    extended, remote and FD frames; the bus overloaded), then quiet for the
    longest restart back-off and two configurations: how many drives the
    master follows at the end."""
    import can

    from engine.hil_params import BusFault
    from hil.busmodel import OUTSIDE_NODE, Arbiter
    from hil.link import RESTART_BACKOFF_MAX_S
    from hil.run import run_lockstep

    rng = np.random.default_rng(seed)
    inject = Arbiter.inject
    t_end = T_ATTACK + n_frames / FUZZ_PER_CYCLE / RATE_HZ
    ids = [0x180, 0x280, 0x700, 0x580]

    def inject_random(self: Arbiter, now: float, until: float) -> None:
        inject(self, now, until)
        for _ in range(FUZZ_PER_CYCLE if T_ATTACK - 1e-9 <= now < t_end - 1e-9 else 0):
            kind = int(rng.integers(0, 5))
            pick = int(rng.integers(0, 7))
            cid = (int(rng.integers(0, 0x800)) if pick == 0 else 0 if pick == 6
                   else 0x080 + int(rng.integers(0, 5)) if pick == 5
                   else ids[pick - 1] + int(rng.integers(1, 5)))  # fmt: skip
            n = int(rng.integers(0, 9))
            msg = can.Message(
                arbitration_id=cid if kind != 1 else int(rng.integers(0, 2**29)),
                data=rng.integers(0, 256, n, dtype=np.uint8).tobytes() if kind != 2 else b"",
                dlc=n, is_extended_id=kind == 1, is_remote_frame=kind == 2, is_fd=kind == 3,
                check=False,
            )  # fmt: skip
            self.submit(None, msg, now + (until - now) * rng.random(), OUTSIDE_NODE)

    sc = load_scenario(None)[0]
    sc = dataclasses.replace(
        sc, period_s=1 / RATE_HZ, duration_s=t_end + RESTART_BACKOFF_MAX_S + 0.5,
        disturbance=dataclasses.replace(sc.disturbance, torque_step_nm=(0.0, 0.0, 0.0)),
    )  # fmt: skip
    idle = BusFault(kind="foreign", cob_id=0x7FF, period_s=1e3, payload="")
    Arbiter.inject = inject_random  # type: ignore[method-assign]
    try:
        r = run_lockstep(sc, dataclasses.replace(sc.hil, rate_hz=RATE_HZ, faults=(idle,)),
                         show_progress=False)  # fmt: skip
    finally:
        Arbiter.inject = inject  # type: ignore[method-assign]
    sent = sum(1 for x in r.segment.arbiter.records if x.node == OUTSIDE_NODE)
    return {"sent": sent, "back": 4 - len(r.summary()["unrecovered_drives"])}


def main(names: list[str]) -> None:
    table = attacks()
    if names == ["fuzz"] or not names:
        f = fuzz()
        print(f"fuzz_2e5_frames_sent: {f['sent']} frames")
        print(f"fuzz_2e5_drives_back: {f['back']} of 4")
        if names:
            return
    safe = 0
    for name in names or list(table):
        m = measure(table[name])
        if "error" in m:
            print(f"{name}_error: {m['error']}")
            continue
        print(f"{name}_detected_after: {m['detected_after']:.3f} s")
        print(f"{name}_reaction: {m['reaction']}")
        print(f"{name}_max_angle: {m['max_angle']:.2f} deg")
        print(f"{name}_chamber_min: {m['chamber_min']:.2f} MPa")
        print(f"{name}_chamber_max: {m['chamber_max']:.2f} MPa")
        print(f"{name}_chamber_min_driven: {m['chamber_min_driven']:.2f} MPa")
        print(f"{name}_drives_lost_at_end: {m['drives_lost_at_end']} drives")
        print(f"{name}_beyond_workspace: {m['beyond_workspace']:.2f} deg")
        ok = m["beyond_workspace"] <= WORKSPACE_TOLERANCE_DEG and 0.5 <= m["chamber_min_driven"]
        safe += ok and m["chamber_max"] < m["relief_mpa"]
    print(f"safe_attacks: {safe} of {len(names or table)}")


if __name__ == "__main__":
    main(sys.argv[1:])
