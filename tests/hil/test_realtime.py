"""Real-time mode on the virtual bus (threads); figures are reported, not asserted."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.hil_params import HilParams
from engine.mcap_log import RunLogWriter, read_run
from hil.realtime import run_realtime


@pytest.mark.slow
def test_realtime_threads_run_and_report_timing(hil_scenario, tmp_path):
    sc = dataclasses.replace(hil_scenario, duration_s=1.0)
    with RunLogWriter(tmp_path / "rt.mcap") as log:
        r = run_realtime(sc, HilParams(), "virtual:rt", log=log)
    s = r.summary()
    assert s["cycles"] == 500
    for key in ("jitter_median_us", "jitter_p99_us", "jitter_max_us", "sync_to_tpdo_median_us",
                "overruns"):  # fmt: skip
        assert np.isfinite(s[key])
    assert 0 < s["sync_to_tpdo_median_us"] < 2000  # TPDOs came back within the cycle
    # The wall-clock schedule was kept on average (stalls of the machine aside).
    assert np.median(np.diff(r.t_sync)) == pytest.approx(sc.period_s, rel=0.05)
    log = read_run(tmp_path / "rt.mcap")
    assert len(log.field("/platform/state", "t")) == 500
    assert np.all(np.isfinite(log.field("/platform/state", "q")))
