"""`hvsc indices`: evaluate the performance indices over the task workspace."""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from engine.progress import progress
from hvsc.outputs import (
    out_folder,
    prepare_out,
    print_error,
    save_png,
    write_atomic,
    write_text_atomic,
)
from hvsc.paper_tables import comparison, comparison_csv, comparison_markdown
from hvsc.tables import markdown
from plant.indices import performance_indices
from plant.kinematics import jacobian
from plant.params import PlantConfig, load_plant_config
from plant.workspace import (
    AXES,
    PAPER_TABLE_ROWS,
    TableRow,
    evaluate_grid,
    evaluate_slice,
    table_row,
)

CSV_COLUMNS = (
    "fixed_axis", "fixed_deg", "load_min", "load_max", "drive_min", "drive_max", "cond_max",
)  # fmt: skip
MAP_THETAS_DEG = (-3.0, 0.0, 3.0)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "indices",
        help="load-capacity and driving-performance indices over the workspace",
        description="Evaluate sigma_max/sigma_min(G), Q = sqrt(det J^T J) and the condition "
        "number over the paper's task workspace; write tables (CSV, Markdown), maps (PNG) "
        "and grid statistics (JSON).",
    )
    p.add_argument("--config", type=Path, help="plant configuration TOML (default: embedded)")
    p.add_argument("--step", type=float, default=0.25, help="grid step in degrees (default 0.25)")
    p.add_argument("--out", type=out_folder, default=Path("out/indices"), help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not (np.isfinite(args.step) and args.step > 0):
        print_error(args.prog, f"--step must be a positive number of degrees, got {args.step}")
        return 2
    cfg = load_plant_config(args.config)
    out: Path = args.out
    out = prepare_out(out)
    t0 = time.perf_counter()
    stages = ["table rows", "grid statistics", *[f"map theta={t:g}" for t in MAP_THETAS_DEG]]
    rows: list[TableRow] = []
    stats: dict[str, object] = {}
    slices = []
    for stage in progress(stages, desc="indices"):
        if stage == "table rows":
            rows = [
                table_row(evaluate_slice(cfg.geometry, cfg.workspace, a, v, args.step))
                for a, v in PAPER_TABLE_ROWS
            ]
        elif stage == "grid statistics":
            stats = grid_statistics(cfg, args.step)
        else:
            theta = float(stage.split("=")[1])
            slices.append(evaluate_slice(cfg.geometry, cfg.workspace, "theta", theta, args.step))
    # the numbers first: on a full disk they are what must survive, the maps after
    write_atomic(out / "tables.csv", lambda tmp: write_csv(rows, tmp))
    md = markdown_table(rows)
    write_text_atomic(out / "tables.md", md)
    write_text_atomic(out / "indices.json", json.dumps(stats, indent=2) + "\n")
    vs_paper = comparison(rows)
    write_text_atomic(out / "tables_vs_paper.csv", comparison_csv(vs_paper))
    vs_md = comparison_markdown(vs_paper)
    write_text_atomic(out / "tables_vs_paper.md", vs_md)
    maps = write_maps(slices, out)
    print(text_table(rows))
    print()
    print(md)
    print("The paper's Tables 1-3 beside ours:")
    print(vs_md)
    elapsed = time.perf_counter() - t0
    print(f"wrote {out / 'tables.csv'}, {out / 'tables.md'}, {out / 'tables_vs_paper.csv'}, "
          f"{out / 'tables_vs_paper.md'}, {out / 'indices.json'}")  # fmt: skip
    for m in maps:
        print(f"wrote {m}")
    print(f"done in {elapsed:.2f} s; outputs in {out}/")
    return 0


def write_csv(rows: list[TableRow], path: Path) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            values = [repr(getattr(r, c)) for c in CSV_COLUMNS[2:]]
            w.writerow([r.fixed_axis, f"{r.fixed_deg:g}", *values])


def _fmt_rows(rows: list[TableRow]) -> list[list[str]]:
    return [
        [r.fixed_axis, f"{r.fixed_deg:g}", f"{r.load_min:.5f}", f"{r.load_max:.5f}",
         f"{r.drive_min:.6f}", f"{r.drive_max:.6f}", f"{r.cond_max:.4f}"]
        for r in rows
    ]  # fmt: skip


def text_table(rows: list[TableRow]) -> str:
    body = _fmt_rows(rows)
    widths = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(CSV_COLUMNS)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(CSV_COLUMNS, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in body]
    return "\n".join(lines)


def markdown_table(rows: list[TableRow]) -> str:
    return markdown([list(CSV_COLUMNS), *_fmt_rows(rows)]) + "\n"


def grid_statistics(cfg: PlantConfig, step_deg: float) -> dict[str, object]:
    q, idx = evaluate_grid(cfg.geometry, cfg.workspace, step_deg)
    home = performance_indices(cfg.geometry, np.zeros(3))
    sv_home = np.linalg.svd(jacobian(cfg.geometry, np.zeros(3)), compute_uv=False)
    stats: dict[str, object] = {
        "units": "SI; J in metres; poses in degrees",
        "grid": {
            "step_deg": step_deg,
            **{f"{a}_deg": list(cfg.workspace.bounds_deg(a)) for a in AXES},
            "poses": int(q.shape[0]),
        },
        "home": {
            "singular_values": sv_home.tolist(),
            "load_max": float(home.load_max),
            "load_min": float(home.load_min),
            "drive": float(home.drive),
            "condition": float(home.condition),
        },
    }
    for name in ("load_max", "load_min", "drive", "condition"):
        v = getattr(idx, name)
        stats[name] = {
            "min": float(v.min()),
            "max": float(v.max()),
            "mean": float(v.mean()),
            "std": float(v.std()),
            "argmin_deg": np.degrees(q[int(np.argmin(v))]).round(6).tolist(),
            "argmax_deg": np.degrees(q[int(np.argmax(v))]).round(6).tolist(),
        }
    return stats


def write_maps(slices: list[Any], out: Path) -> list[Path]:
    """One map per pitch slice, all on the same colour scale per index (so that
    the slices compare), with contour lines and the spread about the mean in
    each panel's title (so that a 1 % variation does not look dramatic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("load_max", "load capacity $\\sigma_{max}(G)$ [m]", "viridis"),
        ("drive", "driving performance $Q=\\sqrt{\\det J^TJ}$ [m$^3$]", "plasma"),
    )
    limits = {
        name: (
            min(float(getattr(s.indices, name).min()) for s in slices),
            max(float(getattr(s.indices, name).max()) for s in slices),
        )
        for name, _, _ in panels
    }
    paths = []
    for s in slices:
        psi, phi = s.values_deg
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.3), constrained_layout=True)
        for ax, (name, title, cmap) in zip(axes, panels, strict=True):
            val = getattr(s.indices, name)
            lo, hi = limits[name]
            mesh = ax.pcolormesh(psi, phi, val.T, shading="auto", cmap=cmap, vmin=lo, vmax=hi)
            levels = np.linspace(lo, hi, 9)[1:-1]
            cs = ax.contour(psi, phi, val.T, levels=levels, colors="k", linewidths=0.6)
            ax.clabel(cs, fontsize=7, fmt="%.4g")
            fig.colorbar(mesh, ax=ax)
            spread = 100 * (val.max() - val.min()) / val.mean()
            ax.set_xlabel("roll $\\psi$ [deg]")
            ax.set_ylabel("yaw $\\phi$ [deg]")
            ax.set_title(
                f"{title}\nrange {val.min():.5g}..{val.max():.5g} ({spread:.2g} % of mean)"
            )
        fig.suptitle(
            f"4-SPS/S performance indices at pitch $\\theta$ = {s.fixed_deg:g} deg "
            "(colour scale shared by the three pitch slices)"
        )
        path = out / f"indices_theta_{s.fixed_deg:g}.png"
        save_png(fig, path)
        paths.append(path)
    return paths
