"""`hvsc indices` end to end: files, columns, values."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from hvsc.cli import main

PAPER_CSV = Path(__file__).resolve().parents[2] / "hvsc" / "data" / "paper_tables.csv"


def test_indices_writes_tables_maps_and_json(tmp_path, capsys):
    out = tmp_path / "ind"
    assert main(["indices", "--step", "1", "--out", str(out)]) == 0
    with (out / "tables.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["fixed_axis", "fixed_deg", "load_min", "load_max", "drive_min",
                       "drive_max", "cond_max"]  # fmt: skip
    assert [(r[0], float(r[1])) for r in rows[1:]] == [
        ("theta", -3), ("theta", 0), ("theta", 3), ("psi", -3), ("psi", 0), ("psi", 3),
        ("phi", -5), ("phi", 0), ("phi", 5),
    ]  # fmt: skip
    for r in rows[1:]:
        lmin, lmax, dmin, dmax, cmax = map(float, r[2:])
        assert 0 < lmin <= lmax and 0 < dmin <= dmax and cmax >= 1
    for theta in (-3, 0, 3):
        png = out / f"indices_theta_{theta}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stats = json.loads((out / "indices.json").read_text())
    assert stats["home"]["drive"] == pytest.approx(0.020615, abs=5e-7)
    assert stats["grid"]["poses"] == 7 * 7 * 11
    printed = capsys.readouterr().out
    assert "| fixed_axis |" in printed and str(out) in printed
    assert "The paper's Tables 1-3 beside ours:" in printed


def test_indices_puts_the_papers_tables_beside_ours_within_half_a_percent(tmp_path):
    """tables_vs_paper.csv: the printed values as the data file holds them,
    ours from tables.csv scaled as the paper prints them (J x 20: load x 20,
    drive x 20^3), and the difference; the model reproduces the paper's
    Tables 1-3 to within 0.5 % (0.34 % at worst at the 0.25 deg step)."""
    out = tmp_path / "ind"
    assert main(["indices", "--out", str(out)]) == 0  # the default step, as the README quotes
    with (out / "tables.csv").open() as fh:
        ours = {(r["fixed_axis"], float(r["fixed_deg"])): r for r in csv.DictReader(fh)}
    printed = [line.split(",") for line in PAPER_CSV.read_text().splitlines()
               if line and not line.startswith("#")]  # fmt: skip
    with (out / "tables_vs_paper.csv").open() as fh:
        got = list(csv.DictReader(fh))
    assert len(got) == len(printed) == 9
    for row, (table, axis, deg, *paper) in zip(got, printed, strict=True):
        assert (row["table"], row["fixed_axis"], float(row["fixed_deg"])) == (
            table,
            axis,
            float(deg),
        )
        mine = ours[(axis, float(deg))]
        for name, value in zip(
            ("load_min", "load_max", "drive_min", "drive_max"), paper, strict=True
        ):
            scale = 20.0 if name.startswith("load") else 8000.0
            assert float(row[f"{name}_paper"]) == float(value)
            assert float(row[f"{name}_ours"]) == pytest.approx(scale * float(mine[name]), abs=1e-4)
            diff = 100 * (float(row[f"{name}_ours"]) - float(value)) / float(value)
            assert float(row[f"{name}_diff_pct"]) == pytest.approx(diff, abs=0.006)
            assert abs(diff) < 0.5, (axis, deg, name)
    worst = max(abs(float(r[f"{n}_diff_pct"])) for r in got for n in
                ("load_min", "load_max", "drive_min", "drive_max"))  # fmt: skip
    readme = (PAPER_CSV.parents[2] / "README.md").read_text()
    assert f"every one of the 36 figures is within {worst:.2f} %" in readme
    md = (out / "tables_vs_paper.md").read_text()
    assert md.count("\n| ") == 9 and "8000 sqrt(det J^T J)" in md


def test_indices_bad_config_is_reported(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[geometry]\nr_platfrom_m = 0.3\n")
    assert main(["indices", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "geometry.r_platfrom_m" in err and str(cfg) in err


def test_indices_bad_step(tmp_path, capsys):
    # Bad input: exit 2 in the command's one form (it was SystemExit, exit 1).
    assert main(["indices", "--step", "-1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["hvsc indices: error: --step must be a positive number of degrees, got -1.0"]
    assert not (tmp_path / "o").exists()


def test_help_lists_subcommands(capsys):
    assert main(["--help"]) == 0
    assert "indices" in capsys.readouterr().out
