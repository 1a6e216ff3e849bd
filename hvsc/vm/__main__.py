"""``python -m hvsc.vm socketcan-tests [PYTEST ARGS]``: the Makefile's VM phase."""

from __future__ import annotations

import sys

from hvsc.vm.image import VmError
from hvsc.vm.run import socketcan_tests

if sys.argv[1:2] != ["socketcan-tests"]:
    raise SystemExit("usage: python -m hvsc.vm socketcan-tests [PYTEST ARGS]")
try:
    sys.exit(socketcan_tests(sys.argv[2:]))
except VmError as exc:
    raise SystemExit(f"hvsc vcan: {exc}") from None
