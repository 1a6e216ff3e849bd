"""`hvsc run` and `hvsc report` end to end."""

from __future__ import annotations

import json

from hvsc.cli import main


def test_run_writes_log_metrics_report_and_plots(tmp_path, capsys):
    scen = tmp_path / "short.toml"
    scen.write_text("duration_s = 1.5\n[disturbance]\ntorque_step_time_s = 1.0\n"
                    "torque_step_nm = [500, 0, 0]\n")  # fmt: skip
    out = tmp_path / "out"
    assert main(["run", str(scen), "--out", str(out), "--no-progress"]) == 0
    for name in ("run.mcap", "metrics.json", "report.md", "report.html", "tracking.png",
                 "error.png", "forces.png", "pressures.png", "sliding_surface.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    for axis in ("psi", "theta", "phi"):
        assert {"rms_error_deg", "max_error_deg"} <= set(m[axis])
    assert m["controller"] == "vsc" and "disturbance" in m
    assert "<table>" in (out / "report.html").read_text()
    assert "RMS error" in capsys.readouterr().out


def test_report_compares_several_logs(tmp_path):
    scen = tmp_path / "short.toml"
    scen.write_text("duration_s = 1.0\n")
    for kind in ("vsc", "pid"):
        assert main(["run", str(scen), "--controller", kind, "--out", str(tmp_path / kind),
                     "--no-progress"]) == 0  # fmt: skip
    out = tmp_path / "cmp"
    logs = [str(tmp_path / k / "run.mcap") for k in ("vsc", "pid")]
    assert main(["report", *logs, "--out", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert "## Comparison" in md and "vsc / " in md and "pid / " in md
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["runs"]) == 2


def test_bad_scenario_is_reported_without_traceback(tmp_path, capsys):
    scen = tmp_path / "bad.toml"
    scen.write_text("controller = 'lqr'\n")
    assert main(["run", str(scen), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "controller" in err and str(scen) in err


def test_report_on_a_non_log(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"nope")
    assert main(["report", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "not an MCAP run log" in capsys.readouterr().err


def test_a_run_its_own_metrics_call_unsafe_exits_1_with_the_reason(tmp_path, capsys):
    """A torque step far beyond what the legs hold drives the platform onto its
    end stops: the report is written, and the exit status says the run failed."""
    scen = tmp_path / "unsafe.toml"
    scen.write_text('duration_s = 0.6\ncontroller = "pd"\n[disturbance]\ntorque_step_time_s = '
                    "0.1\ntorque_step_nm = [200000.0, 0.0, 0.0]\n")  # fmt: skip
    out = tmp_path / "out"
    assert main(["run", str(scen), "--out", str(out), "--no-progress"]) == 1
    m = json.loads((out / "metrics.json").read_text())
    assert m["safety"]["safe"] is False
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unsafe" in err[0] and "beyond the workspace" in err[0]
