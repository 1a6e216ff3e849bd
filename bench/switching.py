"""Benchmark: what the switching term of the VSC buys (a study over Phi and K).

The default scenario with the boundary-layer width Phi and the switching
gain K varied (all axes alike, K in proportion to the default's axis
ratios), everything else at the defaults. Prints, per pair, the worst-axis
RMS tracking error (% of amplitude) and the chattering index, marks the
Pareto front (no other pair has both less error and less chattering) and
where the default (Phi 0.2 rad/s, K 2400/2400/2000 N m) lies; the last line
says whether the default is on the front. K scale 0 is the linear law at
K_d alone (not the same small-signal gain: bench/controllers.py's
ablation has that comparison).
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses  # noqa: E402

from engine.batch import headline_error_pct, run_metrics  # noqa: E402
from engine.scenario import load_scenario  # noqa: E402

PHI = (0.005, 0.02, 0.05, 0.1, 0.2, 0.4)
K_SCALE = (0.0, 0.5, 1.0, 2.0, 4.0)


def main() -> None:
    sc, _ = load_scenario(None)
    k0 = sc.vsc.switching_nm
    phi0 = sc.vsc.boundary_layer_rad_s[0]
    points = []
    for phi in PHI:
        for ks in K_SCALE:
            gains = dataclasses.replace(
                sc.vsc, boundary_layer_rad_s=(phi,) * 3, switching_nm=tuple(ks * k for k in k0)
            )
            status, _, m = run_metrics(dataclasses.replace(sc, vsc=gains))
            points.append((phi, ks, headline_error_pct(m), m["effort"]["chattering_index_mean"],
                           status))  # fmt: skip
    front = {
        (p[0], p[1]) for p in points
        if not any(q[2] <= p[2] and q[3] <= p[3] and (q[2], q[3]) != (p[2], p[3]) for q in points)
    }  # fmt: skip
    for phi, ks, err, chat, status in points:
        mark = " pareto" if (phi, ks) in front else ""
        default = " default" if (phi, ks) == (phi0, 1.0) else ""
        print(f"phi_{phi:g}_k_x{ks:g}: error {err:.3f} % chattering {chat:.3g} {status}"
              f"{mark}{default}")  # fmt: skip
    print(f"default_on_pareto_front: {int((phi0, 1.0) in front)} (1 yes, 0 no)")


if __name__ == "__main__":
    main()
