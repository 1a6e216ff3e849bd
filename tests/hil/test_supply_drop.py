"""A [supply] drop over the lockstep HIL loop: the machine behind the drives
sees it as the direct link's plant does."""

from __future__ import annotations

import dataclasses

import numpy as np

from controller.base import REFERENCE
from engine.closed_loop import run_closed_loop
from engine.hil_params import HilParams
from engine.scenario import SupplyConfig
from hil.run import run_lockstep
from plant.model import S
from plant.state import STATE


def test_lockstep_supply_drop_equals_the_direct_one(hil_scenario):
    sc = dataclasses.replace(
        hil_scenario, duration_s=1.2, computation_delay=True,
        supply=SupplyConfig(time_s=0.4, pressure_pa=14e6, ramp_s=0.1),
    )  # fmt: skip
    can = run_lockstep(sc, HilParams(), show_progress=False).run.rows
    direct = run_closed_loop(sc, show_progress=False).rows
    undropped = run_closed_loop(
        dataclasses.replace(sc, supply=SupplyConfig()), show_progress=False
    ).rows
    after = slice(int(0.6 / sc.period_s), None)
    # The drop moves the chamber pressures by this much (Pa) in the direct run ...
    effect = np.abs(direct.x[after, S.pa :] - undropped.x[after, S.pa :]).max()
    # ... and the CAN run follows the dropped run, not the undropped one,
    # within what the CAN quantisation changes.
    gap = np.abs(can.x[after, S.pa :] - direct.x[after, S.pa :]).max()
    assert effect > 1e5 and gap < 0.1 * effect, (effect, gap)
    e_can, e_dir = (
        can.x[:, STATE.slice("q")] - can.ref[:, REFERENCE.slice("q")],
        direct.x[:, STATE.slice("q")] - direct.ref[:, REFERENCE.slice("q")],
    )
    assert np.abs(e_can - e_dir).max() < 2.5e-5  # rad, as without the drop (test_lockstep)
