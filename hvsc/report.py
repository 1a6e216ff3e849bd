"""Tracking-error reports (Markdown, HTML, PNG plots) from run logs."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from engine.mcap_log import RunLog
from engine.metrics import AXES, MIN_PRESSURE_TARGET_PA, compute_metrics
from hvsc.outputs import WriteError, write_text_atomic
from hvsc.run_plots import RMS_TARGET_PCT, overlay, plot_run
from hvsc.tables import html_table, markdown


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not np.isfinite(v):
            return "-"
        return f"{v:.{digits}g}"
    return str(v)


def _table(header: list[str], rows: list[list[Any]]) -> list[list[str]]:
    return [header] + [[_fmt(c) for c in r] for r in rows]


def run_label(log: RunLog, m: dict[str, Any]) -> str:
    """Controller, scenario file and log: what a legend needs to tell runs apart."""
    scenario = Path(log.metadata.get("run", {}).get("scenario_file", "") or "?").stem
    return f"{m.get('controller', '?')} / {scenario} ({log.path.parent.name}/{log.path.name})"


def img(path: Path) -> str:
    """An <img> with the PNG embedded, so that report.html is one self-contained file."""
    data = base64.b64encode(path.read_bytes()).decode()
    alt = html.escape(path.stem.replace("_", " "))
    tag = f'<img src="data:image/png;base64,{data}" alt="{alt}">'
    return f"<figure>{tag}<figcaption>{alt}</figcaption></figure>"


Section = tuple[str, list[list[str]]]


def sections(m: dict[str, Any]) -> list[Section]:
    """(title, table) pairs describing one run."""
    out = [_tracking(m)]
    if m.get("governor"):
        out.append(_governor(m["governor"]))
    if "steps" in m:
        out.append(_steps(m["steps"]))
    if "disturbance" in m:
        out.append(_disturbance(m["disturbance"]))
    if m.get("fault") or m.get("safety"):
        out.append(_safety(m))
    out.append(_cylinders(m))
    out.append(_effort_and_allocation(m))
    if m.get("live_events"):
        out.append(_live_events(m["live_events"]))
    return out


def realtime_sections(log: RunLog) -> list[Section]:
    """A real-time HIL run's cycle timing (its hil_summary), cyclictest's way:
    how late each cycle started, overruns, the drives' answer."""
    if log.metadata.get("hil", {}).get("mode") != "realtime":
        return []
    try:
        s = json.loads(log.metadata.get("hil_summary", {}).get("json", "{}"))
    except ValueError:
        return []
    if "cycle_latency_p50_us" not in s:
        return []

    def three(key: str) -> str:
        got = [s.get(f"{key}_{q}_us") for q in ("p50", "p99", "max")]
        return " / ".join("-" if v is None else f"{float(v):.0f}" for v in got)

    s = {**s, **{f"sync_to_tpdo_{a}_us": s.get(f"sync_to_tpdo_{b}_us")
                 for a, b in (("p50", "median"), ("p99", "p99"), ("max", "max"))}}  # fmt: skip
    rows: list[list[Any]] = [
        ["rate [Hz]", log.metadata["hil"].get("rate_hz", "?")],
        ["cycles", s.get("cycles")],
        ["cycle-start latency p50 / p99 / max [us]", three("cycle_latency")],
        ["overruns (per minute)", f"{s.get('overruns', 0)} ({s.get('overruns_per_min', 0):.1f})"],
        ["SYNC to last TPDO p50 / p99 / max [us]", three("sync_to_tpdo")],
        ["schedule slips (longest) [ms]",
         f"{s.get('schedule_slips', 0)} ({s.get('schedule_slip_max_ms', 0):.1f})"],
    ]  # fmt: skip
    return [("Real-time cycle", _table(["quantity", "value"], rows))]


MAX_EVENT_ROWS = 200
"""Rows of the master's events the report lists; a fuzzed bus logs
thousands, and hil.json keeps them all."""


def hil_sections(log: RunLog) -> list[Section]:
    """What a HIL run's hil_summary adds to the report: the real-time
    cycle's timing, every fault reset the master sent (hil.recovery), and
    what the master saw and did, when (its events: drives lost and back,
    restarts, intruding frames, holds)."""
    try:
        s = json.loads(log.metadata.get("hil_summary", {}).get("json", "{}"))
    except ValueError:
        return []
    out = realtime_sections(log)
    if resets := s.get("fault_resets") or []:
        rows = [[f"{r['t_s']:.3f}", r["node"], r["cause"], r["result"]] for r in resets]
        table = _table(["t [s]", "node", "cause (last fault EMCY)", "result"], rows)
        out.append(("Master's fault resets", table))
    if events := s.get("events") or []:
        out.append(_master_events(events))
    return out


def _master_events(events: list[dict[str, Any]]) -> Section:
    """The master's events in time order, the first :data:`MAX_EVENT_ROWS`
    listed and the rest counted."""
    shown = events[:MAX_EVENT_ROWS]
    rows: list[list[Any]] = [[f"{e['t']:.3f}", e["node"], e["what"]] for e in shown]
    if len(events) > len(shown):
        rows.append(["...", "", f"{len(events) - len(shown)} more in hil.json"])
    return "Master's events", _table(["t [s]", "node", "event"], rows)


def _live_events(events: list[dict[str, Any]]) -> Section:
    """Every change a live client made (hvsc.live), when it took effect."""
    rows = [[f"{e['t_s']:.3f}", e["kind"], json.dumps(e["detail"]), e["source"]] for e in events]
    return "Live changes", _table(["t [s]", "change", "detail", "from"], rows)


def _tracking(m: dict[str, Any]) -> Section:
    header = ["axis", "RMS [deg]", "RMS [% of amplitude]", "max [deg]", "IAE [deg s]",
              "ITAE [deg s^2]"]  # fmt: skip
    rows = [
        [axis, a["rms_error_deg"], a["rms_error_pct_of_amplitude"], a["max_error_deg"],
         a["iae_deg_s"], a["itae_deg_s2"]]
        for axis in AXES
        if (a := m.get(axis))
    ]  # fmt: skip
    return "Tracking error", _table(header, rows)


def _governor(g: dict[str, Any]) -> Section:
    """The reference governor (controller.governor): how much it slowed the reference."""
    rows = [
        ["tracking error measured against", g.get("tracking_measured_against")],
        ["smallest time scale", g.get("min_scale")],
        ["time governed (scale < 1) [s]", g.get("time_governed_s")],
        ["reference behind the run at its end [s]", g.get("reference_lag_s")],
    ]
    return "Reference governor", _table(["quantity", "value"], rows)


def _steps(steps: list[dict[str, Any]]) -> Section:
    header = ["start [s]", "axis", "step [deg]", "overshoot [%]", "settling 2 % [s]",
              "steady-state error [deg]"]  # fmt: skip
    rows = [
        [f"{s['time_s']:g}", ax, v["step_deg"], v["overshoot_pct"], v["settling_time_s"],
         v["steady_state_error_deg"]]
        for s in steps
        for ax, v in s["axes"].items()
    ]  # fmt: skip
    return "Steps", _table(header, rows)


def _disturbance(d: dict[str, Any]) -> Section:
    header = ["axis", "error before [deg]", "peak error after [deg]",
              f"back within {d.get('band_x_pre_error', 2):g}x and stays [s]",
              "residual offset [deg]"]  # fmt: skip
    rows = [
        [ax, d[ax]["pre_error_deg"], d[ax]["peak_error_deg"],
         d[ax]["recovery_time_s"] if d[ax].get("recovered") else "not recovered",
         d[ax].get("residual_offset_deg")]
        for ax in AXES
        if ax in d
    ]  # fmt: skip
    return f"Disturbance rejection (torque step at {d['time_s']:g} s)", _table(header, rows)


def _safety(m: dict[str, Any]) -> Section:
    """The drive fault (fail-safe, axes it left without control) and the safety checks."""
    s = m.get("safety", {})
    rows: list[list[Any]] = []
    for f in m.get("faults") or ([m["fault"]] if m.get("fault") else []):
        free = ", ".join(f.get("uncontrollable_axes", [])) or "none"
        live = " (live)" if f.get("source") == "live" else ""
        rows += [
            ["drive fault" + live,
             f"leg {f['leg']} at {f['time_s']:g} s, fail-safe {f['fail_safe']}"],
            ["axes the fault leaves without control", free],
        ]  # fmt: skip
    if s:
        rows += [
            ["beyond the workspace, worst axis [deg]", s.get("beyond_workspace_deg")],
            ["smallest end-stop margin [mm]", s.get("end_stop_margin_mm")],
            ["lowest chamber of the legs in service [MPa]", s.get("active_chamber_min_mpa")],
            ["lowest chamber of the failed leg [MPa]", s.get("failed_leg_chamber_min_mpa")],
            ["safe (workspace + 0.5 deg, end stops, [0.5 MPa, relief))",
             "yes" if s.get("safe") else "no"],
        ]  # fmt: skip
    return "Fault and safety", _table(["quantity", "value"], rows)


def _cylinders(m: dict[str, Any]) -> Section:
    eff, pr = m.get("effort", {}), m.get("pressures", {})
    fl = m.get("allocation", {}).get("force_loop", {})
    header = ["leg", "valve command RMS", "chattering index (>20 Hz power)",
              "force-loop error mean [kN]", "force-loop error RMS [kN]", "p_A min [MPa]",
              "p_A max [MPa]", "p_B min [MPa]", "p_B max [MPa]"]  # fmt: skip
    rows = []
    for leg in ("1", "2", "3", "4"):
        if leg in eff.get("legs", {}):
            e, p = eff["legs"][leg], pr["legs"][leg]
            rows.append(
                [leg, e["command_rms"], e["chattering_index"],
                 fl.get(leg, {}).get("mean_error_kn"), fl.get(leg, {}).get("rms_error_kn"),
                 p["p_A_min_mpa"], p["p_A_max_mpa"], p["p_B_min_mpa"], p["p_B_max_mpa"]]
            )  # fmt: skip
    return "Cylinders", _table(header, rows)


def _effort_and_allocation(m: dict[str, Any]) -> Section:
    eff, pr = m.get("effort", {}), m.get("pressures", {})
    al, tm = m.get("allocation", {}), m.get("timing", {})
    changes = ", ".join(
        f"{c['time_s']:g} s -> mode {c['mode']}" for c in al.get("mode_changes", [])
    )
    power = (
        f"{_fmt(eff.get('hydraulic_power_mean_kw'))} / {_fmt(eff.get('hydraulic_power_peak_kw'))}"
    )
    chambers = f"{_fmt(pr.get('min_mpa'))} / {_fmt(pr.get('max_mpa'))}"
    preload = (
        f"{_fmt(al.get('preload_mean_n'))} [{_fmt(al.get('preload_min_n'))}, "
        f"{_fmt(al.get('preload_max_n'))}]"
    )
    cycle = (
        f"{_fmt(tm.get('cycle_time_median_us'))} / {_fmt(tm.get('cycle_time_p99_us'))} / "
        f"{_fmt(tm.get('cycle_time_max_us'))}"
    )
    rows = [
        ["hydraulic supply power, mean / peak [kW]", power],
        ["chamber pressure min / max [MPa]", chambers],
        ["cycles with a chamber below 0.5 MPa", pr.get("cycles_below_0.5_mpa")],
        ["internal preload lambda mean [min, max] [N]", preload],
        ["allocation saturation count", al.get("saturation_count")],
        ["structure changes", changes or "none"],
        ["FK consistency residual max [m]", al.get("fk_residual_max_m")],
        ["controller cycle median / p99 / max [us]", cycle],
    ]
    return "Effort, pressures, allocation", _table(["quantity", "value"], rows)


def targets(m: dict[str, Any]) -> list[list[str]]:
    """The product targets of the default scenario, checked on this run."""
    rows = []
    for axis in AXES:
        pct = m.get(axis, {}).get("rms_error_pct_of_amplitude")
        if pct is not None:
            rows.append(
                [
                    f"RMS error {axis} <= {RMS_TARGET_PCT:g} % of amplitude",
                    f"{_fmt(pct)} %",
                    "yes" if pct <= RMS_TARGET_PCT else "no",
                ]
            )
    dist = m.get("disturbance", {})
    for axis in AXES:
        d = dist.get(axis)
        if d and d.get("peak_error_deg", 0) > 2 * d.get("pre_error_deg", 0):
            rec = d.get("recovery_time_s")
            rows.append([f"{axis} back within 2x its pre-step error within 0.5 s, for good",
                         "not recovered" if rec is None else f"{rec:.3f} s",
                         "yes" if rec is not None and rec <= 0.5 else "no"])  # fmt: skip
    sat = m.get("allocation", {}).get("saturation_count")
    if sat is not None:
        rows.append(["no allocation saturation", str(sat), "yes" if sat == 0 else "no"])
    pmin = m.get("pressures", {}).get("min_mpa")
    if pmin is not None:
        ok = pmin >= MIN_PRESSURE_TARGET_PA / 1e6
        rows.append(["no chamber below 0.5 MPa", f"{pmin:.3f} MPa", "yes" if ok else "no"])
    lg = m.get("log", {})
    if lg.get("truncated"):  # a short log meets a target only on the part it holds
        only = f"yes, on the first {lg.get('logged_s', 0.0):.3f} s only"
        rows = [[r[0], r[1], only if r[2] == "yes" else r[2]] for r in rows]
        rows.insert(0, ["the whole scenario logged", coverage_text(lg), "no"])
    return [["target", "value", "met"], *rows]


def coverage_text(lg: dict[str, Any]) -> str:
    """``7.000 of 60.000 s (11.7 %)``: how much of the scenario the log holds."""
    if lg.get("scenario_duration_s") is None:
        return f"{lg.get('logged_s', 0.0):.3f} s (scenario duration unknown)"
    return (f"{lg['logged_s']:.3f} of {lg['scenario_duration_s']:.3f} s "
            f"({lg['coverage_pct']:.1f} %)")  # fmt: skip


def short_log_note(lg: dict[str, Any]) -> str:
    """The report's warning for a log that does not hold the whole scenario."""
    how = ("the file was cut; read up to its last complete chunk" if lg.get("file_cut")
           else "the run was stopped or diverged")  # fmt: skip
    return (f"The log ends early ({how}): it holds {coverage_text(lg)} of the scenario; "
            "the metrics and targets cover that part only.")  # fmt: skip


def comparison(labels: list[str], ms: list[dict[str, Any]]) -> list[list[str]]:
    header = (
        ["run"]
        + [f"{a} RMS [deg]" for a in AXES]
        + [f"{a} max [deg]" for a in AXES]
        + ["saturations", "p min [MPa]", "chattering"]
    )
    rows = []
    for lab, m in zip(labels, ms, strict=True):
        rows.append(
            [lab]
            + [m.get(a, {}).get("rms_error_deg") for a in AXES]
            + [m.get(a, {}).get("max_error_deg") for a in AXES]
            + [
                m.get("allocation", {}).get("saturation_count"),
                m.get("pressures", {}).get("min_mpa"),
                m.get("effort", {}).get("chattering_index_mean"),
            ]
        )
    return _table(header, rows)


def margins_rows(results: list[dict[str, Any]]) -> list[list[str]]:
    """Header and rows of closed-loop margins (engine.margins.closed_loop_margins):
    controller, stable, worst channel's gain / phase / delay margin, disk margins."""
    rows = [["controller", "closed loop", "gain margin", "phase margin", "delay margin",
             "disk margin (GM / PM)"]]  # fmt: skip
    for r in results:
        w = r["worst_channel"]
        rows.append([
            r["controller"], "stable" if r["closed_loop_stable"] else "UNSTABLE",
            f"{w['gain_margin_db']:.1f} dB", f"{w['phase_margin_deg']:.1f} deg",
            f"{1e3 * w['delay_margin_s']:.2f} ms",
            f"{r['disk_margin']:.3f} ({r['disk_gain_margin_db']:.1f} dB / "
            f"{r['disk_phase_margin_deg']:.1f} deg)",
        ])  # fmt: skip
    return rows


def margins_table(results: list[dict[str, Any]]) -> list[str]:
    """:func:`margins_rows` as Markdown lines."""
    return markdown(margins_rows(results)).splitlines()


def margins_caption(results: list[dict[str, Any]]) -> str:
    """What the margins are of: the machine, period and loop latency."""
    r = results[0]
    pose = ", ".join(f"{v:g}" for v in r.get("pose_deg", ()))
    at = f" at pose ({pose}) deg" if pose else ""
    return (
        f"Closed-loop margins at the valve inputs (the scenario's machine and controller{at}, "
        f"T = {r['period_s'] * 1e3:g} ms, loop latency {r['latency_cycles']} cycle(s); "
        "worst valve channel, loop at a time; disk: all four at once; hvsc linearize)"
    )


def write_report(
    logs: list[RunLog], out: Path, margins: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Write metrics.json, report.md, report.html and plots; returns the metrics.

    ``margins`` (one run): the closed-loop margins of its scenario and
    controller (engine.margins.closed_loop_margins), a section of the report
    and ``closed_loop_margins`` in metrics.json."""
    out.mkdir(parents=True, exist_ok=True)
    ms = [compute_metrics(log) for log in logs]
    if margins and len(ms) == 1:
        ms[0]["closed_loop_margins"] = json_safe(margins)
    labels = [run_label(log, m) for log, m in zip(logs, ms, strict=True)]
    metrics: dict[str, Any] = (
        ms[0] if len(ms) == 1 else {"runs": dict(zip(labels, ms, strict=True))}
    )  # written first: on a full disk the numbers are what must survive
    write_text_atomic(out / "metrics.json", json.dumps(_clean(metrics), indent=2) + "\n")
    md = ["# Tracking-error report", ""]
    body = ["<h1>Tracking-error report</h1>"]
    failed: list[WriteError] = []  # plots a full disk kept out: the report says which
    if len(logs) > 1:
        cmp = comparison(labels, ms)
        try:
            overlays = overlay(logs, labels, out)
        except WriteError as exc:
            overlays = []
            failed.append(exc)
        md += ["## Comparison", "", markdown(cmp), ""] + [
            f"![{p.stem}]({p.name})" for p in overlays
        ]
        md += [""]
        body += ["<h2>Comparison</h2>", html_table(cmp)] + [img(p) for p in overlays]
    for k, (log, m, lab) in enumerate(zip(logs, ms, labels, strict=True)):
        prefix = f"run{k + 1}_" if len(logs) > 1 else ""
        plots = plot_run(log, out, m, prefix, failed)
        run = log.metadata.get("run", {})
        head = f"## Run: {lab}"
        facts = (
            f"{m['log']['cycles']} cycles, {m['log']['duration_s']:.3f} s, "
            f"software {run.get('software_version', '?')}"
        )
        md += [head, "", f"log `{log.path}`, {facts}", ""]
        body += [
            f"<h2>{html.escape(head[3:])}</h2>",
            f"<p>log <code>{html.escape(str(log.path))}</code>, {html.escape(facts)}</p>",
        ]
        if m["log"].get("truncated"):
            note = short_log_note(m["log"])
            md += [f"> {note}", ""]
            body.append(f"<p><b>{note}</b></p>")
        tg = targets(m)
        md += ["### Targets", "", markdown(tg), ""]
        body += ["<h3>Targets</h3>", html_table(tg)]
        for title, table in sections(m) + hil_sections(log):
            md += [f"### {title}", "", markdown(table), ""]
            body += [f"<h3>{html.escape(title)}</h3>", html_table(table)]
        if m.get("closed_loop_margins"):
            mt, cap = margins_rows(margins or []), margins_caption(margins or [])
            md += ["### Stability margins", "", cap, "", markdown(mt), ""]
            body += ["<h3>Stability margins</h3>", f"<p>{html.escape(cap)}</p>", html_table(mt)]
        md += [f"![{p.stem}]({p.name})" for p in plots] + [""]
        body += [img(p) for p in plots]
    if failed:
        note = missing_plots_note(failed)
        md += [f"> {note}", ""]
        body.append(f"<p><b>{html.escape(note)}</b></p>")
    write_text_atomic(out / "report.md", "\n".join(md))
    write_text_atomic(out / "report.html", html_page("hvsc report", body))
    if failed:  # the report is complete without them; the run's outputs are not
        raise WriteError(f"{failed[0]}; report.md and report.html written without "
                         f"{len(failed)} plot(s)", failed[0].path)  # fmt: skip
    return metrics


def missing_plots_note(failed: list[WriteError]) -> str:
    """The report's line on plots that could not be written (a full disk)."""
    names = ", ".join(e.path.name if e.path is not None else str(e) for e in failed)
    why = str(failed[0]).rpartition("(")[2].rstrip(")") or "not written"
    return f"Plots missing ({why}): {names}"


STYLE = (
    "body{font-family:sans-serif;max-width:1000px;margin:auto}table{border-collapse:"
    "collapse;margin:8px 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
    "img{max-width:100%}figure{margin:12px 0}figcaption{font-size:80%;color:#555}"
    "code{background:#f3f3f3;padding:1px 4px}"
)


def html_page(title: str, body: list[str]) -> str:
    """One self-contained HTML page (images are embedded by :func:`img`)."""
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>\n"
    )


def json_safe(v: Any) -> Any:
    """``v`` with every non-finite float as None (JSON has no NaN)."""
    return _clean(v)


def _clean(v: Any) -> Any:
    """JSON has no NaN: write null for non-finite numbers."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v
