"""Run the phases of `make test` in order and print the time each took:
``python tools/phases.py NAME=COMMAND ...`` (each COMMAND runs in the shell).

Stops at the first phase that fails and exits with its status; the times
of the phases run so far are printed either way, one ``phase NAME: T s``
line each, then the total.
"""

from __future__ import annotations

import subprocess
import sys
import time


def main(specs: list[str]) -> int:
    phases = [s.partition("=") for s in specs]
    if not phases or any(not sep or not name or not cmd for name, sep, cmd in phases):
        print("usage: python tools/phases.py NAME=COMMAND ...", file=sys.stderr)
        return 2
    times: list[tuple[str, float]] = []
    rc = 0
    for name, _, cmd in phases:
        print(f"== phase {name}: {cmd}", flush=True)
        t0 = time.monotonic()
        rc = subprocess.call(cmd, shell=True)
        times.append((name, time.monotonic() - t0))
        print(f"phase {name}: {times[-1][1]:.0f} s" + ("" if rc == 0 else f" (exit {rc})"),
              flush=True)  # fmt: skip
        if rc != 0:
            break
    print("time per phase: " + ", ".join(f"{n} {t:.0f} s" for n, t in times)
          + f"; total {sum(t for _, t in times):.0f} s", flush=True)  # fmt: skip
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
