"""Screen VSC gain sets for issue 21's margin question:
``python tools/margin_search.py [--nonlinear] [--n-freq N] JSON ...``.

Each JSON is a table of ``[vsc]`` overrides as a scenario file spells them
(``'{}'``: today's defaults; ``'{"lambda_per_s": [40, 40, 40]}'``;
``'{"force_loop": {"gain_per_kn": 0.012}}'``). For each, on the mismatch
machine (examples/eval_mismatch.toml) and the default one, it linearises the
VSC's closed loop at q = 0 (engine.margins, as ``hvsc linearize`` does) and
prints one line per machine::

    NAME_MACHINE: disk D stable S least_damped F Hz zeta Z

D is the balanced disk margin of the four valve channels (on ``--n-freq``
frequencies; 1500, ``hvsc linearize``'s, by default; 300 screens well within
0.001), ``nan`` if the closed loop is unstable (margins of an unstable loop
are not margins); F and Z the frequency and damping of the closed loop's
least damped oscillatory mode above 1 Hz, from its eigenvalues (z = e^(sT)).

``--nonlinear`` also runs the eight scenarios of the VSC ablation
(bench/controllers.py: default, 2 Hz, mismatch, large step, soft oil, +60 %
payload, 14 MPa supply, supply drop) with the overrides, prints each row as
the ablation does, and a last line ``NAME_worst_axis_ratio: R x`` with the
largest of the eight worst-axis RMS errors over today's defaults' (run in
the same call).

An argument that is not a JSON object of overrides the scenario takes (bad
JSON, ``[]``, an unknown key, a value out of range), or ``--n-freq`` below 2,
is one line on stderr naming the candidate, exit status 2, before anything runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import control
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]
os.environ.setdefault("OMP_NUM_THREADS", "1")

import controllers as ablation  # noqa: E402  (bench/controllers.py)

from engine.batch import headline_error_pct  # noqa: E402
from engine.margins import loop_gain, loop_margins  # noqa: E402
from plant.config import ConfigError, ParameterError  # noqa: E402

MACHINES = ("mismatch", "default")


def least_damped_mode(closed: control.StateSpace, period_s: float) -> tuple[float, float]:
    """(frequency Hz, damping) of the discrete closed loop's least damped
    oscillatory mode above 1 Hz, from its eigenvalues z = e^(sT); (nan, nan)
    if it has none."""
    z = np.linalg.eigvals(closed.A).astype(complex)
    s = np.log(z[z != 0]) / period_s
    freq = np.abs(s.imag) / (2.0 * math.pi)
    osc = freq > 1.0
    if not osc.any():
        return math.nan, math.nan
    zeta = -s.real[osc] / np.abs(s[osc])
    i = int(np.argmin(zeta))
    return float(freq[osc][i]), float(zeta[i])


def screen(over: dict[str, Any], machine: str, n_freq: int = 1500) -> dict[str, float | bool]:
    """Disk margin, stability and least damped mode of the VSC with ``[vsc]``
    overrides ``over`` on ablation scenario ``machine``, linearised at q = 0."""
    sc = ablation.scenario(machine, over or None)
    loop, _ = loop_gain(sc, "vsc", np.zeros(3))
    m = loop_margins(loop, sc.period_s, n_freq)
    f, zeta = least_damped_mode(control.feedback(loop, np.eye(4)), sc.period_s)
    disk = m["disk_margin"] if m["closed_loop_stable"] else math.nan
    return {"disk": disk, "stable": m["closed_loop_stable"], "freq_hz": f, "zeta": zeta}


def nonlinear(over: dict[str, Any], name: str) -> dict[str, float]:
    """Run the ablation's eight scenarios with ``over``, print their rows,
    return each one's worst-axis RMS error (% of amplitude)."""
    worst = {}
    for sc_name in ablation.SCENARIOS:
        status, _, m = ablation.run_metrics(ablation.scenario(sc_name, over or None))
        worst[sc_name] = headline_error_pct(m) if m else math.nan
        print(ablation.line(f"{name}_{sc_name}", status, m), flush=True)
    return worst


def parse_candidates(texts: list[str]) -> list[dict[str, Any]]:
    """The candidates' ``[vsc]`` override tables, each checked against both
    machines' scenarios; ValueError (one line naming the candidate) for text
    that is not a JSON object or a table the scenario refuses."""
    out = []
    for i, text in enumerate(texts):
        try:
            over = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"candidate{i}: not JSON ({exc}): {text!r}") from None
        if not isinstance(over, dict):
            raise ValueError(f"candidate{i}: must be a JSON object of [vsc] overrides: {text!r}")
        for machine in MACHINES:
            try:
                ablation.scenario(machine, over or None)
            except (ConfigError, ParameterError) as exc:
                raise ValueError(f"candidate{i}: {exc.field}: {exc.message}") from None
        out.append(over)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="+", help="a JSON table of [vsc] overrides per candidate")
    ap.add_argument("--nonlinear", action="store_true", help="also run the eight scenarios")
    ap.add_argument("--n-freq", type=int, default=1500, help="frequencies of the disk margin")
    args = ap.parse_args(argv)
    try:
        if args.n_freq < 2:
            raise ValueError(f"--n-freq must be at least 2, got {args.n_freq}")
        candidates = parse_candidates(args.overrides)
    except ValueError as exc:
        print(f"margin_search: error: {exc}".replace("\n", "\\n"), file=sys.stderr)
        sys.exit(2)
    for i, over in enumerate(candidates):
        name = f"candidate{i}"
        print(f"{name}: {json.dumps(over)}")
        for machine in MACHINES:
            r = screen(over, machine, args.n_freq)
            print(f"{name}_{machine}: disk {r['disk']:.3f} stable {r['stable']} "
                  f"least_damped {r['freq_hz']:.1f} Hz zeta {r['zeta']:.4f}")  # fmt: skip
    if args.nonlinear:
        base = nonlinear({}, "today")
        for i, over in enumerate(candidates):
            worst = nonlinear(over, f"candidate{i}")
            ratio = max(worst[n] / base[n] for n in base)
            print(f"candidate{i}_worst_axis_ratio: {ratio:.3f} x")


if __name__ == "__main__":
    main()
