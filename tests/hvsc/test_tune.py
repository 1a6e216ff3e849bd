"""hvsc tune: the search space, the penalised objective, the optimiser, the fragment."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from engine.scenario import load_scenario
from hvsc.cli import main
from hvsc.tuning import (
    KNOBS,
    PENALTY_FAILED,
    Limits,
    TuneResult,
    apply,
    fragment,
    score,
    start_point,
    tune,
)
from plant.config import ConfigError


@pytest.fixture(scope="module")
def short():
    sc, _ = load_scenario(None)
    return dataclasses.replace(sc, duration_s=0.4)


@pytest.mark.parametrize("kind", ["vsc", "pd"])
def test_the_start_point_is_the_scenarios_own_gains(short, kind):
    """The scenario's own gains, but an option the scenario has off (0: the
    PD's integral and acceleration feed-forward), which a log-scale knob
    starts at its lowest value."""
    tuned = getattr(apply(short, kind, start_point(short, kind)), kind)
    own = getattr(short, kind)
    off = {k.path: 10.0**k.lo for k in KNOBS[kind] if not np.any(getattr(own, k.path, 1.0))}
    assert set(off) == ({"ki_nm_per_rad_s", "acceleration_feedforward"} if kind == "pd" else set())
    for field in dataclasses.fields(own):
        a, b = getattr(tuned, field.name), getattr(own, field.name)
        if field.name in off:
            np.testing.assert_allclose(np.ravel(a), off[field.name], rtol=1e-12)
        else:
            flat = dataclasses.astuple if dataclasses.is_dataclass(b) else (lambda v: v)
            np.testing.assert_allclose(np.ravel(flat(a)), np.ravel(flat(b)), rtol=1e-12)


def test_a_scale_knob_keeps_the_ratio_between_axes(short):
    x = start_point(short, "pd")
    x[0] += 1.0  # kp x 10
    kp = apply(short, "pd", x).pd.kp_nm_per_rad
    np.testing.assert_allclose(kp, 10 * np.array(short.pd.kp_nm_per_rad))


def metrics(err=1.0, rms=0.04, chatter=1e-7, p_min=3.0):
    axes = {a: {"rms_error_pct_of_amplitude": err} for a in ("psi", "theta", "phi")}
    return {**axes, "effort": {"command_rms_mean": rms, "chattering_index_mean": chatter},
            "pressures": {"min_mpa": p_min}}  # fmt: skip


def test_penalties_are_the_relative_violations():
    lim = Limits(command_rms=0.05, chattering_index=1e-6, min_pressure_mpa=0.5)
    assert score(metrics(), "ok", lim)[0] == 1.0
    assert score(metrics(rms=0.1), "ok", lim)[0] == pytest.approx(1.0 + 100 * 1.0)
    assert score(metrics(chatter=1.5e-6), "ok", lim)[0] == pytest.approx(1.0 + 100 * 0.5)
    assert score(metrics(p_min=0.25), "ok", lim)[0] == pytest.approx(1.0 + 100 * 0.5)
    assert score(metrics(), "unsafe", lim)[0] == PENALTY_FAILED
    assert score({}, "diverged", lim)[0] == PENALTY_FAILED


@pytest.mark.slow
def test_tuning_never_ends_worse_than_it_started_and_is_reproducible(short):
    runs = []
    for _ in range(2):
        r = tune((short,), "pd", 20, Limits(), lambda f, xs: list(map(f, xs)), seed=3)
        runs.append(r)
    a, b = runs
    assert a.j <= a.start_j
    np.testing.assert_array_equal(a.x, b.x)
    assert a.evaluations >= 15


def test_the_fragment_reads_back_as_the_tuned_gains(short, tmp_path):
    x = start_point(short, "vsc") + np.array([0.3, -0.2, 0.1, 0.05, 0.2, -0.1])
    res = TuneResult("vsc", x, 1.0, {}, 2.0, {}, 10, [])
    frag = tmp_path / "tuned.toml"
    frag.write_text(fragment(short, res, "header line"))
    (tmp_path / "run.toml").write_text('include = "tuned.toml"\nduration_s = 0.4\n')
    sc, _ = load_scenario(tmp_path / "run.toml")
    want = apply(short, "vsc", x).vsc
    for a, b in zip(dataclasses.astuple(sc.vsc), dataclasses.astuple(want), strict=True):
        np.testing.assert_array_equal(np.ravel(a), np.ravel(b))


def test_include_merges_under_the_including_file_and_refuses_cycles(tmp_path):
    (tmp_path / "a.toml").write_text(
        'include = "b.toml"\nseed = 1\n[vsc]\nlambda_per_s = [1.0, 2.0, 3.0]\n'
    )
    (tmp_path / "b.toml").write_text("seed = 2\nduration_s = 0.5\n")
    sc, _ = load_scenario(tmp_path / "a.toml")
    assert (sc.seed, sc.duration_s, sc.vsc.lambda_per_s) == (1, 0.5, (1.0, 2.0, 3.0))
    (tmp_path / "b.toml").write_text('include = "a.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_scenario(tmp_path / "a.toml")
    (tmp_path / "b.toml").write_text("sede = 2\n")  # a typo in an include is still caught
    with pytest.raises(ConfigError, match="sede"):
        load_scenario(tmp_path / "a.toml")
    (tmp_path / "a.toml").write_text('include = "missing.toml"\n')
    with pytest.raises(ConfigError, match="missing.toml.*not found"):
        load_scenario(tmp_path / "a.toml")


@pytest.mark.slow
def test_cli_tune_on_a_local_cluster_writes_a_fragment_that_scores_as_reported(tmp_path, capsys):
    scen = tmp_path / "tuning.toml"
    scen.write_text("duration_s = 0.5\n")
    out = tmp_path / "out"
    assert main(["tune", "--controller", "pid", "--scenario", str(scen), "--budget", "12",
                 "--out", str(out), "--workers", "1"]) == 0  # fmt: skip
    d = json.loads((out / "tune.json").read_text())
    assert d["knobs"] == [k.path for k in KNOBS["pid"]]
    assert d["tuned"]["J"] <= d["start"]["J"]
    # the fragment (exact floats) scores what the optimiser found
    assert d["tuned_from_fragment"]["J"] == d["tuned"]["J"]
    assert "[pid]" in (out / "tuned_pid.toml").read_text()
    assert main(["tune", "--controller", "pd", "--scenario", str(scen),
                 "--max-chattering", "0", "--out", str(out)]) == 2  # fmt: skip
    assert "--max-chattering must be positive" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["vsc", "pd", "pid"])
@pytest.mark.parametrize("n_scenarios", [1, 2])
def test_the_budget_is_a_number_of_runs_never_exceeded(short, monkeypatch, kind, n_scenarios):
    """Every budget from too small to a few populations: the search plus the
    fragment check makes at most --budget runs, counted at the map."""
    import hvsc.tuning as tuning

    monkeypatch.setattr(tuning, "evaluate",
                        lambda x, sc, k, lim: (float(np.sum(np.asarray(x) ** 2)), {}))  # fmt: skip
    dim = len(KNOBS[kind])
    smallest = n_scenarios * (max(5, dim) + 1)
    for budget in range(1, 6 * smallest):
        calls = []

        def counting_map(f, xs, calls=calls):
            xs = list(xs)
            calls.append(len(xs))
            return [f(x) for x in xs]

        if budget < smallest:
            with pytest.raises(ValueError, match=f"at least {smallest}"):
                tune((short,) * n_scenarios, kind, budget, Limits(), counting_map)
            continue
        r = tune((short,) * n_scenarios, kind, budget, Limits(), counting_map)
        runs = sum(calls) * n_scenarios + n_scenarios  # + the fragment check
        assert r.runs == sum(calls) * n_scenarios and runs <= budget, (budget, runs)
        assert runs > budget - n_scenarios * (5 * dim + 1) * 2  # the budget is used, roughly


def test_the_command_lines_limits_default_to_the_tuners_own():
    """``hvsc tune``'s limit flags have no defaults of their own: without
    them the tuner applies ``Limits()`` (whose cavitation margin is the
    metrics' MIN_PRESSURE_TARGET_PA)."""
    from engine.metrics import MIN_PRESSURE_TARGET_PA
    from hvsc.cli import build_parser

    args = build_parser().parse_args(["tune", "--controller", "vsc"])
    limits = Limits()
    assert (args.max_command_rms, args.max_chattering, args.min_pressure_mpa) == (
        limits.command_rms,
        limits.chattering_index,
        limits.min_pressure_mpa,
    )
    assert limits.min_pressure_mpa * 1e6 == MIN_PRESSURE_TARGET_PA
