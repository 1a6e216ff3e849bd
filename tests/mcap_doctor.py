"""An independent MCAP checker for the tests: ``pymcap-cli doctor`` checks a
file's structure against the MCAP specification (records, CRCs, indexes,
summary offsets, statistics)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

RUN_DOCTOR = "import sys; from pymcap_cli.cli import main; sys.exit(main())"


def doctor_errors(path: str | Path) -> list[str]:
    """The errors and warnings ``pymcap-cli doctor`` finds in the file at
    ``path`` (``code: message`` each); an empty list for a sound file."""
    proc = subprocess.run(
        [sys.executable, "-c", RUN_DOCTOR, "doctor", "--format", "jsonl", str(path)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    lines = [json.loads(s) for s in proc.stdout.splitlines() if s.startswith("{")]
    summary = [x for x in lines if x.get("type") == "summary"]
    assert summary, f"pymcap-cli doctor gave no summary: {proc.stderr[-500:]}"
    bad = [f"{x['code']}: {x['message']}" for x in lines
           if x.get("type") == "finding" and x["severity"] in ("error", "warning")]  # fmt: skip
    assert (proc.returncode == 0) == (summary[0]["errors"] == 0), proc.stderr[-500:]
    return bad
