"""The developer tools under tools/: the mutant list stays in step with the
sources, mutants run in a copy, and `make test`'s phase timer stops at the
first failing phase."""

from __future__ import annotations

import functools
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]


def tool(name: str):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", ROOT / "tools" / f"{name}.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_every_mutant_names_text_that_is_once_in_its_file_and_existing_tests():
    mutants = tool("mutants")
    for m in mutants.MUTANTS:
        assert (ROOT / m.path).read_text().count(m.original) == 1, m.name
        assert m.mutated != m.original, m.name
        assert all((ROOT / t).exists() for t in m.tests), m.name


def test_the_throwaway_copy_holds_the_checkouts_files(tmp_path):
    mutants = tool("mutants")
    root = mutants.throwaway_copy(tmp_path)
    git = ["git", "ls-files", "--cached", "--others", "--exclude-standard"]
    listed = subprocess.run(
        git, cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    present = [f for f in listed if (ROOT / f).is_file()]
    assert present and all((root / f).read_bytes() == (ROOT / f).read_bytes() for f in present)
    assert not (root / ".git").exists()


def test_phases_stop_at_the_first_failure_and_print_each_time():
    r = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "phases.py"), "a=true", "b=exit 3", "c=echo never"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 3
    lines = r.stdout.splitlines()
    assert "phase a: 0 s" in lines and "phase b: 0 s (exit 3)" in lines
    assert "never" not in r.stdout
    assert lines[-1].startswith("time per phase: a 0 s, b 0 s; total")


def test_margin_search_finds_the_least_damped_pair_of_a_known_loop():
    # A discrete loop built from its continuous poles (z = e^(sT)): a 21.7 Hz
    # pair at damping 0.01, a 6 Hz pair at 0.5, a 0.5 Hz pair at 0.001 (below
    # the 1 Hz floor: a slow mode, not an oscillation the search looks at) and
    # a real pole; the least damped oscillation is the 21.7 Hz pair.
    import control
    import numpy as np

    ms = tool("margin_search")
    period = 2e-3
    blocks = []
    for f_hz, zeta in ((21.7, 0.01), (6.0, 0.5), (0.5, 0.001)):
        wn = 2 * np.pi * f_hz / np.sqrt(1 - zeta**2)
        s = complex(-zeta * wn, 2 * np.pi * f_hz)
        z = np.exp(s * period)
        blocks.append(np.array([[z.real, -z.imag], [z.imag, z.real]]))
    a = np.zeros((7, 7))
    for i, b in enumerate(blocks):
        a[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = b
    a[6, 6] = 0.9
    sys_ = control.ss(a, np.ones((7, 1)), np.ones((1, 7)), 0.0, period)
    f, zeta = ms.least_damped_mode(sys_, period)
    assert f == pytest.approx(21.7, rel=1e-9)
    assert zeta == pytest.approx(0.01, rel=1e-9)


def test_margin_search_sees_the_mismatch_pair_the_simulation_shows():
    # README: on the mismatch machine the default VSC's linearised loop has a
    # pair at 21.7 Hz with damping 0.0002 (disk margin 0.003), and the valve
    # activity of the nonlinear run peaks at 21.5 Hz all run long. The
    # screen's least damped mode must be that pair, and the simulation's
    # valve spectrum must peak within a Hz of it; a Lambda of 80 (not 60)
    # takes the pair's damping below zero and the screen reports no margin.
    import math

    import numpy as np
    from scipy.signal import welch

    from engine.closed_loop import make_controller, run_closed_loop

    ms = tool("margin_search")
    today = ms.screen({}, "mismatch", n_freq=300)
    assert today["stable"] and 0.0 < today["disk"] < 0.01
    assert 0.0 < today["zeta"] < 1e-3
    sc = ms.ablation.scenario("mismatch")
    res = run_closed_loop(sc, make_controller(sc, None), show_progress=False)
    u = np.asarray(res.rows.u)
    f, p = welch(u - u.mean(axis=0), fs=1.0 / sc.period_s, nperseg=2048, axis=0)
    band = (f > 10.0) & (f < 100.0)
    peaks_hz = f[band][np.argmax(p[band], axis=0)]  # per leg, 0.24 Hz bins
    # the run moves through poses around the one linearised (q = 0, at rest):
    # its legs peak at 20.5-21.5 Hz (the loop's two pairs: 21.0 and 21.7 Hz)
    assert np.all(np.abs(peaks_hz - today["freq_hz"]) < 1.5), peaks_hz
    worse = ms.screen({"lambda_per_s": [80.0, 80.0, 80.0]}, "mismatch", n_freq=300)
    assert not worse["stable"] and math.isnan(worse["disk"]) and worse["zeta"] < 0.0


@functools.cache
def margin_search():  # type: ignore[no-untyped-def]
    return tool("margin_search")


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10, 10) | st.floats(allow_nan=False)
    | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3)
    | st.dictionaries(st.sampled_from(["lambda_per_s", "force_loop", "gain_per_kn", "nope"]), inner,
                      max_size=2),
    max_leaves=6,
)  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(text=st.text(max_size=30) | json_values.map(json.dumps))
def test_margin_search_refuses_what_is_not_a_vsc_table_in_one_line(text):
    # Any argument: a list of override tables each scenario takes, or a
    # ValueError of one line naming the candidate (JSON that is not an object,
    # '[]' or 'null' among them, ran as today's defaults before; bad JSON, an
    # unknown key or a value out of range was a traceback).
    try:
        (over,) = margin_search().parse_candidates([text])
    except ValueError as exc:
        msg = str(exc)
        assert msg.startswith("candidate0: ") and "\n" not in msg
    else:
        assert isinstance(over, dict)
        for machine in margin_search().MACHINES:
            margin_search().ablation.scenario(machine, over or None)


@pytest.mark.parametrize(
    ("argv", "says"),
    [(["{bad"], "candidate0: not JSON"), (["{}", "[1, 2]"], "candidate1: must be a JSON object"),
     (['{"nope": 1}'], "candidate0: vsc.nope: unknown key"),
     (['{"lambda_per_s": [-40, 40, 40]}'], "candidate0: vsc.lambda_per_s[0]: -40 1/s is outside"),
     (["--n-freq", "0", "{}"], "--n-freq must be at least 2")],
)  # fmt: skip
def test_margin_search_bad_input_is_one_line_and_exit_2(argv, says, capsys):
    with pytest.raises(SystemExit) as stop:
        margin_search().main(argv)
    out = capsys.readouterr()
    assert stop.value.code == 2 and out.out == ""
    assert out.err.startswith(f"margin_search: error: {says}") and out.err.count("\n") == 1
