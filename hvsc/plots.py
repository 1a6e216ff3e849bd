"""Plot helpers every report uses: the run's events as labelled vertical
lines, target bands, limit lines, per-run colours for overlays, and saving.

Events come from the log alone: the disturbance and the drive fault of the
scenario (metadata) and those a live client made (/live/events), structure
changes and drive losses and recoveries (from the /controller/sliding_surface
channel's ``mode`` and ``health``).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

if "matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND"):
    # no display needed (and none on a server); a notebook's kernel has chosen
    # its inline backend already, which shows the API's figures
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from engine.mcap_log import RunLog  # noqa: E402
from engine.metrics import live_events, scenario_of  # noqa: E402
from hvsc.outputs import save_png  # noqa: E402

MODE_LABELS = {0: "four legs", 1: "three legs", 2: "safe hold", 3: "locked leg", 4: "tension"}
EVENT_COLOURS = {
    "disturbance": "tab:purple",
    "fault": "tab:red",
    "mode": "tab:orange",
    "lost": "tab:red",
    "recovered": "tab:green",
}
RUN_COLOURS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


@dataclass(frozen=True)
class Event:
    t: float
    kind: str  # disturbance, fault, mode, lost, recovered
    label: str


def run_events(log: RunLog) -> list[Event]:
    """Every event of a run worth a vertical line, in time order."""
    sc = scenario_of(log)
    ev: list[Event] = []
    dist = sc.get("disturbance", {})
    if any(abs(v) > 0 for v in dist.get("torque_step_nm", [])):
        tau = ", ".join(f"{v:g}" for v in dist["torque_step_nm"])
        ev.append(
            Event(float(dist["torque_step_time_s"]), "disturbance", f"torque step [{tau}] N m")
        )
    fault = sc.get("fault", {})
    if fault.get("leg"):
        ev.append(
            Event(
                float(fault["time_s"]), "fault", f"leg {fault['leg']} fails ({_fail_safe(fault)})"
            )
        )
    for e in live_events(log):  # the ones the run took
        d = e["detail"]
        if "refused" in d:
            continue
        if e["kind"] == "torque_step":
            tau = ", ".join(f"{v:g}" for v in d.get("tau_nm", []))
            ev.append(Event(e["t_s"], "disturbance", f"live torque step [{tau}] N m"))
        elif e["kind"] == "drive_fault":
            ev.append(Event(e["t_s"], "fault", f"live: leg {d.get('leg')} fails "
                            f"({d.get('fail_safe')})"))  # fmt: skip
    s = log.channels.get("/controller/sliding_surface", {})
    if s and "mode" in s:
        t, mode = s["t"], s["mode"].astype(int)
        for k in np.flatnonzero(np.diff(mode)) + 1:
            ev.append(Event(float(t[k]), "mode", MODE_LABELS.get(int(mode[k]), f"mode {mode[k]}")))
        if "health" in s:
            h = s["health"] > 0
            for leg in range(h.shape[1]):
                d = np.diff(h[:, leg].astype(int))
                for k in np.flatnonzero(d < 0) + 1:
                    ev.append(Event(float(t[k]), "lost", f"drive {leg + 1} lost"))
                for k in np.flatnonzero(d > 0) + 1:
                    ev.append(Event(float(t[k]), "recovered", f"drive {leg + 1} back"))
    t_run = log.channels.get("/platform/state", {}).get("t")
    if t_run is not None and len(t_run):
        ev = [e for e in ev if t_run[0] <= e.t <= t_run[-1]]
    return sorted(ev, key=lambda e: e.t)


def _fail_safe(fault: dict[str, Any]) -> str:
    from engine.scenario import DEFAULT_FAIL_SAFE

    valve = str(fault.get("valve", "default"))
    return DEFAULT_FAIL_SAFE.get(int(fault["leg"]), "float") if valve == "default" else valve


def _merged(events: list[Event], within_s: float) -> list[Event]:
    """Events closer than ``within_s`` under one label (the first, and how
    many more), so that labels neither overlap nor grow longer than a panel."""
    out: list[Event] = []
    more: list[int] = []
    for e in events:
        if out and e.t - out[-1].t <= within_s:
            more[-1] += 1
        else:
            out.append(e)
            more.append(0)
    return [Event(e.t, e.kind, e.label + (f" (+{m} more)" if m else ""))
            for e, m in zip(out, more, strict=True)]  # fmt: skip


def vline(ax: Any, x: float, label: str = "", colour: str = "k", fontsize: int = 8) -> None:
    """A dotted vertical line at x with its label written downwards from the
    top inside the axes, clipped to them and left out of the layout (a long
    label must not shrink the panels: constrained layout would collapse them)."""
    ax.axvline(x, color=colour, lw=0.9, ls=":", zorder=0)
    if label:
        text = ax.annotate(label, (x, 0.98), xycoords=("data", "axes fraction"), rotation=90,
                           va="top", ha="right", fontsize=fontsize, color=colour,
                           annotation_clip=False, clip_on=True)  # fmt: skip
        text.set_in_layout(False)


def label_spacing(ax: Any, fontsize: float) -> float:
    """The smallest distance in x data units between two upright labels of
    ``fontsize`` points that keeps them apart (1.5 line heights)."""
    fig = ax.get_figure()
    width_in = fig.get_figwidth() * ax.get_position().width
    lo, hi = ax.get_xlim()
    return abs(hi - lo) * 1.5 * fontsize / 72.0 / max(width_in, 1e-6)


def mark_events(axes: Any, events: list[Event], label_top: bool = True) -> None:
    """Vertical lines at the events on every axis; labels on the first, where
    events too close to label apart share one."""
    axs = list(np.atleast_1d(axes).ravel())
    if not events:
        return
    within = label_spacing(axs[0], 7)
    for e in _merged(events, within)[:40]:  # a flapping drive would bury the plot
        colour = EVENT_COLOURS.get(e.kind, "grey")
        for k, ax in enumerate(axs):
            vline(ax, e.t, e.label if label_top and k == 0 else "", colour, fontsize=7)


def band(ax: Any, half_width: float, label: str) -> None:
    """A shaded target band +-half_width about zero."""
    ax.axhspan(-half_width, half_width, color="tab:green", alpha=0.12, lw=0, label=label)


def limit(ax: Any, y: float, label: str, colour: str = "grey") -> None:
    ax.axhline(y, color=colour, lw=0.8, ls="--", label=label)


def figure(rows: int, height: float = 2.2, width: float = 9.0) -> tuple[Any, Any]:
    return plt.subplots(
        rows,
        1,
        figsize=(width, 0.6 + height * rows),
        sharex=True,
        constrained_layout=True,
        squeeze=False,
    )


def finish(fig: Any, axs: Any, title: str, path: Path | None, xlabel: str = "time [s]") -> Any:
    """Title, x label and grid; saved to ``path`` (returned) and closed, or
    with ``path`` None the figure itself returned (for notebooks)."""
    axs = np.atleast_1d(axs).ravel()
    axs[0].set_title(title)
    axs[-1].set_xlabel(xlabel)
    for ax in axs:
        ax.grid(alpha=0.3)
    if path is None:
        return fig
    save_png(fig, path, dpi=100)
    return path
