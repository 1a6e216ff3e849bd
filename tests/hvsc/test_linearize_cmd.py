"""`hvsc linearize` end to end."""

from __future__ import annotations

import json

import numpy as np

from hvsc.cli import main


def test_linearize_writes_modes_and_bode(tmp_path, capsys):
    out = tmp_path / "lin"
    assert main(["linearize", "--out", str(out)]) == 0
    data = json.loads((out / "linearization.json").read_text())
    assert len(data["modes_hz"]) == len(data["damping"]) > 3
    # The spool modes: 120 Hz, damping 0.7 (documented defaults (docs/model.md)), four of them.
    spool = [
        (f, z) for f, z in zip(data["modes_hz"], data["damping"], strict=True) if abs(f - 120) < 1
    ]
    assert len(spool) == 4 and all(abs(z - 0.7) < 1e-3 for _, z in spool)
    np.testing.assert_allclose(
        data["platform_modes_hz"], data["closed_form"]["platform_frequency_hz"], rtol=0.05
    )
    assert len(data["closed_form"]["leg_frequency_hz"]) == 4
    for axis in ("psi", "theta", "phi"):
        assert (out / f"bode_{axis}.png").read_bytes()[:4] == b"\x89PNG"
    assert "platform modes" in capsys.readouterr().out
