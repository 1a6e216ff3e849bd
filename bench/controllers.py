"""Benchmark: the controllers compared at equal effort on the evaluation scenarios.

Every controller's gains were tuned by ``hvsc tune`` with the same procedure,
objective, limits and budget (600 runs) on the tuning scenario
(engine/data/tuning.toml), which is none of the evaluation scenarios; the
tuned gains are examples/tuned/*.toml. Evaluation: the default scenario,
its sines at 2 Hz (examples/eval_2hz.toml) and a hydraulic mismatch
(examples/eval_mismatch.toml). Prints per scenario and controller the RMS
tracking error per axis (% of amplitude), the chattering index, the
valve-command RMS and the status; then the tuned VSC's advantage over the
tuned PD per scenario (ratio of the worst-axis errors), the last line the
default scenario's.
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
_REPO = os.path.dirname(_HERE)
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")

from pathlib import Path  # noqa: E402

from engine.batch import headline_error_pct, run_metrics  # noqa: E402
from engine.scenario import (  # noqa: E402
    Scenario,
    default_scenario_path,
    merge_data,
    read_scenario_data,  # noqa: E402
)
from plant.config import build  # noqa: E402

EXAMPLES = Path(_REPO) / "examples"
SCENARIOS = {
    "default": default_scenario_path(),
    "2hz": EXAMPLES / "eval_2hz.toml",
    "mismatch": EXAMPLES / "eval_mismatch.toml",
}
RUNS = (("vsc_default", "vsc", None), ("vsc_tuned", "vsc", "vsc"), ("pd_tuned", "pd", "pd"),
        ("pid_tuned", "pid", "pid"))  # fmt: skip


def scenario(path: Path, tuned: str | None) -> Scenario:
    data = read_scenario_data(path)
    if tuned:
        data = merge_data(data, read_scenario_data(EXAMPLES / "tuned" / f"{tuned}.toml"))
    return build(Scenario, data, str(path))


def main() -> None:
    advantage = {}
    for name, path in SCENARIOS.items():
        worst = {}
        for label, kind, tuned in RUNS:
            status, _, m = run_metrics(scenario(path, tuned), kind)
            rms = "/".join(f"{m[a]['rms_error_pct_of_amplitude']:.3f}" for a in
                           ("psi", "theta", "phi"))  # fmt: skip
            worst[label] = headline_error_pct(m)
            print(f"{name}_{label}_rms_pct: {rms} % chattering "
                  f"{m['effort']['chattering_index_mean']:.2e} command_rms "
                  f"{m['effort']['command_rms_mean']:.3f} {status}")  # fmt: skip
        advantage[name] = worst["pd_tuned"] / worst["vsc_tuned"]
    for name in ("2hz", "mismatch", "default"):
        print(f"tuned_vsc_advantage_over_tuned_pd_{name}: {advantage[name]:.1f} x")


if __name__ == "__main__":
    main()
