"""Sweep files: a base scenario and the parameters to vary (strict TOML).

::

    scenario = "default"            # the embedded default, or a path relative to this file
    controller = "vsc"              # optional: vsc | pd | pid (else the scenario's)
    samples = 200                   # Monte Carlo draws (per grid point); --samples overrides
    seed = 1                        # the sweep's seed: same file + seed = same table
    sampling = "random"             # or "latin_hypercube"
    noise = "per_sample"            # sensor-noise seed per run, or "fixed" (the scenario's)
    rerun_worst = 3                 # re-run the worst samples with full logs and reports

    [set]                           # fixed overrides for every run, by scenario path
    duration_s = 6.0

    [vary."plant.payload.mass_kg"]  # a distribution ...
    distribution = "uniform"        # uniform | normal | log_uniform | choice
    low = 100.0
    high = 160.0                    # normal: mean, std, and optional low/high bounds

    [vary."fault.leg"]              # ... or a grid: values = [...] or start/stop/num
    values = [1, 2, 3, 4]

A path names a scenario field by its tables (``plant.cylinder.bulk_modulus_pa``),
with ``[i]`` for one component of a vector (``disturbance.torque_step_nm[0]``).
Grid entries form a full factorial; every grid point gets the same
``samples`` Monte Carlo draws of the distributions (common random numbers).
A value outside its field's physical range is an error at load time.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy import stats
from scipy.stats import qmc

from engine.scenario import Scenario, default_scenario_path, read_scenario_data
from plant.config import ConfigError, build, read_toml
from plant.ranges import Range

MAX_STD_PER_WINDOW = 1e3
"""A truncated normal's std over its window (high - low), at most: wider is uniform there."""
DISTRIBUTIONS = ("uniform", "normal", "log_uniform", "choice")
MAX_RUNS = 100_000
"""Runs of one sweep (grid points x samples): every sample and its task are held in memory."""
_INDEXED = re.compile(r"^(?P<name>[a-z_][a-z0-9_]*)\[(?P<index>\d+)\]$")


@dataclass(frozen=True)
class FieldRef:
    """A scenario field named by its path: type, range and tuple component."""

    path: str
    keys: tuple[str, ...]
    index: int | None
    kind: type
    range: Range | None
    choices: tuple[Any, ...] = ()


@dataclass(frozen=True)
class Varied:
    ref: FieldRef
    distribution: str | None = None  # None: a grid
    grid: tuple[Any, ...] = ()
    low: float = math.nan
    high: float = math.nan
    mean: float = math.nan
    std: float = math.nan
    values: tuple[Any, ...] = ()  # choice

    def from_unit(self, u: np.ndarray) -> list[Any]:
        """Inverse CDF: the distribution's values at quantiles ``u`` in [0, 1)."""
        d = self.distribution
        if d == "uniform":
            x = self.low + u * (self.high - self.low)
        elif d == "log_uniform":
            x = np.exp(np.log(self.low) + u * (np.log(self.high) - np.log(self.low)))
        elif d == "normal":
            a = (self.low - self.mean) / self.std
            b = (self.high - self.mean) / self.std
            x = stats.truncnorm.ppf(u, a, b, loc=self.mean, scale=self.std)
        else:
            idx = np.minimum((u * len(self.values)).astype(int), len(self.values) - 1)
            return [self.values[i] for i in idx]
        return [self.ref.kind(round(v)) if self.ref.kind is int else float(v) for v in x]


@dataclass(frozen=True)
class SweepSpec:
    source: Path
    scenario_path: Path
    base: dict[str, Any]
    base_scenario: Scenario
    controller: str | None
    samples: int
    seed: int
    sampling: Literal["random", "latin_hypercube"]
    noise: Literal["per_sample", "fixed"]
    rerun_worst: int
    fixed: dict[str, Any] = field(default_factory=dict)
    varied: tuple[Varied, ...] = ()

    @property
    def grid(self) -> tuple[Varied, ...]:
        return tuple(v for v in self.varied if v.distribution is None)

    @property
    def random(self) -> tuple[Varied, ...]:
        return tuple(v for v in self.varied if v.distribution is not None)

    @property
    def draws(self) -> int:
        return self.samples if self.random else 1

    @property
    def n_runs(self) -> int:
        return math.prod(len(v.grid) for v in self.grid) * self.draws


_TOP_KEYS = {
    "scenario", "controller", "samples", "seed", "sampling", "noise", "rerun_worst", "set",
    "vary",
}  # fmt: skip


def load_sweep(path: str | Path, samples: int | None = None) -> SweepSpec:
    """Read and check a sweep file; every error names the file and the field."""
    p = Path(path)
    data = read_toml(p)
    src = str(p)

    def fail(where: str, why: str) -> ConfigError:
        return ConfigError(src, where, why)

    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise fail(unknown[0], f"unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    scen = data.get("scenario", "default")
    if not isinstance(scen, str):
        raise fail("scenario", 'must be a file path or "default"')
    scenario_path = default_scenario_path() if scen == "default" else (p.parent / scen).resolve()
    base = read_scenario_data(scenario_path)
    base_scenario = build(Scenario, base, str(scenario_path))
    controller = data.get("controller")
    if controller is not None and controller not in ("vsc", "pd", "pid"):
        raise fail("controller", f"{controller!r} is not one of vsc, pd, pid")
    n = _int(data, "samples", 100, 1, MAX_RUNS, fail) if samples is None else samples
    if not 1 <= n <= MAX_RUNS:
        raise ConfigError("--samples", "", f"{n} is outside 1..{MAX_RUNS}")
    seed = _int(data, "seed", 0, 0, 2**63 - 1, fail)
    rerun = _int(data, "rerun_worst", 3, 0, 100, fail)
    sampling = _choice(data, "sampling", ("random", "latin_hypercube"), fail)
    noise = _choice(data, "noise", ("per_sample", "fixed"), fail)

    fixed_raw = data.get("set", {})
    if not isinstance(fixed_raw, dict):
        raise fail("set", "must be a table of scenario paths and values")
    fixed = {k: _check_value(resolve(k, fail, "set."), v, fail, f"set.{k}") for k, v in
             fixed_raw.items()}  # fmt: skip
    vary_raw = data.get("vary", {})
    if not isinstance(vary_raw, dict) or not vary_raw:
        raise fail("vary", 'a sweep needs at least one [vary."path"] table')
    varied = tuple(_varied(k, v, fail) for k, v in vary_raw.items())
    # A file path written in the sweep file is relative to the sweep file, not to
    # the base scenario (which may be the embedded default, in the package).
    fixed = {k: _against(p, k, v) for k, v in fixed.items()}
    varied = tuple(
        dataclasses.replace(v, grid=tuple(_against(p, v.ref.path, x) for x in v.grid),
                            values=tuple(_against(p, v.ref.path, x) for x in v.values))
        for v in varied
    )  # fmt: skip
    both = sorted(set(fixed) & set(vary_raw))
    if both:
        raise fail(f"set.{both[0]}", "is also in [vary]")
    spec = SweepSpec(
        p, scenario_path, base, base_scenario, controller, n, seed, sampling, noise, rerun,
        fixed, varied,
    )  # fmt: skip
    if spec.n_runs > MAX_RUNS:
        raise fail("vary", f"{spec.n_runs} runs exceed {MAX_RUNS}")
    return spec


def _against(sweep_file: Path, path: str, value: Any) -> Any:
    """``value`` of the scenario field ``path``, a file path made absolute against the
    sweep file's folder when the field is one (``reference.path``)."""
    if path.split(".")[-1] != "path" or not isinstance(value, str) or not value:
        return value
    return value if Path(value).is_absolute() else str((sweep_file.parent / value).resolve())


def _int(data: dict[str, Any], key: str, default: int, lo: int, hi: int, fail: Any) -> int:
    v = data.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise fail(key, f"must be an integer in {lo}..{hi}, got {v!r}")
    return v


def _choice(data: dict[str, Any], key: str, options: tuple[str, ...], fail: Any) -> Any:
    v = data.get(key, options[0])
    if v not in options:
        raise fail(key, f"{v!r} is not one of {', '.join(options)}")
    return v


def resolve(path: str, fail: Any, where: str = "vary.") -> FieldRef:
    """The scenario field a dotted path names, or an error naming the path."""
    cls: Any = Scenario
    keys: list[str] = []
    index = None
    parts = path.split(".")
    for n, part in enumerate(parts):
        m = _INDEXED.match(part)
        name = m["name"] if m else part
        fields = {f.name: f for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) \
            else {}  # fmt: skip
        if name not in fields:
            known = ", ".join(sorted(fields)) or "none: it is a value"
            raise fail(f"{where}{path}", f"no field {name!r} in {'.'.join(keys) or 'scenario'} "
                       f"(fields: {known})")  # fmt: skip
        keys.append(name)
        hints = typing.get_type_hints(cls)
        tp = hints[name]
        rng = getattr(cls, "RANGES", {}).get(name)
        if n < len(parts) - 1:
            if not dataclasses.is_dataclass(tp):
                raise fail(f"{where}{path}", f"{'.'.join(keys)} is a value, not a table")
            cls = tp
            continue
        origin = typing.get_origin(tp)
        if m:
            if origin is not tuple:
                raise fail(f"{where}{path}", f"{name} is not a vector; drop the [index]")
            args = typing.get_args(tp)
            index = int(m["index"])
            if index >= len(args):
                raise fail(f"{where}{path}", f"{name} has {len(args)} components")
            tp = args[index]
            origin = typing.get_origin(tp)
        if dataclasses.is_dataclass(tp) or origin is tuple:
            raise fail(f"{where}{path}", f"{'.'.join(keys)} is not a single value"
                       + (" (use [i] for one component)" if origin is tuple else ""))  # fmt: skip
        if typing.get_origin(tp) is Literal:
            return FieldRef(path, tuple(keys), index, str, None, typing.get_args(tp))
        kind = {float: float, int: int, bool: bool, str: str}.get(tp)
        if kind is None:
            raise fail(f"{where}{path}", f"{name} cannot be varied")
        return FieldRef(path, tuple(keys), index, kind, rng)
    raise fail(f"{where}{path}", "empty path")


def _check_value(ref: FieldRef, v: Any, fail: Any, where: str) -> Any:
    if ref.kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, ref.kind) or (ref.kind is int and isinstance(v, bool)):
        raise fail(where, f"must be {ref.kind.__name__}, got {v!r}")
    if ref.choices and v not in ref.choices:
        raise fail(where, f"{v!r} is not one of {', '.join(map(repr, ref.choices))}")
    number = float(typing.cast(float, v)) if ref.kind in (int, float) else 0.0
    if not math.isfinite(number):
        raise fail(where, f"must be finite, got {v!r}")
    r = ref.range
    if r is not None and ref.kind in (int, float) and not r.lo <= number <= r.hi:
        raise fail(where, f"{v!r} is outside {r.lo:g}..{r.hi:g} {r.unit} ({r.why})")
    return v


def _varied(path: str, t: Any, fail: Any) -> Varied:
    where = f"vary.{path}"
    if not isinstance(t, dict):
        raise fail(where, "must be a table (distribution = ... or values = [...])")
    ref = resolve(path, fail)
    keys = set(t)
    if "distribution" not in keys and ("values" in keys or "start" in keys):
        allowed = {"values"} if "values" in keys else {"start", "stop", "num"}
        extra = sorted(keys - allowed)
        if extra:
            raise fail(f"{where}.{extra[0]}", "unknown key for a grid")
        if "values" in keys:
            raw = t["values"]
            if not isinstance(raw, list) or not raw:
                raise fail(f"{where}.values", "must be a non-empty list")
            grid = tuple(_check_value(ref, v, fail, f"{where}.values") for v in raw)
        else:
            if ref.kind is not float:
                raise fail(where, "start/stop/num is for float fields; use values = [...]")
            num = t.get("num")
            if not isinstance(num, int) or isinstance(num, bool) or not 1 <= num <= MAX_RUNS:
                raise fail(f"{where}.num", f"must be an integer in 1..{MAX_RUNS} (the most runs "
                           f"a sweep holds), got {num!r}")  # fmt: skip
            lo = _check_value(ref, t.get("start"), fail, f"{where}.start")
            hi = _check_value(ref, t.get("stop"), fail, f"{where}.stop")
            grid = tuple(float(v) for v in np.linspace(lo, hi, num))
        return Varied(ref, None, grid)
    dist = t.get("distribution")
    if dist not in DISTRIBUTIONS:
        raise fail(f"{where}.distribution", f"{dist!r} is not one of {', '.join(DISTRIBUTIONS)} "
                   "(or give a grid: values = [...])")  # fmt: skip
    need = {"uniform": {"low", "high"}, "log_uniform": {"low", "high"},
            "normal": {"mean", "std"}, "choice": {"values"}}[dist]  # fmt: skip
    allowed = need | {"distribution"} | ({"low", "high"} if dist == "normal" else set())
    extra, missing = sorted(keys - allowed), sorted(need - keys)
    if extra:
        raise fail(f"{where}.{extra[0]}", f"unknown key for {dist}")
    if missing:
        raise fail(f"{where}.{missing[0]}", f"{dist} needs {', '.join(sorted(need))}")
    if dist == "choice":
        raw = t["values"]
        if not isinstance(raw, list) or not raw:
            raise fail(f"{where}.values", "must be a non-empty list")
        return Varied(ref, dist, values=tuple(_check_value(ref, v, fail, f"{where}.values")
                                              for v in raw))  # fmt: skip
    if ref.kind not in (int, float):
        raise fail(where, f"{dist} needs a numeric field; use choice for {ref.kind.__name__}")
    num = dataclasses.replace(ref, kind=float)
    if dist == "normal":
        mean = _check_value(num, t["mean"], fail, f"{where}.mean")
        std = t["std"]
        if not isinstance(std, int | float) or isinstance(std, bool) or not std > 0:
            raise fail(f"{where}.std", f"must be a positive number, got {std!r}")
        r = ref.range
        lo = _check_value(num, t.get("low", r.lo if r else -math.inf), fail, f"{where}.low") \
            if "low" in t or r else -math.inf  # fmt: skip
        hi = _check_value(num, t.get("high", r.hi if r else math.inf), fail, f"{where}.high") \
            if "high" in t or r else math.inf  # fmt: skip
        if not lo < hi:
            raise fail(f"{where}.high", f"must exceed low ({lo!r})")
        if not std <= MAX_STD_PER_WINDOW * (hi - lo):  # truncnorm then returns the mean
            raise fail(f"{where}.std", f"{std:g} is more than {MAX_STD_PER_WINDOW:g} times the "
                       f"window {lo:g}..{hi:g}: inside it the draws are uniform; use "
                       'distribution = "uniform"')  # fmt: skip
        return Varied(ref, dist, low=lo, high=hi, mean=mean, std=float(std))
    lo = _check_value(num, t["low"], fail, f"{where}.low")
    hi = _check_value(num, t["high"], fail, f"{where}.high")
    if not lo < hi:
        raise fail(f"{where}.high", f"must exceed low ({lo!r})")
    if dist == "log_uniform" and not lo > 0:
        raise fail(f"{where}.low", "log_uniform needs low > 0")
    return Varied(ref, dist, low=lo, high=hi)


# ------------------------------------------------------------------ samples


@dataclass(frozen=True)
class Sample:
    sample_id: int
    seed: int
    values: dict[str, Any]


def samples(spec: SweepSpec) -> list[Sample]:
    """Every run of the sweep, in sample-id order; a function of the file and
    seed alone (not of workers or completion order)."""
    rng = np.random.default_rng(spec.seed)
    rand = spec.random
    if rand:
        if spec.sampling == "latin_hypercube":
            u = qmc.LatinHypercube(d=len(rand), seed=rng).random(spec.draws)
        else:
            u = rng.random((spec.draws, len(rand)))
        columns = [v.from_unit(u[:, j]) for j, v in enumerate(rand)]
    else:
        columns = []
    grid_points = list(_product([v.grid for v in spec.grid]))
    out = []
    for g, point in enumerate(grid_points):
        for j in range(spec.draws):
            sid = g * spec.draws + j
            values = {v.ref.path: x for v, x in zip(spec.grid, point, strict=True)}
            values.update({v.ref.path: col[j] for v, col in zip(rand, columns, strict=True)})
            out.append(Sample(sid, run_seed(spec, sid), values))
    return out


def _product(lists: list[tuple[Any, ...]]) -> Any:
    import itertools

    return itertools.product(*lists)


def run_seed(spec: SweepSpec, sample_id: int) -> int:
    if spec.noise == "fixed":
        return spec.base_scenario.seed
    state = np.random.SeedSequence([spec.seed, sample_id]).generate_state(1, np.uint64)[0]
    return int(state) & (2**63 - 1)


def scenario_data(spec: SweepSpec, sample: Sample) -> dict[str, Any]:
    """The scenario TOML data of one run: the base, the fixed and the varied values."""
    import copy

    data = copy.deepcopy(spec.base)
    for path, value in {**spec.fixed, **sample.values}.items():
        _set(data, spec, path, value)
    if spec.noise == "per_sample" and "seed" not in sample.values and "seed" not in spec.fixed:
        data["seed"] = sample.seed
    return data


def _set(data: dict[str, Any], spec: SweepSpec, path: str, value: Any) -> None:
    ref = resolve(path, lambda w, why: ConfigError("sweep", w, why))
    node = data
    for k in ref.keys[:-1]:
        node = node.setdefault(k, {})
    last = ref.keys[-1]
    if ref.index is not None:
        current: Any = spec.base_scenario
        for k in ref.keys:
            current = getattr(current, k)
        vec = list(node.get(last, current))
        vec[ref.index] = value
        node[last] = vec
    else:
        node[last] = value
