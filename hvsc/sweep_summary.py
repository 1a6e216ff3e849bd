"""What a sweep found: percentiles, worst samples, failures, sensitivities, plots.

The headline figure of a run is ``error_pct_worst_axis``: the largest of the
three axes' RMS tracking errors in % of their amplitude. Sensitivity is
Spearman's rank correlation of each numeric varied parameter with it (rank,
not linear: payload mass or bulk modulus act nonlinearly); a categorical
parameter (leg, fail-safe) gets the median headline per value instead.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from scipy.stats import spearmanr

from hvsc.outputs import write_text_atomic
from hvsc.plots import figure, finish, plt
from hvsc.tables import html_table, markdown

HEADLINE = "error_pct_worst_axis"
KEY_METRICS = (
    HEADLINE,
    "psi.rms_error_pct_of_amplitude",
    "theta.rms_error_pct_of_amplitude",
    "phi.rms_error_pct_of_amplitude",
    "effort.command_rms_mean",
    "effort.chattering_index_mean",
    "pressures.min_mpa",
    "pressures.max_mpa",
    "safety.beyond_workspace_deg",
    "safety.end_stop_margin_mm",
    "allocation.saturation_count",
)
PERCENTILES = (5, 50, 95)
NOT_METRICS = {"sample_id", "seed", "wall_s"}


def column(table: pa.Table, name: str) -> np.ndarray:
    """A numeric column as float64 (null -> NaN)."""
    return np.array(
        [math.nan if v is None else float(v) for v in table[name].to_pylist()], dtype=float
    )


def summarize(table: pa.Table, params: list[str], worst_n: int = 5) -> dict[str, Any]:
    status = table["status"].to_pylist()
    counts: dict[str, int] = {}
    for s in status:
        counts[s] = counts.get(s, 0) + 1
    reasons: dict[str, int] = {}
    for s, r in zip(status, table["reason"].to_pylist(), strict=True):
        if s != "ok" and r:
            key = r.split(" at t = ")[0][:120]
            reasons[key] = reasons.get(key, 0) + 1
    metrics = {}
    for name in table.column_names:
        if name in NOT_METRICS or name.startswith("param.") or not _numeric(table, name):
            continue
        v = column(table, name)
        v = v[np.isfinite(v)]
        if v.size:
            metrics[name] = {
                **{f"p{p}": float(np.percentile(v, p)) for p in PERCENTILES},
                "mean": float(v.mean()), "max": float(v.max()), "min": float(v.min()),
                "n": int(v.size),
            }  # fmt: skip
    return {
        "runs": table.num_rows,
        "status": counts,
        "failure_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
        "metrics": metrics,
        "worst": worst_rows(table, params, worst_n),
        "sensitivity": sensitivity(table, params),
        "wall_s_per_run_median": float(np.median(column(table, "wall_s"))),
    }


def _numeric(table: pa.Table, name: str) -> bool:
    t = table.schema.field(name).type
    return bool(pa.types.is_floating(t) or pa.types.is_integer(t) or pa.types.is_boolean(t))


def worst_rows(table: pa.Table, params: list[str], n: int) -> list[dict[str, Any]]:
    """The n worst runs: failed ones first, then by headline error."""
    head = column(table, HEADLINE) if HEADLINE in table.column_names else np.full(
        table.num_rows, math.nan
    )  # fmt: skip
    status = table["status"].to_pylist()
    score = np.where(np.isfinite(head), head, math.inf)
    order = sorted(range(table.num_rows), key=lambda i: (status[i] == "ok", -score[i]))
    out = []
    for i in order[:n]:
        row = {"sample_id": int(table["sample_id"][i].as_py()), "status": status[i],
               "reason": table["reason"][i].as_py(), HEADLINE: float(head[i])}  # fmt: skip
        row.update({p: table[p][i].as_py() for p in params if p in table.column_names})
        out.append(row)
    return out


def sensitivity(table: pa.Table, params: list[str]) -> list[dict[str, Any]]:
    """Rank correlation of each numeric parameter with the headline, strongest first."""
    if HEADLINE not in table.column_names:
        return []
    y = column(table, HEADLINE)
    res = []
    for p in params:
        if p not in table.column_names:
            continue
        if _numeric(table, p) and not pa.types.is_boolean(table.schema.field(p).type):
            x = column(table, p)
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.sum() >= 3 and np.ptp(x[ok]) > 0 and np.ptp(y[ok]) > 0:
                rho = float(spearmanr(x[ok], y[ok]).statistic)
                # A V-shaped effect (an offset either way hurts) has no monotonic
                # trend: rank the distance from the median too.
                dev = np.abs(x[ok] - np.median(x[ok]))
                rho_dev = float(spearmanr(dev, y[ok]).statistic) if np.ptp(dev) > 0 else 0.0
                res.append({"parameter": p, "spearman_rho": rho,
                            "spearman_rho_distance_from_median": rho_dev})  # fmt: skip
            continue
        groups: dict[str, list[float]] = {}
        for v, h in zip(table[p].to_pylist(), y, strict=True):
            if math.isfinite(h):
                groups.setdefault(str(v), []).append(float(h))
        res.append(
            {
                "parameter": p,
                "median_by_value": {k: float(np.median(v)) for k, v in sorted(groups.items())},
            }
        )
    return sorted(res, key=lambda r: -_strength(r))


def _strength(r: dict[str, Any]) -> float:
    return max(
        abs(r.get("spearman_rho", 0.0)), abs(r.get("spearman_rho_distance_from_median", 0.0))
    )


# ------------------------------------------------------------------ writing


def write_summary(table: pa.Table, params: list[str], out: Path, worst_n: int) -> dict[str, Any]:
    """summary.json, summary.md, summary.html and the plots; returns the summary."""
    s = summarize(table, params, worst_n)
    plots = _plots(table, params, s, out)
    write_text_atomic(out / "summary.json", json.dumps(_clean(s), indent=2) + "\n")
    tables = _tables(s, params)
    md = ["# Sweep summary", "", f"{s['runs']} runs: " + _status_text(s), ""]
    body = ["<h1>Sweep summary</h1>", f"<p>{html.escape(str(s['runs']))} runs: "
            f"{html.escape(_status_text(s))}</p>"]  # fmt: skip
    for title, t in tables:
        md += [f"## {title}", "", markdown(t), ""]
        body += [f"<h2>{html.escape(title)}</h2>", html_table(t)]
    md += [f"![{p.stem}]({p.name})" for p in plots]
    from hvsc.report import html_page, img

    body += [img(p) for p in plots]
    write_text_atomic(out / "summary.md", "\n".join(md) + "\n")
    write_text_atomic(out / "summary.html", html_page("hvsc sweep", body))
    return s


def _status_text(s: dict[str, Any]) -> str:
    return ", ".join(f"{n} {k}" for k, n in sorted(s["status"].items()))


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.4g}"
    return "-" if v is None else str(v)


def _tables(s: dict[str, Any], params: list[str]) -> list[tuple[str, list[list[str]]]]:
    pct = ["metric", *[f"p{p}" for p in PERCENTILES], "max", "runs"]
    rows = [pct] + [
        [k, *[_fmt(s["metrics"][k][f"p{p}"]) for p in PERCENTILES], _fmt(s["metrics"][k]["max"]),
         str(s["metrics"][k]["n"])]
        for k in KEY_METRICS if k in s["metrics"]
    ]  # fmt: skip
    worst = [["sample", "status", HEADLINE, *[p.removeprefix("param.") for p in params]]] + [
        [str(w["sample_id"]), w["status"], _fmt(w[HEADLINE]), *[_fmt(w.get(p)) for p in params]]
        for w in s["worst"]
    ]
    head = ["parameter", f"Spearman rho with {HEADLINE}", "rho of the distance from the median"]
    sens = [head] + [
        [r["parameter"].removeprefix("param."),
         _fmt(r["spearman_rho"]) if "spearman_rho" in r else
         "median by value: " + ", ".join(f"{k}: {v:.3g}" for k, v in r["median_by_value"].items()),
         _fmt(r.get("spearman_rho_distance_from_median"))]
        for r in s["sensitivity"]
    ]  # fmt: skip
    out = [("Metrics (percentiles over the runs)", rows), ("Worst samples", worst),
           ("Sensitivity ranking", sens)]  # fmt: skip
    if s["failure_reasons"]:
        out.append(
            (
                "Why runs failed",
                [["reason", "runs"]] + [[k, str(v)] for k, v in s["failure_reasons"].items()],
            )
        )
    return out


def _plots(table: pa.Table, params: list[str], s: dict[str, Any], out: Path) -> list[Path]:
    if HEADLINE not in table.column_names:
        return []
    y = column(table, HEADLINE)
    ok = np.array([st == "ok" for st in table["status"].to_pylist()])
    paths = []
    numeric = [p for p in params if _numeric(table, p)]
    if params:
        fig, axs = plt.subplots(1, len(params), figsize=(3.2 * len(params) + 0.6, 3.2),
                                constrained_layout=True, squeeze=False)  # fmt: skip
        for ax, p in zip(axs[0], params, strict=True):
            x = column(table, p) if p in numeric else _codes(table, p, ax)
            ax.scatter(x[ok], y[ok], s=8, label="ok")
            if (~ok).any():
                ax.scatter(x[~ok], np.where(np.isfinite(y[~ok]), y[~ok], np.nanmax(y) if
                           np.isfinite(y).any() else 1.0), s=14, marker="x", color="tab:red",
                           label="unsafe / failed")  # fmt: skip
            ax.set_xlabel(p.removeprefix("param."))
            ax.grid(alpha=0.3)
        axs[0][0].set_ylabel("worst-axis RMS error [% of amplitude]")
        axs[0][0].legend(fontsize=7)
        fig.suptitle("Tracking error vs each varied parameter")
        paths.append(_save(fig, out / "sweep_scatter.png"))
    fig, axs = figure(1, 3.0)
    ax = axs[0][0]
    for name, label in [(HEADLINE, "worst axis")] + [
        (f"{a}.rms_error_pct_of_amplitude", a) for a in ("psi", "theta", "phi")
    ]:
        if name in table.column_names:
            v = np.sort(column(table, name)[np.isfinite(column(table, name))])
            if v.size:
                ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=label)
    ax.set_ylabel("fraction of runs")
    ax.legend(fontsize=8)
    paths.append(finish(fig, axs, "CDF of the RMS tracking error", out / "sweep_cdf.png",
                        "RMS error [% of amplitude]"))  # fmt: skip
    ranked = [r for r in s["sensitivity"] if "spearman_rho" in r]
    if ranked:
        fig, axs = figure(1, 0.4 * len(ranked) + 1.2)
        ax = axs[0][0]
        names = [r["parameter"].removeprefix("param.") for r in ranked][::-1]
        rho = [r["spearman_rho"] for r in ranked][::-1]
        dev = [r["spearman_rho_distance_from_median"] for r in ranked][::-1]
        y = np.arange(len(names))
        ax.barh(y + 0.2, rho, height=0.4, color="tab:blue", label="rho (value)")
        ax.barh(y - 0.2, dev, height=0.4, color="tab:orange", label="rho (distance from median)")
        ax.set_yticks(y, names)
        ax.set_xlim(-1, 1)
        ax.legend(fontsize=7)
        paths.append(finish(fig, axs, "Sensitivity: rank correlation with the worst-axis error",
                            out / "sweep_sensitivity.png", "rank correlation"))  # fmt: skip
    return paths


def _codes(table: pa.Table, p: str, ax: Any) -> np.ndarray:
    values = [str(v) for v in table[p].to_pylist()]
    cats = sorted(set(values))
    ax.set_xticks(range(len(cats)), cats)
    return np.array([cats.index(v) for v in values], dtype=float)


def _save(fig: Any, path: Path) -> Path:
    from hvsc.outputs import save_png

    save_png(fig, path, dpi=100)
    return path


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
