"""The closed loop with the drives wired directly, as one compiled kernel.

The Python loop in :mod:`engine.closed_loop` calls the plant, the sensors,
the controller and the direct link once per cycle from Python; that
per-cycle overhead was about half of a run. Here the same kernels are
called, in the same order and on the same arrays, from one numba loop over
a block of cycles, so the result is the Python loop's to the last bit
(``tests/engine/test_compiled_loop.py``). The caller runs it block by block
(a log flush, a progress update, a stop request between blocks).

Only the direct link: a CAN link (hil/) lives in Python, and so does any
controller that is not one of the compiled kernels; both keep the Python loop.

The controller's cycle time is read from the monotonic clock inside the
loop (``clock_gettime`` through an LLVM intrinsic: ctypes would make the
kernel uncacheable), so the logs keep their cycle-time histogram.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from controller.base import N_MEAS
from controller.baselines import pd_cycle, pid_cycle
from controller.governor import GP, GR, governor_cycle
from controller.vsc import vsc_cycle
from plant.layout import Layout, entries
from plant.model import C, _leg_motion_into, rk4_advance
from plant.sensors import measure_into
from plant.state import U
from plant.types import F64

KIND_VSC, KIND_PD, KIND_PID = 0, 1, 2
_KINDS = {id(vsc_cycle): KIND_VSC, id(pd_cycle): KIND_PD, id(pid_cycle): KIND_PID}

_CLOCK_MONOTONIC = 1


@intrinsic
def monotonic_ns(typingctx: Any) -> Any:
    """CLOCK_MONOTONIC in nanoseconds (int64), callable from compiled code."""
    del typingctx

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        i64, i32 = ir.IntType(64), ir.IntType(32)
        timespec = ir.LiteralStructType([i64, i64])
        fnty = ir.FunctionType(i32, [i32, timespec.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
        ts = cgutils.alloca_once(builder, timespec)
        builder.call(fn, [i32(_CLOCK_MONOTONIC), ts])
        sec = builder.load(cgutils.gep(builder, ts, 0, 0))
        nsec = builder.load(cgutils.gep(builder, ts, 0, 1))
        return builder.add(builder.mul(sec, i64(1_000_000_000)), nsec)

    return types.int64(), codegen


@njit(cache=True)
def clock_ns() -> int:
    """:func:`monotonic_ns` from Python (an intrinsic is callable only from compiled code)."""
    return monotonic_ns()  # type: ignore[call-arg]


def controller_kind(controller: Any) -> int:
    """KIND_* of a compiled controller, or -1 (run it in the Python loop)."""
    cycle = getattr(controller, "cycle", None)
    return _KINDS.get(id(cycle), -1) if cycle is not None else -1


class EventFields(NamedTuple):
    """The scenario's events packed for the kernel (see pack_events)."""

    fault_leg: int = entries(1, "", "faulted leg 1-4, 0: none")
    fault_t: int = entries(1, "s", "when the drive fails")
    fault_float: int = entries(1, "", "1.0: its fail-safe is float, 0.0: block")
    fault_hold: int = entries(1, "", "1.0: its block closes load-holding valves")
    dist_t: int = entries(1, "s", "when the torque step starts")
    dist_tau: int = entries(3, "N m", "the torque step")
    delay: int = entries(1, "", "1.0: a cycle of computation delay")
    latency: int = entries(1, "cycles", "sensor latency")
    diag_t: int = entries(1, "s", "when the controller learns of the fault (diagnosis delay)")
    ps0: int = entries(1, "Pa", "the plant's supply pressure before a change")
    supply_t: int = entries(1, "s", "when the supply pressure starts to change")
    supply_p: int = entries(1, "Pa", "the supply pressure it changes to, 0: no change")
    supply_ramp: int = entries(1, "s", "how long the change takes (0: a step)")


EVENTS = Layout(EventFields)
EV = EVENTS.at
N_EV = EVENTS.size


def pack_events(scenario: Any) -> F64:
    """The scenario's fault, disturbance and computation delay as a flat array."""
    from engine.scenario import EVENT_TOL_S

    f, d, sup = scenario.fault, scenario.disturbance, scenario.supply
    return EVENTS.pack(
        fault_leg=f.leg,
        fault_t=f.time_s - EVENT_TOL_S,
        fault_float=1.0 if f.fail_safe() == "float" else 0.0,
        fault_hold=1.0 if f.fail_safe() == "block" and f.load_holding else 0.0,
        dist_t=d.torque_step_time_s - EVENT_TOL_S,
        dist_tau=d.torque_step_nm,
        delay=1.0 if scenario.computation_delay else 0.0,
        latency=scenario.latency_cycles,
        diag_t=f.time_s + f.diagnosis_delay_s - EVENT_TOL_S,
        ps0=scenario.plant.cylinder.supply_pressure_pa,
        supply_t=sup.time_s - EVENT_TOL_S,
        supply_p=sup.pressure_pa,
        supply_ramp=sup.ramp_s,
    )


@njit(cache=True)
def supply_pressure_at(t: float, ps0: float, t0: float, p1: float, ramp: float) -> float:
    """Supply pressure (Pa) at time t (s): ps0 until t0, then linearly to p1
    over ``ramp`` s (0: a step); p1 = 0: ps0 throughout (no change).

    The one formula the compiled, Python and HIL loops use (called from
    Python it is the same machine code, so the loops agree to the bit).
    """
    if p1 <= 0.0 or t < t0:
        return ps0
    if ramp > 0.0 and t < t0 + ramp:
        return ps0 + (p1 - ps0) * ((t - t0) / ramp)
    return p1


@njit(cache=True)
def _controller_cycle(kind, state, meas, ref, health, model, base, plat, gains, scratch, u, diag):  # type: ignore[no-untyped-def,unused-ignore]
    if kind == KIND_VSC:
        vsc_cycle(state, meas, ref, health, model, base, plat, gains, scratch, u, diag)
    elif kind == KIND_PD:
        pd_cycle(state, meas, ref, health, model, base, plat, gains, scratch, u, diag)
    else:
        pid_cycle(state, meas, ref, health, model, base, plat, gains, scratch, u, diag)


@njit(cache=True, inline="always")
def _put(rows: F64, k: int, src: F64, start: int, n: int) -> None:
    """rows[k, :n] = src[start : start + n], without a temporary copy."""
    for i in range(n):
        rows[k, i] = src[start + i]


@njit(cache=True)
def run_cycles(  # type: ignore[no-untyped-def,unused-ignore]
    k0, k1, t, x, plant, ctl, ev, noise, hist, ref, u_cmd, u_prev, u_in, meas, health, diag, rows,
    governed,
):  # fmt: skip
    """Cycles k0 .. k1-1 of the closed loop (engine.closed_loop's steps 1-5).

    ``plant`` = (constants, base, plat, home lengths, sensor params, step h,
    steps per cycle, RK4 work, scratch); ``ctl`` = (kind, state, model
    constants, base, plat, packed gains, scratch); ``rows`` = (x, meas, diag,
    u, tau_ext, bypass, health, legs, cycle_time_us, governor), each (N, ...); ``hist``
    (latency + 1, 16) the sensor samples the latency holds (DirectLink.history);
    ``governed``: engine.closed_loop.governor_args (the reference governor
    writes each cycle's governed row into ``ref[k]``).
    Returns (k, bad state index, RK4 step) of a diverged step, or (k1, -1, 0).
    """
    p, base, plat, home, sp, h, steps, work, pscr = plant
    kind, cstate, model, mbase, mplat, gains, cscr = ctl
    rx, rmeas, rdiag, ru, rtau, rbyp, rhealth, rlegs, rct, rgov = rows
    g_state, g_par, g_ref, g_up, g_down = governed
    governing = g_par[GP.on] != 0.0
    fault_leg = int(ev[EV.fault_leg])
    for k in range(k0, k1):
        tk = t[k]
        failed = fault_leg - 1 if fault_leg > 0 and tk >= ev[EV.fault_t] else -1
        _put(rx, k, x, 0, x.size)
        _leg_motion_into(x, base, plat, home, pscr, rlegs[k])
        nh = hist.shape[0]
        measure_into(x, base, plat, home, sp, noise[k], pscr, hist[k % nh])
        late = hist[max(k - int(ev[EV.latency]), 0) % nh]
        for i in range(meas.size):
            meas[i] = late[i]
        for i in range(4):
            health[i] = 1.0
        if failed >= 0 and tk >= ev[EV.diag_t]:  # as DirectLink.read, once diagnosed
            health[failed] = ev[EV.fault_float] - 1.0
        if governing:
            governor_cycle(g_state, g_par, g_ref, g_up, g_down, meas, health, ref[k], rgov[k])
        else:
            rgov[k, GR.scale], rgov[k, GR.t_ref] = 1.0, tk
        c0: int = monotonic_ns()  # type: ignore[call-arg]
        _controller_cycle(
            kind, cstate, meas[:N_MEAS], ref[k], health, model, mbase, mplat, gains, cscr, u_cmd,
            diag,
        )  # fmt: skip
        rct[k] = (monotonic_ns() - c0) * 1e-3  # type: ignore[call-arg,unused-ignore]
        delayed = ev[EV.delay] != 0.0
        on = tk >= ev[EV.dist_t]
        for i in range(4):
            u_in[U.valve + i] = u_prev[i] if delayed else u_cmd[i]
            if delayed:
                u_prev[i] = u_cmd[i]
            u_in[U.bypass + i] = 0.0
            u_in[U.hold + i] = 0.0
        if failed >= 0:
            u_in[U.valve + failed] = 0.0
            u_in[U.bypass + failed] = ev[EV.fault_float]
            u_in[U.hold + failed] = ev[EV.fault_hold]
        for i in range(3):
            u_in[U.tau + i] = ev[EV.dist_tau + i] if on else 0.0
        _put(rmeas, k, meas, 0, meas.size)
        _put(rdiag, k, diag, 0, diag.size)
        _put(ru, k, u_in, U.valve, 4)
        _put(rbyp, k, u_in, U.bypass, 4)
        _put(rhealth, k, health, 0, 4)
        _put(rtau, k, u_in, U.tau, 3)
        # The supply the valves see this cycle (the plant's constant: no change).
        p[C.ps] = supply_pressure_at(
            tk, ev[EV.ps0], ev[EV.supply_t], ev[EV.supply_p], ev[EV.supply_ramp]
        )
        bad, step = rk4_advance(x, u_in, p, base, plat, h, steps, work, pscr)
        if bad >= 0:
            return k, bad, step
    return k1, -1, 0
