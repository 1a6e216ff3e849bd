"""The source paper's Tables 1-3 beside this simulator's values.

The paper prints, for each fixed angle, the range of the load-carrying index
and of the driving index over the other two angles, for a Jacobian scaled by
20 (``hvsc/data/paper_tables.csv`` holds the printed values and their
source). Ours are in SI (J in metres); :data:`PAPER_SCALE` converts them:
load = 20 sigma_max(G), drive = 20^3 Q = 8000 sqrt(det J^T J).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from importlib import resources

from hvsc.tables import markdown
from plant.workspace import TableRow

PAPER_SCALE = {"load": 20.0, "drive": 20.0**3}
"""The paper's Jacobian is ours times 20: sigma_max scales by 20, the product
of the three singular values by 20^3."""

INDICES = ("load_min", "load_max", "drive_min", "drive_max")
COLUMNS = (
    "table", "fixed_axis", "fixed_deg",
    *(f"{name}_{what}" for name in INDICES for what in ("paper", "ours", "diff_pct")),
)  # fmt: skip


@dataclass(frozen=True)
class PaperRow:
    """One printed row: the table number, the fixed angle (deg) and the
    index ranges as printed (scaled as the paper scales them)."""

    table: int
    fixed_axis: str
    fixed_deg: float
    values: dict[str, float]


def paper_rows() -> list[PaperRow]:
    """The rows of the paper's Tables 1-3 (``hvsc/data/paper_tables.csv``)."""
    text = resources.files("hvsc").joinpath("data/paper_tables.csv").read_text("utf-8")
    rows = []
    for r in csv.reader(line for line in io.StringIO(text) if not line.startswith("#")):
        table, axis, deg, *values = r
        rows.append(PaperRow(int(table), axis, float(deg),
                             dict(zip(INDICES, map(float, values), strict=True))))  # fmt: skip
    return rows


def scaled(row: TableRow, name: str) -> float:
    """Our SI value of index ``name`` (``load_min`` ...) as the paper prints it."""
    return getattr(row, name) * PAPER_SCALE[name.split("_")[0]]


def comparison(ours: list[TableRow]) -> list[list[str]]:
    """Header and one row per printed row: paper, ours (scaled), and ours
    minus paper in % of the paper's value, for each index."""
    by_pose = {(r.fixed_axis, float(r.fixed_deg)): r for r in ours}
    table = [list(COLUMNS)]
    for p in paper_rows():
        mine = by_pose[(p.fixed_axis, p.fixed_deg)]
        cells = [str(p.table), p.fixed_axis, f"{p.fixed_deg:g}"]
        for name in INDICES:
            value = scaled(mine, name)
            diff = 100.0 * (value - p.values[name]) / p.values[name]
            cells += [f"{p.values[name]:g}", f"{value:.4f}", f"{diff:+.2f}"]
        table.append(cells)
    return table


def comparison_csv(table: list[list[str]]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(table)
    return buf.getvalue()


def comparison_markdown(table: list[list[str]]) -> str:
    """The comparison as Markdown, one column per index (paper / ours / %)."""
    head = ["table", "fixed", *(f"{n} paper / ours / diff %" for n in INDICES)]
    body = [[r[0], f"{r[1]} = {r[2]} deg",
             *(f"{r[3 + 3 * k]} / {r[4 + 3 * k]} / {r[5 + 3 * k]}" for k in range(len(INDICES)))]
            for r in table[1:]]  # fmt: skip
    note = ("Ours scaled as the paper prints them: load = 20 sigma_max(G) [m], "
            "drive = 8000 sqrt(det J^T J) [m^3]; diff = (ours - paper) / paper.")  # fmt: skip
    return markdown([head, *body]) + "\n\n" + note + "\n"
