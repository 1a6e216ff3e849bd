"""The plots of one run, and the overlays of several, from their logs.

Each plot function takes the log, the run's events and the output path and
returns the path written (or None when the log lacks the channels); with
the path None it returns the matplotlib figure instead (the Python API).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from engine.hil_params import HilParams
from engine.mcap_log import RunLog
from engine.metrics import AXES, MIN_PRESSURE_TARGET_PA, scenario_of
from hvsc.outputs import WriteError
from hvsc.plots import (
    MODE_LABELS,
    RUN_COLOURS,
    Event,
    band,
    figure,
    finish,
    limit,
    mark_events,
    run_events,
    vline,
)

RMS_TARGET_PCT = 0.15
"""The tracking target of the report's target table: RMS <= 0.15 % of amplitude per axis."""


def _angles(log: RunLog) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    st, rf = log.channels.get("/platform/state", {}), log.channels.get("/platform/reference", {})
    n = min(len(st.get("t", [])), len(rf.get("t", [])))
    if n == 0:
        return None
    return st["t"][:n], np.degrees(st["q"][:n]), np.degrees(rf["q_d"][:n])


def tracking(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    """Per axis: reference and response, and the error on a second axis."""
    a = _angles(log)
    if a is None:
        return None
    t, q, qd = a
    fig, axs = figure(3, 2.4)
    for i, ax in enumerate(axs[:, 0]):
        ax.plot(t, qd[:, i], "k--", lw=1, label="reference")
        ax.plot(t, q[:, i], lw=1.2, label="platform")
        ax.set_ylabel(f"{AXES[i]} [deg]")
        ax2 = ax.twinx()
        ax2.plot(t, (q[:, i] - qd[:, i]) * 1e3, color="tab:red", lw=0.8, alpha=0.8, label="error")
        ax2.set_ylabel("error [mdeg]", color="tab:red")
        ax2.tick_params(axis="y", colors="tab:red")
        if i == 0:
            h1, l1 = ax.get_legend_handles_labels()
            h2, l2 = ax2.get_legend_handles_labels()
            ax.legend(h1 + h2, l1 + l2, loc="lower left", fontsize=8, ncol=3)
    mark_events(axs[:, 0], ev)
    return finish(fig, axs[:, 0], "Tracking (error on the right axis)", path)


def error(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    """Tracking error per axis with the RMS target band (RMS_TARGET_PCT of amplitude)."""
    a = _angles(log)
    if a is None:
        return None
    t, q, qd = a
    fig, axs = figure(3, 1.8)
    for i, ax in enumerate(axs[:, 0]):
        ax.plot(t, (q[:, i] - qd[:, i]) * 1e3, lw=0.9, color=RUN_COLOURS[i])
        amp = (m.get(AXES[i]) or {}).get("amplitude_deg") or 0.0
        if amp > 0:
            band(
                ax,
                RMS_TARGET_PCT / 100 * amp * 1e3,
                f"target RMS {RMS_TARGET_PCT:g} % of amplitude",
            )
            ax.legend(loc="upper right", fontsize=8)
        ax.set_ylabel(f"{AXES[i]} error [mdeg]")
    mark_events(axs[:, 0], ev)
    return finish(fig, axs[:, 0], "Tracking error q - q_d", path)


def forces(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    """Desired and measured leg forces, and the force-loop error."""
    f = log.channels.get("/allocation/forces", {})
    if not f:
        return None
    fig, axs = figure(4, 1.9)
    for i, ax in enumerate(axs[:, 0]):
        ax.plot(f["t"], f["f_desired"][:, i] / 1e3, "k--", lw=1, label="desired")
        ax.plot(f["t"], f["f_measured"][:, i] / 1e3, lw=1, label="measured")
        err = (f["f_measured"][:, i] - f["f_desired"][:, i]) / 1e3
        ax2 = ax.twinx()
        ax2.plot(f["t"], err, color="tab:red", lw=0.7, alpha=0.7, label="error")
        ax2.set_ylabel("error [kN]", color="tab:red")
        ax.set_ylabel(f"leg {i + 1} [kN]")
        ax.text(
            0.01,
            0.05,
            f"mean error {np.mean(err):+.2f} kN",
            transform=ax.transAxes,
            fontsize=8,
            color="tab:red",
        )
        ax.legend(loc="upper right", fontsize=8, ncol=2)
    mark_events(axs[:, 0], ev)
    return finish(fig, axs[:, 0], "Leg forces: allocation and force loop", path)


def pressures(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    cyl = scenario_of(log).get("plant", {}).get("cylinder", {})
    fig, axs = figure(4, 1.9)
    drawn = False
    for i, ax in enumerate(axs[:, 0]):
        c = log.channels.get(f"/cylinder/{i + 1}", {})
        if not c:
            continue
        drawn = True
        ax.plot(c["t"], c["p_A"] / 1e6, lw=1, label="p_A")
        ax.plot(c["t"], c["p_B"] / 1e6, lw=1, label="p_B")
        if "supply_pressure_pa" in cyl:
            limit(ax, cyl["supply_pressure_pa"] / 1e6, "supply", "tab:blue")
            limit(ax, cyl["relief_pressure_pa"] / 1e6, "relief", "tab:red")
        limit(ax, MIN_PRESSURE_TARGET_PA / 1e6, "min target", "tab:orange")
        ax.set_ylabel(f"leg {i + 1} [MPa]")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    if not drawn:
        return None
    mark_events(axs[:, 0], ev)
    return finish(fig, axs[:, 0], "Chamber pressures", path)


def sliding_surface(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    s = log.channels.get("/controller/sliding_surface", {})
    if not s:
        return None
    gains = _controller(log)
    phi = gains.get("gains", {}).get("boundary_layer_rad_s")
    fig, axs = figure(3, 1.7)
    for i, ax in enumerate(axs[:, 0]):
        ax.plot(s["t"], s["s"][:, i], lw=0.9, color=RUN_COLOURS[i])
        if phi:
            limit(ax, phi[i], "boundary layer +-Phi", "tab:orange")
            limit(ax, -phi[i], "", "tab:orange")
            ax.legend(loc="upper right", fontsize=8)
        ax.set_ylabel(f"s {AXES[i]} [rad/s]")
    mark_events(axs[:, 0], ev)
    return finish(fig, axs[:, 0], surface_title(gains.get("gains", {})), path)


def surface_title(gains: dict[str, Any]) -> str:
    """The sliding variable's definition with the run's slopes: the VSC's
    surface is integral (Lambda_I int e, its integral clamped)."""
    lam, lam_i = gains.get("lambda_per_s"), gains.get("integral_per_s2")
    if lam_i is None:
        return "Sliding variable s = edot + Lambda e" + (
            f" (Lambda = {_vec(lam)} 1/s)" if lam else ""
        )
    clamp = gains.get("integral_limit_rad_s")
    return (
        "Sliding variable s = edot + Lambda e + Lambda_I int e\n"
        f"(Lambda = {_vec(lam)} 1/s, Lambda_I = {_vec(lam_i)} 1/s^2"
        + (f", |int e| <= {clamp:g} rad s" if clamp is not None else "")
        + ")"
    )


def _vec(v: Any) -> str:
    return ", ".join(f"{x:g}" for x in np.atleast_1d(v))


def valves(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    """Valve command and spool position per leg."""
    fig, axs = figure(4, 1.7)
    drawn = False
    for i, ax in enumerate(axs[:, 0]):
        c = log.channels.get(f"/cylinder/{i + 1}", {})
        if not c:
            continue
        drawn = True
        ax.plot(c["t"], c["command"], lw=0.8, label="command")
        ax.plot(c["t"], c["spool"], lw=0.8, label="spool")
        if np.any(c.get("bypass", np.zeros(1)) > 0):
            ax.plot(c["t"], c["bypass"], lw=0.8, label="bypass")
        ax.set_ylabel(f"leg {i + 1} [-1..1]")
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    if not drawn:
        return None
    mark_events(axs[:, 0], ev)
    return finish(fig, axs[:, 0], "Valve commands and spool positions", path)


def structure(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    """Structure mode and each drive's health as a timeline."""
    s = log.channels.get("/controller/sliding_surface", {})
    if not s or "mode" not in s:
        return None
    fig, axs = figure(2, 1.6)
    ax0, ax1 = axs[0, 0], axs[1, 0]
    ax0.step(s["t"], s["mode"], where="post", lw=1.2)
    ax0.set_yticks(list(MODE_LABELS), list(MODE_LABELS.values()))
    ax0.set_ylim(-0.5, 2.5)
    h = s.get("health")
    if h is not None:
        for leg in range(h.shape[1]):
            ok = h[:, leg] > 0
            ax1.fill_between(s["t"], leg + 0.1, leg + 0.9, where=ok, step="post", color="tab:green")
            ax1.fill_between(s["t"], leg + 0.1, leg + 0.9, where=~ok, step="post", color="tab:red")
        ax1.set_yticks(
            [k + 0.5 for k in range(h.shape[1])], [f"drive {k + 1}" for k in range(h.shape[1])]
        )
    ax1.set_ylabel("health (green up)")
    mark_events(axs[:, 0], ev)
    return finish(fig, axs[:, 0], "Structure mode and drive health", path)


def cycle_time(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    import matplotlib.pyplot as plt

    s = log.channels.get("/controller/sliding_surface", {})
    if not s or "cycle_time_us" not in s:
        return None
    c = s["cycle_time_us"]
    c = c[np.isfinite(c)]
    if c.size == 0:
        return None
    p50, p99, top = np.percentile(c, 50), np.percentile(c, 99), c.max()
    fig, ax = plt.subplots(figsize=(9, 3.4), constrained_layout=True)
    ax.hist(c, bins=list(np.logspace(np.log10(max(c.min(), 0.1)), np.log10(top * 1.01), 60)))
    ax.set_xscale("log")
    ax.set_yscale("log")
    for v, name in ((p50, "p50"), (p99, "p99"), (top, "max")):
        vline(ax, v, f"{name} {v:.1f} us")
    ax.set_ylabel("cycles")
    return finish(fig, np.array([ax]), "Controller cycle time", path, "controller cycle time [us]")


RUN_PLOTS: dict[str, Callable[[RunLog, list[Event], Path | None, dict[str, Any]], Any]] = {
    "tracking": tracking,
    "error": error,
    "forces": forces,
    "pressures": pressures,
    "sliding_surface": sliding_surface,
    "valves": valves,
    "structure": structure,
    "cycle_time": cycle_time,
}


def _controller(log: RunLog) -> dict[str, Any]:
    try:
        return dict(json.loads(log.metadata.get("controller", {}).get("json", "{}")))
    except ValueError:
        return {}


# --------------------------------------------------------------------- HIL


def _frames(log: RunLog) -> dict[str, np.ndarray]:
    return log.channels.get("/can/frames", {})


def measured_bus_load(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    """Measured bus load over time in 20 ms windows, from the frames on the wire."""
    import matplotlib.pyplot as plt

    from hil.protocol import fd_frame_time_s, frame_bits

    fr = _frames(log)
    if not fr:
        return None
    hil = scenario_of(log).get("hil", {})
    bitrate = float(hil.get("bitrate", HilParams.bitrate))
    data_bitrate = float(hil.get("data_bitrate", HilParams.data_bitrate))
    lost = ("dropped", "silent", "bus_off", "overrun")
    on_wire = np.array([not str(f).startswith(lost) for f in fr["fate"]], dtype=bool)
    t = fr["t"][on_wire]
    fd = fr["fd"][on_wire] if "fd" in fr else np.zeros(t.size, dtype=bool)
    busy = np.array([  # CAN FD frames with the bit-rate switch (docs/can_fd.md)
        fd_frame_time_s(int(n), False, bitrate, data_bitrate, True) if f
        else frame_bits(int(n)) / bitrate
        for n, f in zip(fr["dlc"][on_wire], fd, strict=True)
    ])  # fmt: skip
    if t.size == 0:
        return None
    window = 0.02
    edges = np.arange(max(t.min(), 0.0), t.max() + window, window)
    load, _ = np.histogram(t, edges, weights=busy)
    fig, ax = plt.subplots(figsize=(9, 3.2), constrained_layout=True)
    ax.step(edges[:-1], 100 * load / window, where="post")
    limit(ax, 100.0, "capacity", "tab:red")
    limit(ax, 70.0, "70 % warning", "tab:orange")
    ax.set_ylabel("bus load [%]")
    ax.legend(loc="lower right", fontsize=8)
    mark_events(np.array([ax]), ev)
    return finish(fig, np.array([ax]), "CAN bus load (20 ms windows, worst-case stuffing)", path)


def sync_to_tpdo_us(log: RunLog) -> np.ndarray:
    """Per cycle, the time from the cycle's SYNC being issued to the last
    drive TPDO of that cycle received (us, 0.1 us resolution), as hil.json
    measures it. Lockstep logs stamp a frame at its end on the simulated
    wire, so the reference is the cycle's start (the row whose time is the
    last at or before the SYNC frame), not the SYNC frame's own end (which
    would leave out the SYNC's ~50 us on the wire); real-time logs stamp
    frames when sent or received and the SYNC is its own reference."""
    fr = _frames(log)
    if not fr:
        return np.zeros(0)
    t, cid = fr["t"], fr["id"].astype(int)
    base = cid & 0x780
    syncs = t[(cid == 0x080) & (t >= 0)]
    tpdo = t[((base == 0x180) | (base == 0x280)) & (cid & 0x7F >= 1) & (cid & 0x7F <= 4)]
    if syncs.size < 2 or tpdo.size == 0:
        return np.zeros(0)
    issued = syncs
    rows = log.channels.get("/platform/state", {}).get("t")
    if log.metadata.get("hil", {}).get("mode") == "lockstep" and rows is not None and len(rows):
        at = np.searchsorted(rows, syncs + 1e-12, side="right") - 1
        issued = np.where(at >= 0, rows[np.maximum(at, 0)], syncs)
    k = np.searchsorted(syncs, tpdo, side="right") - 1
    ok = k >= 0
    lat = np.zeros(syncs.size)
    np.maximum.at(lat, k[ok], tpdo[ok] - issued[k[ok]])
    got = np.zeros(syncs.size, bool)
    got[k[ok]] = True
    return np.round(lat[got] * 1e6, 1)  # 0.1 us: below that it is float noise


def latency(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    """SYNC-to-last-TPDO latency per cycle (see :func:`sync_to_tpdo_us`)."""
    import matplotlib.pyplot as plt

    lat = sync_to_tpdo_us(log)
    if lat.size == 0:
        return None
    fig, ax = plt.subplots(figsize=(9, 3.2), constrained_layout=True)
    lo, hi = float(lat.min()), float(lat.max())
    ax.hist(lat, bins=60 if hi - lo > 30 else list(np.arange(lo - 5, hi + 6, 1.0)))
    for v, name in (
        (np.median(lat), "median"),
        (np.percentile(lat, 99), "p99"),
        (lat.max(), "max"),
    ):
        vline(ax, v, f"{name} {v:.0f} us")
    ax.set_ylabel("cycles")
    return finish(fig, np.array([ax]), "SYNC-to-TPDO latency (from the SYNC's issue, as hil.json)",
                  path, "SYNC issued to last TPDO received [us]")  # fmt: skip


def frame_classes(log: RunLog, ev: list[Event], path: Path | None, m: dict[str, Any]) -> Any:
    """Frames the master received, by class (from the run's HIL summary)."""
    import matplotlib.pyplot as plt

    try:
        summary = json.loads(log.metadata.get("hil_summary", {}).get("json", "{}"))
    except ValueError:
        return None
    classes = summary.get("frames_by_class")
    if not classes:
        return None
    fig, ax = plt.subplots(figsize=(9, 3.2), constrained_layout=True)
    names, counts = list(classes), [int(classes[k]) for k in classes]
    # a log axis has no zero: a class with no frames gets no bar, only its "0"
    heights = [c if c > 0 else np.nan for c in counts]
    bars = ax.bar(names, heights, color=["tab:green"] + ["tab:red"] * (len(names) - 1))
    ax.set_yscale("log")
    ax.set_ylim(0.5, max(max(counts), 1) * 3.0)
    for b, c in zip(bars, counts, strict=True):
        ax.annotate(str(c), (b.get_x() + b.get_width() / 2, c if c > 0 else 0.5),
                    ha="center", va="bottom", fontsize=8)  # fmt: skip
    ax.set_ylabel("frames")
    return finish(fig, np.array([ax]), "Frames received by the master, by class", path, "class")


HIL_PLOTS = {"bus_load": measured_bus_load, "latency": latency, "frame_classes": frame_classes}


def plot_run(
    log: RunLog, out: Path, m: dict[str, Any], prefix: str = "",
    failed: list[WriteError] | None = None,
) -> list[Path]:  # fmt: skip
    """Every plot of one run that its log has the channels for. With
    ``failed``, a plot that cannot be written (a full disk) is appended to
    it and the others are still tried; without, its WriteError is raised."""
    ev = run_events(log)
    paths = []
    plots = dict(RUN_PLOTS)
    if _frames(log):
        plots.update(HIL_PLOTS)
    for name, plot in plots.items():
        try:
            p = plot(log, ev, out / f"{prefix}{name}.png", m)
        except WriteError as exc:
            if failed is None:
                raise
            failed.append(exc)
            continue
        if p is not None:
            paths.append(p)
    return paths


# ---------------------------------------------------------------- overlays


def overlay(logs: list[RunLog], labels: list[str], out: Path) -> list[Path]:
    """Several runs on the same axes, one colour per run: response and error per axis."""
    series = [(_angles(log), lab) for log, lab in zip(logs, labels, strict=True)]
    series = [(a, lab) for a, lab in series if a is not None]
    if len(series) < 2:
        return []
    paths = []
    for what in ("response", "error"):
        fig, axs = figure(3, 2.2)
        for k, (a, lab) in enumerate(series):
            t, q, qd = a  # type: ignore[misc]
            colour = RUN_COLOURS[k % len(RUN_COLOURS)]
            for i, ax in enumerate(axs[:, 0]):
                if what == "response":
                    if k == 0:
                        ax.plot(t, qd[:, i], "k--", lw=1, label="reference")
                    ax.plot(t, q[:, i], lw=1, color=colour, label=lab)
                    ax.set_ylabel(f"{AXES[i]} [deg]")
                else:
                    ax.plot(t, (q[:, i] - qd[:, i]) * 1e3, lw=0.9, color=colour, label=lab)
                    ax.set_ylabel(f"{AXES[i]} error [mdeg]")
        axs[0, 0].legend(loc="upper right", fontsize=8)
        title = "Comparison: response" if what == "response" else "Comparison: tracking error"
        paths.append(finish(fig, axs[:, 0], title, out / f"compare_{what}.png"))
    return paths
