"""Physical ranges of parameters.

Every parameter dataclass declares ``RANGES``: for each numeric field the
interval a real machine of any size this simulator is meant for can have,
with its unit and why the bounds are where they are. ``check_ranges``
(called first in each ``__post_init__``) rejects a value outside it with a
ParameterError naming field, value and range; the strict loader adds the
file and table. The ranges are generous on purpose (platforms from a
desktop rig to a flight simulator) and only keep out what no machine has
or what the numerics cannot run. docs/parameters.md lists them all
(generated: ``python -m hvsc.parameter_docs``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Range:
    lo: float
    hi: float
    unit: str
    why: str


def check_ranges(obj: Any) -> None:
    """Raise ParameterError for the first field of ``obj`` outside its Range."""
    from plant.config import ParameterError

    for name, r in getattr(type(obj), "RANGES", {}).items():
        value = getattr(obj, name)
        if value is None:
            continue
        items = value if isinstance(value, tuple) else (value,)
        for i, x in enumerate(items):
            if isinstance(x, bool) or not isinstance(x, int | float):
                continue
            if not (math.isfinite(x) and r.lo <= x <= r.hi):
                field = f"{name}[{i}]" if isinstance(value, tuple) else name
                unit = f" {r.unit}" if r.unit else ""
                raise ParameterError(
                    field, f"{x:g}{unit} is outside [{r.lo:g}, {r.hi:g}]{unit} ({r.why})"
                )


def range_table(classes: list[type]) -> str:
    """A Markdown table of every declared range."""
    lines = ["| parameter | min | max | unit | why |", "|---|---|---|---|---|"]
    for cls in classes:
        for name, r in getattr(cls, "RANGES", {}).items():
            lines.append(f"| `{cls.__name__}.{name}` | {r.lo:g} | {r.hi:g} | {r.unit} | {r.why} |")
    return "\n".join(lines) + "\n"
