"""Every example in examples/ runs and does what its comment says."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hvsc.cli import main

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_every_example_is_listed_in_the_examples_readme():
    """By name, or by a pattern of a family (`hil_attack_*.toml`)."""
    import fnmatch
    import re

    listed = re.findall(r"`([^`\s]+\.toml)`", (EXAMPLES / "README.md").read_text())
    unlisted = [p.name for p in EXAMPLES.glob("*.toml")
                if not any(fnmatch.fnmatchcase(p.name, pat) for pat in listed)]  # fmt: skip
    assert not unlisted


@pytest.mark.parametrize(
    "name", ["steps", "multisine", "csv_trajectory", "fault_float", "fault_block"]
)
def test_run_examples(tmp_path, name):
    assert (
        main(["run", str(EXAMPLES / f"{name}.toml"), "--out", str(tmp_path), "--no-progress"]) == 0
    )
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["log"]["cycles"] > 1000
    if name == "steps":
        assert [st["time_s"] for st in m["steps"]] == [0.5, 2.0, 3.5]
    if name.startswith("fault"):
        assert m["allocation"]["mode_changes"]  # the structure switched at the fault


@pytest.mark.parametrize("name", ["eval_2hz", "eval_mismatch"])
def test_evaluation_examples_load_and_run_shortened(tmp_path, name):
    """The evaluation scenarios run in full in bench/controllers.py; here
    their first 0.5 s, through the file's own include and tables."""
    import hvsc

    r = hvsc.run(EXAMPLES / f"{name}.toml", out=tmp_path, duration_s=0.5)
    assert r.status == 0 and r.metrics["log"]["cycles"] == 500
    scenario = json.loads(r.log.metadata["scenario"]["json"])
    if name == "eval_2hz":
        assert scenario["reference"]["frequency_hz"] == [2.0, 2.0, 2.0]


def test_hil_bus_faults_example_reallocates_and_recovers(tmp_path):
    assert main(["hil", str(EXAMPLES / "hil_bus_faults.toml"), "--out", str(tmp_path),
                 "--no-progress"]) == 0  # fmt: skip
    s = json.loads((tmp_path / "hil.json").read_text())
    assert set(s["lost_at_s"]) == {"2"} and "2" in s["recovered_at_s"]
    assert s["fault_counts"]["dropped"] > 50


def test_hil_hostile_bus_example_counts_undoes_and_rejects(tmp_path):
    assert main(["hil", str(EXAMPLES / "hil_hostile_bus.toml"), "--out", str(tmp_path),
                 "--no-progress"]) == 0  # fmt: skip
    s = json.loads((tmp_path / "hil.json").read_text())
    assert s["frames_by_class"]["unknown"] == 1000  # 0x123 every 2 ms for 2 s
    assert s["master_counters"]["foreign_nmt"] == 1 and s["recovered_at_s"]["2"] > 0.5
    assert s["master_counters"]["config_tampered"] >= 1
    assert s["master_counters"]["position_step"] == 2


@pytest.mark.slow
def test_the_sweep_example_runs_on_a_local_cluster(tmp_path):
    import pyarrow.parquet as pq

    args = ["sweep", str(EXAMPLES / "sweep_payload.toml"), "--samples", "4", "--workers", "2",
            "--out", str(tmp_path), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    table = pq.read_table(tmp_path / "runs.parquet")
    assert table["sample_id"].to_pylist() == [0, 1, 2, 3]
    assert set(table["status"].to_pylist()) <= {"ok", "unsafe"}
    assert len(list((tmp_path / "worst").glob("sample-*/report.html"))) == 3
