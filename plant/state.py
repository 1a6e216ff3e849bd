"""Layouts of the plant's state and input vectors and of its leg-motion
output (plant.model, plant.sensors).

Apart from plant.model so that the sensor kernel, which plant.model
imports, reads the same state layout. A run's log rows (engine.mcap_log.LogBlock)
hold these vectors as they are: ``rows.x[:, STATE.slice("pa")]`` is the
p_A states of every row.
"""

from __future__ import annotations

from typing import NamedTuple

from plant.layout import Layout, entries


class StateFields(NamedTuple):
    """The plant's state vector x, SI (plant.model)."""

    q: int = entries(3, "rad", "platform angles (psi, theta, phi)")
    w: int = entries(3, "rad/s", "angular velocity omega in the fixed frame")
    y: int = entries(4, "1", "normalised spool positions y_i")
    yd: int = entries(4, "1/s", "spool velocities ydot_i")
    pa: int = entries(4, "Pa", "piston-side pressure states p_A,i (a void's below p_vap)")
    pb: int = entries(4, "Pa", "rod-side pressure states p_B,i")


STATE = Layout(StateFields)
S = STATE.at


class InputFields(NamedTuple):
    """The plant's input vector u (plant.model), held over each call."""

    valve: int = entries(4, "1", "valve commands in [-1, 1] (clipped)")
    tau: int = entries(3, "N m", "external torque about O in the fixed frame")
    bypass: int = entries(4, "1", "bypass openings in [0, 1]: a faulted drive's float")
    hold: int = entries(
        4,
        "1",
        "load-holding (pilot-operated check) valves closed when > 0.5: a faulted "
        "drive's block: no flow out of the chambers, in only above the cracking pressure",
    )


INPUTS = Layout(InputFields)
U = INPUTS.at


class LegMotionFields(NamedTuple):
    """The true leg motion plant.model's leg-motion kernel writes (the log's legs rows)."""

    position: int = entries(4, "m", "piston positions x_i = l_i - l_i(home)")
    velocity: int = entries(4, "m/s", "piston velocities xdot_i = J_i . omega")


LEGS = Layout(LegMotionFields)
LG = LEGS.at
