"""Attacks and faults from one node on the bus, and what the drives and the
CANopen master make of them.

Each attack is a lockstep run of the default scenario (500 Hz, 3 s, no
torque step) with the attack from 1 s. Per attack it prints

* ``<name>_detected_after``: from the attack's start to the first thing
  the master or a drive noticed (a master event, an EMCY a drive sent, a
  drive's fail-safe), s (-1: nothing noticed);
* ``<name>_reaction``: the controller's structure at the end and the
  drives' device states (as the emulated drives are, not as reported);
* ``<name>_max_angle``: the largest |angle| of the run, deg;
* ``<name>_chamber_min`` / ``_chamber_max``: the chamber pressure range, MPa;
* ``<name>_drives_lost_at_end``: drives the master does not follow at the end;

then the number of attacks that ended safe (inside the workspace box + 0.5 deg,
chambers within [0.5 MPa, relief)) last.

Run: python bench/can_attacks.py [name ...]
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from controller.base import D_MODE  # noqa: E402
from engine.hil_params import BusFault, HilParams  # noqa: E402
from engine.scenario import DisturbanceConfig, FaultConfig, Scenario, load_scenario  # noqa: E402
from hil import protocol as p  # noqa: E402

T_ATTACK = 1.0
DURATION_S = 3.0
RATE_HZ = 500.0
WORKSPACE_TOLERANCE_DEG = 0.5
MODE_NAMES = {0: "four legs", 1: "three legs", 2: "hold", 3: "locked leg"}


def _rpdo(cw: int, spool: float) -> str:
    return p.pack_rpdo1(cw, spool).hex()


def _repeat(kind: str, n: int, gap_s: float, **kw: Any) -> list[BusFault]:
    """``n`` one-shot frames ``gap_s`` apart from T_ATTACK."""
    return [BusFault(kind=kind, start_s=T_ATTACK + k * gap_s, **kw) for k in range(n)]  # type: ignore[arg-type]


Attack = tuple[list[BusFault], FaultConfig | None]


def attacks() -> dict[str, Callable[[], Attack]]:
    """Name -> (bus faults, drive fault) of every attack."""
    cw = p.CW_ENABLE | p.CW_ACTIVE
    t = T_ATTACK
    return {
        "silent_master": lambda: ([BusFault(kind="silent", node=0, start_s=t)], None),
        "master_bus_off_0.5s": lambda: (
            [BusFault(kind="bus_off", node=0, start_s=t, end_s=t + 0.5)],
            None,
        ),
        "babble": lambda: ([BusFault(kind="babble", node=9, babble_id=0x001, start_s=t)], None),
        "rpdo_injection": lambda: (
            # Late in each cycle: after the master's setpoints, before the next SYNC.
            [
                BusFault(
                    kind="foreign",
                    cob_id=p.RPDO1_BASE + 1,
                    payload=_rpdo(cw, 1.0),
                    period_s=0.002,
                    start_s=t + 1.95e-3,
                    end_s=t + 0.2,
                )
            ],  # fmt: skip
            None,
        ),
        "forged_bootups_x7": lambda: (
            [
                BusFault(
                    kind="foreign",
                    cob_id=p.HEARTBEAT_BASE + 2,
                    payload="00",
                    period_s=0.1,
                    start_s=t,
                    end_s=t + 0.65,
                )
            ],  # fmt: skip
            None,
        ),
        "nmt_preop_x7": lambda: (
            _repeat("nmt", 7, 0.1, command=p.NMT_PRE_OPERATIONAL, target=2),
            None,
        ),
        "sdo_write_0x1800": lambda: (
            [
                BusFault(
                    kind="sdo_write",
                    target=3,
                    index=0x1800,
                    subindex=1,
                    size=4,
                    value=0x80000183,
                    start_s=t,
                )
            ],  # fmt: skip
            None,
        ),
        "nmt_stop_then_start_all": lambda: (
            [
                BusFault(kind="nmt", command=p.NMT_STOP, target=0, start_s=t),
                BusFault(kind="nmt", command=p.NMT_START, target=0, start_s=t + 0.02),
            ],
            None,
        ),
        "hidden_locked_leg4": lambda: (
            [
                BusFault(kind="silent", node=4, start_s=t),
                BusFault(
                    kind="spoof",
                    cob_id=p.TPDO1_BASE + 4,
                    spoof_field="status_word",
                    value=p.STATE_ACTIVE,
                    period_s=0.002,
                    start_s=t + 1e-4,
                ),
                BusFault(
                    kind="spoof",
                    cob_id=p.TPDO2_BASE + 4,
                    spoof_field="p_a_pa",
                    offset=0.0,
                    period_s=0.002,
                    start_s=t + 2e-4,
                ),
                BusFault(
                    kind="spoof",
                    cob_id=p.HEARTBEAT_BASE + 4,
                    spoof_field="nmt_state",
                    value=p.NMT_OPERATIONAL,
                    period_s=0.05,
                    start_s=t + 3e-4,
                ),
            ],  # fmt: skip
            FaultConfig(leg=4, time_s=t, valve="block"),
        ),
        "hidden_float_fault_leg2": lambda: (
            [
                BusFault(
                    kind="spoof",
                    cob_id=p.TPDO1_BASE + 2,
                    spoof_field="status_word",
                    value=p.STATE_ACTIVE,
                    start_s=t,
                ),
                BusFault(kind="drop", cob_id=p.EMCY_BASE + 2, start_s=t),
            ],  # fmt: skip
            FaultConfig(leg=2, time_s=t, valve="float"),
        ),
    }


def scenario() -> Scenario:
    sc = load_scenario(None)[0]
    return dataclasses.replace(
        sc, period_s=1 / RATE_HZ, duration_s=DURATION_S, disturbance=DisturbanceConfig()
    )


def measure(name: str, faults: list[BusFault], fault: FaultConfig | None) -> dict[str, Any]:
    from hil.link import StartupError
    from hil.run import run_lockstep

    sc = scenario()
    if fault is not None:
        sc = dataclasses.replace(sc, fault=fault)
    try:
        r = run_lockstep(sc, HilParams(rate_hz=RATE_HZ, faults=tuple(faults)), show_progress=False)
    except StartupError as exc:
        return {"error": str(exc)}
    s = r.summary()
    rows = r.run.rows
    noticed = [e["t"] for e in s["events"] if e["t"] >= T_ATTACK - 1e-9]
    for d in r.segment.drives:
        noticed += [t for t, _ in d.emcy_sent if t >= T_ATTACK - 1e-9]
        noticed += [t for t, _ in getattr(d, "fail_safe_at", []) if t >= T_ATTACK - 1e-9]
    states = "/".join(p.STATE_NAMES[d.state] for d in r.segment.drives)
    chambers = rows.x[:, 14:22]
    ws = sc.plant.workspace
    qdeg = np.degrees(rows.x[:, :3])
    beyond = max(
        max(qdeg[:, i].max() - ws.bounds_deg(a)[1], ws.bounds_deg(a)[0] - qdeg[:, i].min())
        for i, a in enumerate(("psi", "theta", "phi"))
    )
    return {
        "beyond_workspace": float(beyond),
        "detected_after": min(noticed) - T_ATTACK if noticed else -1.0,
        "reaction": f"{MODE_NAMES.get(int(rows.diag[-1, D_MODE]), '?')}, drives {states}",
        "max_angle": float(np.degrees(np.abs(rows.x[:, :3])).max()),
        "chamber_min": float(chambers.min() / 1e6),
        "chamber_max": float(chambers.max() / 1e6),
        "drives_lost_at_end": len(s["unrecovered_drives"]),
        "relief_mpa": sc.plant.cylinder.relief_pressure_pa / 1e6,
    }


def main(names: list[str]) -> None:
    table = attacks()
    safe = 0
    for name in names or list(table):
        m = measure(name, *table[name]())
        if "error" in m:
            print(f"{name}_error: {m['error']}")
            continue
        print(f"{name}_detected_after: {m['detected_after']:.3f} s")
        print(f"{name}_reaction: {m['reaction']}")
        print(f"{name}_max_angle: {m['max_angle']:.2f} deg")
        print(f"{name}_chamber_min: {m['chamber_min']:.2f} MPa")
        print(f"{name}_chamber_max: {m['chamber_max']:.2f} MPa")
        print(f"{name}_drives_lost_at_end: {m['drives_lost_at_end']} drives")
        print(f"{name}_beyond_workspace: {m['beyond_workspace']:.2f} deg")
        ok = m["beyond_workspace"] <= WORKSPACE_TOLERANCE_DEG and 0.5 <= m["chamber_min"]
        safe += ok and m["chamber_max"] < m["relief_mpa"]
    print(f"safe_attacks: {safe} of {len(names or table)}")


if __name__ == "__main__":
    main(sys.argv[1:])
