"""Gain tuning: differential evolution over a controller's gains, evaluated on Dask.

Why scipy's differential evolution rather than Optuna: the objective is a
closed-loop simulation, noisy-free (seeded) but non-smooth (saturation,
switching, mode changes), over 3-5 bounded dimensions; DE needs no
gradient, takes a ``workers`` map (here a Dask map, so the population of a
generation runs in parallel on the sweep's cluster), is deterministic for
a seed, and is already a dependency. Optuna's TPE would add a database
and a dependency for no gain at this size.

Every controller is tuned the same way (the equal-effort rule of the
comparison): the same scenario, objective, constraints and budget.

Objective: the worst axis' RMS tracking error in % of amplitude, the worst
over the tuning scenarios (by default a nominal one and one with softer
oil, smaller and slower valves and more friction: gains tuned on nominal
hydraulics alone sit at the edge of stability and oscillate on a machine
that differs). The
constraints (valve-command RMS, chattering index, minimum chamber
pressure, a safe run) enter as penalties: J = error + 100 * sum of the
relative violations; a diverged or unsafe run scores PENALTY_FAILED.

Each tunable gain is searched in log10 space; a vector gain (per axis) is
scaled as a whole, keeping the default's ratio between axes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from engine.metrics import MIN_PRESSURE_TARGET_PA
from engine.scenario import Scenario

PENALTY_FAILED = 1e3
PENALTY_WEIGHT = 100.0


@dataclass(frozen=True)
class Knob:
    """One tuned gain: its path in the controller's gains and its log10 bounds.

    ``scale`` knobs multiply the default (vectors keep their axis ratios);
    the others set the value itself.
    """

    path: str
    lo: float
    hi: float
    scale: bool = False


KNOBS: dict[str, tuple[Knob, ...]] = {
    "vsc": (
        Knob("lambda_per_s", 0.5, 2.7, scale=False),
        Knob("switching_nm", -1.0, 1.0, scale=True),
        Knob("boundary_layer_rad_s", -3.0, -0.5),
        Knob("damping_nm_s", -1.0, 1.0, scale=True),
        Knob("integral_per_s2", 1.0, 4.0),
        Knob("force_loop.gain_per_kn", -3.0, -0.5),
    ),
    # The PD is tuned with the integral and acceleration feed-forward the
    # VSC has (issue 21: like for like), each free to go towards zero.
    "pd": (
        Knob("kp_nm_per_rad", -1.0, 1.3, scale=True),
        Knob("kd_nm_s_per_rad", -1.0, 1.3, scale=True),
        Knob("ki_nm_per_rad_s", 5.0, 9.0),
        Knob("acceleration_feedforward", -2.0, 0.3),
        Knob("force_loop.gain_per_kn", -3.0, -0.5),
    ),
    "pid": (
        Knob("kp_per_m", 0.0, 3.0),
        Knob("ki_per_m_s", 0.0, 3.5),
        Knob("kd_s_per_m", -3.0, 0.5),
        Knob("internal_force_gain_per_kn", -4.0, -1.0),
    ),
}


@dataclass(frozen=True)
class Limits:
    """The constraints every tuned controller must respect."""

    command_rms: float = 0.08
    """Mean over the legs of the valve-command RMS (fraction of full spool)."""
    chattering_index: float = 1e-6
    """Mean valve-command power above 20 Hz (metrics' chattering index)."""
    min_pressure_mpa: float = MIN_PRESSURE_TARGET_PA / 1e6
    """Lowest chamber pressure (cavitation margin)."""


def gains_of(scenario: Scenario, kind: str) -> Any:
    return getattr(scenario, kind)


def apply(scenario: Scenario, kind: str, x: np.ndarray) -> Scenario:
    """The scenario with the controller's gains set from the log10 vector ``x``."""
    gains = gains_of(scenario, kind)
    for knob, v in zip(KNOBS[kind], x, strict=True):
        gains = _set(gains, knob.path.split("."), knob, 10.0 ** float(v))
    return dataclasses.replace(scenario, **{"controller": kind, kind: gains})


def _set(obj: Any, keys: list[str], knob: Knob, value: float) -> Any:
    name = keys[0]
    current = getattr(obj, name)
    if len(keys) > 1:
        return dataclasses.replace(obj, **{name: _set(current, keys[1:], knob, value)})
    if isinstance(current, tuple):
        new: Any = tuple(c * value if knob.scale else value for c in current)
    else:
        new = current * value if knob.scale else value
    return dataclasses.replace(obj, **{name: new})


def start_point(scenario: Scenario, kind: str) -> np.ndarray:
    """The log10 vector of the scenario's own gains (clipped into the bounds)."""
    gains = gains_of(scenario, kind)
    x = []
    for knob in KNOBS[kind]:
        if knob.scale:
            x.append(0.0)
            continue
        v: Any = gains
        for k in knob.path.split("."):
            v = getattr(v, k)
        v = v[0] if isinstance(v, tuple) else v
        x.append(math.log10(v) if v > 0 else knob.lo)
    lo = np.array([k.lo for k in KNOBS[kind]])
    hi = np.array([k.hi for k in KNOBS[kind]])
    return np.clip(np.array(x), lo, hi)


def score(metrics: dict[str, Any], status: str, limits: Limits) -> tuple[float, dict[str, float]]:
    """(J, its parts) of one run's metrics."""
    from engine.batch import STATUS_OK, headline_error_pct

    if status != STATUS_OK or not metrics:
        return PENALTY_FAILED, {"failed": 1.0}
    err = headline_error_pct(metrics)
    eff = metrics["effort"]
    parts = {
        "error_pct": err,
        "command_rms": eff["command_rms_mean"],
        "chattering_index": eff["chattering_index_mean"],
        "min_pressure_mpa": metrics["pressures"]["min_mpa"],
    }
    violation = (
        max(0.0, parts["command_rms"] / limits.command_rms - 1.0)
        + max(0.0, parts["chattering_index"] / limits.chattering_index - 1.0)
        + max(0.0, 1.0 - parts["min_pressure_mpa"] / limits.min_pressure_mpa)
    )
    if not math.isfinite(err):
        return PENALTY_FAILED, {**parts, "failed": 1.0}
    return err + PENALTY_WEIGHT * violation, {**parts, "violation": violation}


class Scored(float):
    """J of one candidate, carrying its parts back from the worker (pickles as a float
    with a ``parts`` attribute)."""

    parts: dict[str, float]


def objective(x: np.ndarray, scenarios: tuple[Scenario, ...], kind: str, limits: Limits) -> float:
    """J at gains ``x`` (module level: Dask ships it by reference, not by pickle of code)."""
    j, parts = evaluate(x, scenarios, kind, limits)
    out = Scored(j)
    out.parts = parts
    return out


def evaluate(
    x: np.ndarray, scenarios: tuple[Scenario, ...], kind: str, limits: Limits
) -> tuple[float, dict[str, float]]:
    """The worst J over the tuning scenarios (gains that must work on each) and its parts."""
    from engine.batch import run_metrics
    from plant.config import ParameterError

    worst: tuple[float, dict[str, float]] = (-math.inf, {})
    for scenario in scenarios:
        try:
            sc = apply(scenario, kind, x)
        except ParameterError:
            return PENALTY_FAILED, {"failed": 1.0}
        status, _, metrics = run_metrics(sc, kind)
        j, parts = score(metrics, status, limits)
        if j > worst[0]:
            worst = (j, parts)
    return worst


@dataclass
class TuneResult:
    kind: str
    x: np.ndarray
    j: float
    parts: dict[str, float]
    start_j: float
    start_parts: dict[str, float]
    evaluations: int
    history: list[float]
    runs: int = 0
    """Closed-loop runs made (candidates x scenarios), at most the budget."""


MIN_POPULATION = 5
"""scipy's smallest differential-evolution population (its best2bin strategy)."""
CHECK_RUNS_PER_SCENARIO = 1
"""Runs left in the budget for the fragment read back and scored (hvsc tune)."""


def plan(budget: int, kind: str, n_scenarios: int) -> tuple[int, int]:
    """(population per dimension, generations after the first) of a search that
    makes at most ``budget`` closed-loop runs, including the fragment check;
    raises ValueError naming the smallest budget when even one population
    does not fit."""
    dim = len(KNOBS[kind])
    candidates = budget // n_scenarios - CHECK_RUNS_PER_SCENARIO
    smallest = n_scenarios * (max(MIN_POPULATION, dim) + CHECK_RUNS_PER_SCENARIO)
    if candidates < max(MIN_POPULATION, dim):
        raise ValueError(
            f"{budget} runs do not hold one population of {max(MIN_POPULATION, dim)} "
            f"candidates on {n_scenarios} scenario(s) plus the fragment check: at least "
            f"{smallest}"
        )
    per_dim = min(5, max(1, candidates // dim))
    population = max(MIN_POPULATION, per_dim * dim)
    return per_dim, candidates // population - 1


def tune(
    scenarios: tuple[Scenario, ...],
    kind: str,
    budget: int,
    limits: Limits,
    map_fn: Callable[[Callable[..., Any], Any], Any],
    seed: int = 0,
) -> TuneResult:
    """Differential evolution with at most ``budget`` closed-loop runs (each
    candidate runs every scenario; ``CHECK_RUNS_PER_SCENARIO`` per scenario are
    left for the fragment check), started from (and never worse than) the
    first scenario's own gains. The start and the result are scored from the
    evaluations the search made, not run again."""
    from scipy.optimize import differential_evolution

    knobs = KNOBS[kind]
    per_dim, maxiter = plan(budget, kind, len(scenarios))
    x0 = start_point(scenarios[0], kind)
    history: list[float] = []
    seen: list[tuple[np.ndarray, float, dict[str, float]]] = []

    def scored_map(func: Callable[..., Any], iterable: Any) -> list[float]:
        xs = [np.array(x, dtype=float) for x in iterable]
        results = list(map_fn(func, xs))
        seen.extend((x, float(r), dict(getattr(r, "parts", {}))) for x, r in
                    zip(xs, results, strict=True))  # fmt: skip
        return [float(r) for r in results]

    def progress(intermediate_result: Any) -> None:
        history.append(float(intermediate_result.fun))

    res = differential_evolution(
        objective, [(k.lo, k.hi) for k in knobs], args=(scenarios, kind, limits),
        popsize=per_dim, maxiter=maxiter, seed=seed, workers=scored_map, updating="deferred",
        polish=False, tol=0.0, init="latinhypercube", x0=x0, callback=progress,
    )  # fmt: skip
    candidates = len(seen)

    def lookup(x: np.ndarray) -> tuple[float, dict[str, float]]:
        nonlocal candidates
        for y, j, parts in seen:
            if np.allclose(x, y, rtol=1e-12, atol=1e-12):
                return j, parts
        candidates += 1  # not among the evaluations (scipy kept another copy)
        return evaluate(x, scenarios, kind, limits)

    j, parts = lookup(res.x)
    j0, parts0 = lookup(x0)
    return TuneResult(kind, res.x, j, parts, j0, parts0, candidates, history,
                      candidates * len(scenarios))  # fmt: skip


def fragment(scenario: Scenario, result: TuneResult, header: str) -> str:
    """The tuned gains as a scenario TOML fragment (an ``include`` of a scenario)."""
    gains = gains_of(apply(scenario, result.kind, result.x), result.kind)
    lines = [f"# {line}" for line in header.splitlines()] + ["", f"[{result.kind}]"]
    sub = []
    for f in dataclasses.fields(gains):
        v = getattr(gains, f.name)
        if dataclasses.is_dataclass(v):
            sub.append((f.name, v))
        else:
            lines.append(f"{f.name} = {_toml(v)}")
    for name, v in sub:
        lines += ["", f"[{result.kind}.{name}]"]
        lines += [f"{g.name} = {_toml(getattr(v, g.name))}" for g in dataclasses.fields(v)]
    return "\n".join(lines) + "\n"


def _toml(v: Any) -> str:
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)  # shortest exact form: the fragment scores what the optimiser found
    return repr(v) if not isinstance(v, str) else f'"{v}"'
