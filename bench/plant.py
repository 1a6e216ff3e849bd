"""Benchmark: the plant's fixed-step RK4 kernel vs the same model integrated
through python-control and scipy.integrate.solve_ivp (RK45), side by side.

Open-loop valve commands shaped like a controller's output: each command is
held for 1 ms; a multi-sine of a few per cent of full spool plus small
seeded noise. The library paths use the plain-numpy derivative of
plant.numpy_reference, as a user of those libraries would write it.

Prints real-time factors, ratios to ours and the largest state differences
between the three paths (angles in deg, pressures in MPa, spool in %).
"""

from __future__ import annotations

import os
import sys

# This file is named like the package it measures; drop bench/ from the
# import path so that `import plant` finds the package, not this script.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import control  # noqa: E402
import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

from plant.model import N_INPUTS, N_STATES, Plant  # noqa: E402
from plant.numpy_reference import derivatives, reference_params  # noqa: E402
from plant.state import INPUTS, STATE  # noqa: E402

HOLD_S = 1e-3


def command_pattern(duration_s: float, seed: int = 1) -> np.ndarray:
    """(M, 11) inputs: valve multi-sine + noise, no external torque, bypasses closed."""
    n = int(round(duration_s / HOLD_S))
    t = np.arange(n) * HOLD_S
    rng = np.random.default_rng(seed)
    u = np.zeros((n, N_INPUTS))
    for i in range(4):
        u[:, i] = (
            0.03 * np.sin(2 * np.pi * (0.7 + 0.4 * i) * t + i)
            + 0.015 * np.sin(2 * np.pi * (3.1 + i) * t)
            + 0.005 * np.sin(2 * np.pi * 11.3 * t + 2 * i)
            + 0.002 * rng.standard_normal(n)
        )
    return u


def run_ours(plant: Plant, x0: np.ndarray, u: np.ndarray, repeats: int) -> tuple[float, np.ndarray]:
    plant.simulate(x0, u[:5], HOLD_S)  # compile / load cache
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, xs = plant.simulate(x0, u, HOLD_S)
        best = min(best, time.perf_counter() - t0)
    return best, xs


def zoh(u: np.ndarray):  # type: ignore[no-untyped-def]
    def at(t: float) -> np.ndarray:
        return u[min(int(t / HOLD_S), len(u) - 1)]

    return at


ATOL = np.array([1e-10] * 3 + [1e-9] * 3 + [1e-9] * 4 + [1e-6] * 4 + [1.0] * 8)


def run_solve_ivp(params, x0, u):  # type: ignore[no-untyped-def]
    ufun = zoh(u)
    t_end = len(u) * HOLD_S
    t_eval = np.arange(len(u) + 1) * HOLD_S
    t0 = time.perf_counter()
    sol = solve_ivp(
        lambda t, x: derivatives(t, x, ufun(t), params), (0, t_end), x0, method="RK45",
        t_eval=t_eval, rtol=1e-7, atol=ATOL,
    )  # fmt: skip
    return time.perf_counter() - t0, sol.y.T


def run_python_control(params, x0, u):  # type: ignore[no-untyped-def]
    sys = control.nlsys(
        derivatives, None, inputs=N_INPUTS, outputs=N_STATES, states=N_STATES, params=params,
        name="platform",
    )  # fmt: skip
    # A held command as samples: each value at the start and just before the
    # end of its hold interval, so the library's linear interpolation is a ZOH.
    n = len(u)
    starts = np.arange(n) * HOLD_S
    t = np.empty(2 * n + 1)
    t[0:-1:2] = starts
    t[1:-1:2] = starts + HOLD_S * (1 - 1e-6)
    t[-1] = n * HOLD_S
    uu = np.repeat(u, 2, axis=0)
    uu = np.vstack([uu, u[-1]])
    t0 = time.perf_counter()
    resp = control.input_output_response(
        sys, t, uu.T, x0, solve_ivp_method="RK45",
        solve_ivp_kwargs={"rtol": 1e-7, "atol": ATOL},
    )  # fmt: skip
    elapsed = time.perf_counter() - t0
    states = np.asarray(resp.states).T
    return elapsed, np.vstack([states[0:-1:2], states[-1]])


def max_difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    d = np.abs(a - b)
    return (
        float(np.degrees(d[:, STATE.slice("q")].max())),
        float(d[:, STATE.slice("pa", "pb")].max() / 1e6),
        float(d[:, STATE.slice("y")].max() * 100),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds (default 2)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    plant = Plant()
    x0 = plant.equilibrium()
    u = command_pattern(args.duration)
    u[:, INPUTS.slice("valve")] += plant.holding_command(x0)[INPUTS.slice("valve")]
    params = reference_params(plant.config)

    t_ours, xs_ours = run_ours(plant, x0, u, args.repeats)
    t_ivp, xs_ivp = run_solve_ivp(params, x0, u)
    t_ctl, xs_ctl = run_python_control(params, x0, u)

    rtf_ours = args.duration / t_ours
    rtf_ivp = args.duration / t_ivp
    rtf_ctl = args.duration / t_ctl
    for label, other in (("solve_ivp", xs_ivp), ("python_control", xs_ctl)):
        dq, dp, dy = max_difference(xs_ours, other)
        print(f"max_diff_angle_vs_{label}: {dq:.3g} deg")
        print(f"max_diff_pressure_vs_{label}: {dp:.3g} MPa")
        print(f"max_diff_spool_vs_{label}: {dy:.3g} %")
    print(f"angle_excursion: {np.degrees(np.abs(xs_ours[:, STATE.slice('q')]).max()):.3f} deg")
    print(f"step: {plant.step_s:g} s")
    print(f"real_time_factor_solve_ivp: {rtf_ivp:.3g} x")
    print(f"real_time_factor_python_control: {rtf_ctl:.3g} x")
    print(f"speedup_vs_solve_ivp: {rtf_ours / rtf_ivp:.0f} x")
    print(f"speedup_vs_python_control: {rtf_ours / rtf_ctl:.0f} x")
    print(f"real_time_factor: {rtf_ours:.1f} x")


if __name__ == "__main__":
    main()
