"""`hvsc indices` end to end: files, columns, values."""

from __future__ import annotations

import csv
import json

import pytest

from hvsc.cli import main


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


def test_indices_bad_config_is_reported(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[geometry]\nr_platfrom_m = 0.3\n")
    assert main(["indices", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "geometry.r_platfrom_m" in err and str(cfg) in err


def test_indices_bad_step(tmp_path):
    with pytest.raises(SystemExit, match="--step"):
        main(["indices", "--step", "-1", "--out", str(tmp_path)])


def test_help_lists_subcommands(capsys):
    assert main(["--help"]) == 0
    assert "indices" in capsys.readouterr().out
