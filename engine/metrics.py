"""Tracking-error and effort metrics, recomputed from a run log alone.

Definitions (per axis unless stated):

* RMS, max |e|, IAE = int |e| dt, ITAE = int t |e| dt of e = q - q_d (true q),
  q_d the reference the controller was given (the log's /platform/reference:
  the governed one where the reference governor slowed it, see ``governor``);
* reference governor: the smallest time scale, how long it was below 1,
  and how far the governed reference's time fell behind the run's;
* steps (reference kind "steps"): overshoot beyond the target in % of the
  step, settling time into a 2 % band (from the step's start), and the
  steady-state error as the mean error over the last 20 % of the hold;
* disturbance rejection (torque step at t_d): peak |e| after t_d; the
  recovery time after which |e| stays within 2 e_pre to the end of the run
  (e_pre the largest |e| in the second before t_d), "not recovered" (None)
  unless it does so for at least 0.5 s; the residual offset (mean error of
  the last second minus that of the second before the step);
* control effort: valve command RMS; hydraulic supply power p_S Q_S from
  the logged spool and pressures through the nominal valve law, p_S the
  supply of each cycle (a ``[supply]`` change included);
* chattering index: valve activity above 20 Hz, the mean power of the
  valve command there (integral of its Welch PSD, 1024-sample segments,
  above CHATTER_HZ), per leg and averaged; its noise floor is what the
  pressure and position noise alone put through the force loop, about 5e-7
  on the default run (a commanded 20 Hz sine of amplitude a adds a^2 / 2);
* chamber pressures min/max, internal preload lambda, allocation
  saturation count, structure-mode changes, controller cycle times;
* safety: how far the platform went beyond its workspace (deg, per axis and
  worst), the smallest piston distance to an end stop (mm), and ``safe``:
  within the workspace + 0.5 deg, off the end stops, every chamber within
  [0.5 MPa, relief) (a failed leg's, after its fault: above cavitation).

A change a live client made (``/live/events``, hvsc.live) and the run took
counts as the scenario's would: a drive fault as a fault of that leg from
its time (its chambers judged as a failed leg's), the first torque step as
the disturbance (when the scenario has none).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from scipy.signal import welch

from engine.mcap_log import RunLog
from engine.scenario import SupplyConfig
from plant.config import ConfigError, build
from plant.hydraulics import CylinderParams, signed_sqrt

AXES = ("psi", "theta", "phi")
CHATTER_HZ = 20.0
MIN_PRESSURE_TARGET_PA = 0.5e6
CAVITATION_MARGIN = 2.0
"""A failed leg's chambers must stay above this multiple of the vapour pressure."""
WORKSPACE_TOLERANCE_DEG = 0.5
RECOVERY_BAND = 2.0
RECOVERY_HOLD_S = 0.5


def scenario_of(log: RunLog) -> dict[str, Any]:
    meta = log.metadata.get("scenario", {})
    try:
        return dict(json.loads(meta["json"]))
    except (KeyError, ValueError):
        return {}


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    return float(np.trapezoid(y, t)) if len(t) > 1 else 0.0


def compute_metrics(log: RunLog) -> dict[str, Any]:
    sc = scenario_of(log)
    t = log.field("/platform/state", "t")
    q = log.field("/platform/state", "q")
    qd = log.field("/platform/reference", "q_d")
    n = min(len(t), len(qd))
    t, q, qd = t[:n], q[:n], qd[:n]
    e = q - qd
    out: dict[str, Any] = {
        "controller": log.metadata.get("run", {}).get("controller", "?"),
        "log": {
            "path": str(log.path), "cycles": int(n),
            "duration_s": float(t[-1] - t[0]) if n else 0.0,
            **_coverage(t, sc.get("duration_s"), log.truncated),
            "messages": log.message_count, "notes": log.notes,
        },
    }  # fmt: skip
    if n == 0:
        return out
    ref = sc.get("reference", {})
    amp = _amplitudes_deg(ref, qd)
    for i, axis in enumerate(AXES):
        ea = np.abs(e[:, i])
        rms = float(np.sqrt(np.mean(e[:, i] ** 2)))
        out[axis] = {
            "rms_error_deg": float(np.degrees(rms)),
            "max_error_deg": float(np.degrees(ea.max())),
            "iae_deg_s": float(np.degrees(_trapz(ea, t))),
            "itae_deg_s2": float(np.degrees(_trapz((t - t[0]) * ea, t))),
            "amplitude_deg": amp[i],
            "rms_error_pct_of_amplitude": (
                float(100 * np.degrees(rms) / amp[i]) if amp[i] > 0 else None
            ),
        }
    if ref.get("kind") == "steps":
        out["steps"] = _step_metrics(t, q, ref)
    live = live_events(log)
    taken = [ev for ev in live if "refused" not in ev["detail"]]
    dist = sc.get("disturbance", {})
    steps = [ev["t_s"] for ev in taken if ev["kind"] == "torque_step"
             and any(abs(v) > 0 for v in ev["detail"].get("tau_nm", []))]  # fmt: skip
    if any(abs(v) > 0 for v in dist.get("torque_step_nm", [])):
        out["disturbance"] = _disturbance_metrics(t, e, float(dist["torque_step_time_s"]))
    elif steps:
        out["disturbance"] = {**_disturbance_metrics(t, e, steps[0]), "source": "live"}
    faults = _faults(sc, taken)
    out["governor"] = _governor(log, t)
    out["effort"] = _effort(log, sc, t)
    out["pressures"] = _pressures(log)
    out["allocation"] = _allocation(log)
    out["timing"] = _timing(log)
    out["safety"] = _safety(log, sc, q, out["pressures"], faults)
    if faults:
        out["fault"] = faults[0]
        if len(faults) > 1:
            out["faults"] = faults
    if live:
        out["live_events"] = live
    return out


def live_events(log: RunLog) -> list[dict[str, Any]]:
    """The live changes logged on /live/events (hvsc.live), detail decoded."""
    live = log.channels.get("/live/events", {})
    return [
        {"t_s": float(t), "kind": str(k), "detail": json.loads(str(d)), "source": str(s)}
        for t, k, d, s in zip(live.get("t", []), live.get("kind", []), live.get("detail", []),
                              live.get("source", []), strict=True)
    ]  # fmt: skip


def _faults(sc: dict[str, Any], taken: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The run's drive faults in time order (see :func:`_fault`): the
    scenario's, and each live ``drive_fault`` the run took (``source``)."""
    out = []
    if sc.get("fault", {}).get("leg"):
        out.append({**_fault(sc["fault"]), "source": "scenario"})
    hold = bool(sc.get("fault", {}).get("load_holding", False))  # the drives' build
    for ev in taken:
        d = ev["detail"]
        if ev["kind"] == "drive_fault" and d.get("leg") in (1, 2, 3, 4):
            live = {"leg": d["leg"], "time_s": ev["t_s"], "valve": d.get("fail_safe", "default"),
                    "load_holding": hold}  # fmt: skip
            out.append({**_fault(live), "source": "live"})
    return sorted((f for f in out if f.get("leg")), key=lambda f: float(f["time_s"]))


def _governor(log: RunLog, t: np.ndarray) -> dict[str, Any]:
    """The reference governor's time scale s (controller.governor) as logged."""
    ref = log.channels.get("/platform/reference", {})
    if "time_scale" not in ref or "t_ref" not in ref:
        return {}
    s, t_ref = ref["time_scale"][: len(t)], ref["t_ref"][: len(t)]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return {
        "min_scale": float(s.min()),
        "time_governed_s": float(np.count_nonzero(s < 1.0) * dt),
        "reference_lag_s": float(t[-1] - t_ref[-1]),
        "tracking_measured_against": "governed reference" if s.min() < 1.0 else "reference",
    }


def _coverage(t: np.ndarray, scenario_s: Any, file_cut: bool) -> dict[str, Any]:
    """How much of the scenario the log holds. ``truncated`` is true when the
    log ends before the scenario does (a run stopped by a signal or a
    diverged plant, whose log was finished cleanly) or the file itself was
    cut (``file_cut``: read up to its last complete chunk; after
    ``--recover`` the file is whole again but still short)."""
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    logged = float(t[-1] - t[0]) + dt if len(t) else 0.0
    if not isinstance(scenario_s, int | float) or scenario_s <= 0:
        return {"truncated": file_cut, "file_cut": file_cut, "scenario_duration_s": None,
                "logged_s": logged, "coverage_pct": None}  # fmt: skip
    complete = logged >= float(scenario_s) - 0.5 * dt
    return {
        "truncated": file_cut or not complete, "file_cut": file_cut,
        "scenario_duration_s": float(scenario_s), "logged_s": logged,
        "coverage_pct": min(100.0, 100.0 * logged / float(scenario_s)),
    }  # fmt: skip


def _fault(fault: dict[str, Any]) -> dict[str, Any]:
    """The run's drive fault as it happened: leg, time, fail-safe, axes it left free."""
    from engine.scenario import FaultConfig

    try:
        f = build(FaultConfig, fault, "log metadata")
    except ConfigError:
        return {}
    return {"leg": f.leg, "time_s": f.time_s, "fail_safe": f.fail_safe(),
            "load_holding": f.fail_safe() == "block" and f.load_holding,
            "uncontrollable_axes": list(f.uncontrollable_axes())}  # fmt: skip


def _amplitudes_deg(ref: dict[str, Any], qd: np.ndarray) -> list[float]:
    if ref.get("kind") == "sine":
        return [float(a) for a in ref.get("amplitude_deg", [0, 0, 0])]
    if ref.get("kind") == "multisine":
        return [float(sum(c["amplitude_deg"][i] for c in ref["components"])) for i in range(3)]
    return [float(np.degrees(0.5 * np.ptp(qd[:, i]))) for i in range(3)]


def _step_metrics(t: np.ndarray, q: np.ndarray, ref: dict[str, Any]) -> list[dict[str, Any]]:
    steps = sorted(ref.get("steps", []), key=lambda s: s["time_s"])
    prev = np.radians(ref.get("offset_deg", [0.0, 0.0, 0.0]))
    out = []
    for j, st in enumerate(steps):
        target = np.radians(st["target_deg"])
        t0 = float(st["time_s"])
        t1 = float(steps[j + 1]["time_s"]) if j + 1 < len(steps) else float(t[-1])
        win = (t >= t0) & (t <= t1)
        if win.sum() < 2:
            break
        tw, qw = t[win], q[win]
        row: dict[str, Any] = {"time_s": t0, "axes": {}}
        for i, axis in enumerate(AXES):
            delta = target[i] - prev[i]
            if abs(delta) < 1e-9:
                continue
            dev = qw[:, i] - target[i]
            over = float(max(0.0, np.max(dev * np.sign(delta))) / abs(delta) * 100)
            outside = np.flatnonzero(np.abs(dev) > 0.02 * abs(delta))
            settled = outside.size == 0 or outside[-1] < len(tw) - 1
            settle = float(tw[outside[-1] + 1] - t0) if outside.size and settled else 0.0
            tail = tw >= tw[0] + 0.8 * (tw[-1] - tw[0])
            row["axes"][axis] = {
                "step_deg": float(np.degrees(delta)),
                "overshoot_pct": over,
                "settling_time_s": settle if settled else None,
                "steady_state_error_deg": float(np.degrees(dev[tail].mean())),
            }
        prev = target
        out.append(row)
    return out


def _disturbance_metrics(t: np.ndarray, e: np.ndarray, t_d: float) -> dict[str, Any]:
    """Rejection of the torque step at t_d, per axis (see the module docstring).

    Recovered only if |e| comes back within RECOVERY_BAND x its largest
    value of the second before the step *and stays there to the end*, with
    at least RECOVERY_HOLD_S of run left to show it; otherwise "not
    recovered". The residual offset is the mean error over the last second
    minus the mean error of the second before the step.
    """
    res: dict[str, Any] = {"time_s": t_d, "band_x_pre_error": RECOVERY_BAND}
    pre = (t >= t_d - 1.0) & (t < t_d)
    post = t >= t_d
    if not post.any():
        return res
    tail = t >= max(t_d, t[-1] - 1.0)
    for i, axis in enumerate(AXES):
        ea = np.abs(e[:, i])
        e_pre = float(ea[pre].max()) if pre.any() else 0.0
        tp, ep = t[post], ea[post]
        band = RECOVERY_BAND * e_pre
        above = np.flatnonzero(ep > band)
        if not above.size:
            rec: float | None = 0.0
        else:
            k = above[-1] + 1
            rec = float(tp[k] - t_d) if k < len(tp) and tp[-1] - tp[k] >= RECOVERY_HOLD_S else None
        offset = float(e[tail, i].mean() - (e[pre, i].mean() if pre.any() else 0.0))
        res[axis] = {
            "peak_error_deg": float(np.degrees(ep.max())),
            "pre_error_deg": float(np.degrees(e_pre)),
            "recovered": rec is not None,
            "recovery_time_s": rec,
            "residual_offset_deg": float(np.degrees(offset)),
        }
    return res


def paired_offset_deg(t: np.ndarray, e_step: np.ndarray, e_free: np.ndarray) -> list[float]:
    """Offset a disturbance leaves, per axis (deg): the mean over the last
    second of the error difference between a run with the step and the same
    run without it (``e_*`` (N, 3), rad, on the same sample times ``t``).
    The periodic error, the same in both, cancels instead of leaking into
    the window mean."""
    tail = t >= t[-1] - 1.0
    return [float(np.degrees(np.mean(e_step[tail, i] - e_free[tail, i]))) for i in range(3)]


_signed_sqrt = np.vectorize(signed_sqrt, otypes=[np.float64])


def _logged_cylinder(sc: dict[str, Any]) -> CylinderParams:
    """The machine's cylinder as the log's scenario metadata records it
    (defaults for a log that does not say)."""
    try:
        return build(CylinderParams, sc.get("plant", {}).get("cylinder", {}), "log metadata")
    except ConfigError:
        return CylinderParams()


def _logged_supply_pa(sc: dict[str, Any], t: np.ndarray, nominal_pa: float) -> np.ndarray:
    """The supply pressure (Pa) at each row's time: the scenario's
    ``[supply]`` change as the loops set it, at each cycle's sample time."""
    try:
        supply = build(SupplyConfig, sc.get("supply", {}), "log metadata")
    except ConfigError:
        supply = SupplyConfig()
    if not supply.pressure_pa:
        return np.full(len(t), nominal_pa)
    return np.array([supply.pressure_at(float(tk), nominal_pa) for tk in t])


def _effort(log: RunLog, sc: dict[str, Any], t: np.ndarray) -> dict[str, Any]:
    cyl = _logged_cylinder(sc)
    kv, p_cr = cyl.valve_coefficient, cyl.laminar_drop_pa
    ps = _logged_supply_pa(sc, t, cyl.supply_pressure_pa)
    period = float(sc.get("period_s", np.median(np.diff(t)) if len(t) > 1 else 1e-3))
    res: dict[str, Any] = {"legs": {}}
    power = np.zeros(len(t))
    chatter = []
    for i in range(1, 5):
        c = log.channels.get(f"/cylinder/{i}", {})
        if not c:
            continue
        u = c["command"][: len(t)]
        y = c["spool"][: len(t)]
        pa, pb = c["p_A"][: len(t)], c["p_B"][: len(t)]
        # The supply land's flow (valve_flows: Q_A for y >= 0, -Q_B for y < 0).
        p_s = ps[: len(y)]
        q_supply = np.where(
            y >= 0, kv * y * _signed_sqrt(p_s - pa, p_cr), -kv * y * _signed_sqrt(p_s - pb, p_cr)
        )
        power[: len(u)] += p_s * np.maximum(q_supply, 0.0)
        if len(u) >= 256:
            f, pxx = welch(u, fs=1.0 / period, nperseg=min(1024, len(u)))
            hf = float(np.trapezoid(pxx[f >= CHATTER_HZ], f[f >= CHATTER_HZ]))
        else:
            hf = float("nan")
        chatter.append(hf)
        res["legs"][str(i)] = {
            "command_rms": float(np.sqrt(np.mean(u**2))),
            "chattering_index": hf,
        }
    res["hydraulic_power_mean_kw"] = float(power.mean() / 1e3)
    res["hydraulic_power_peak_kw"] = float(power.max() / 1e3)
    finite = [c for c in chatter if np.isfinite(c)]
    res["chattering_index_mean"] = float(np.mean(finite)) if finite else float("nan")
    res["command_rms_mean"] = float(
        np.mean([v["command_rms"] for v in res["legs"].values()]) if res["legs"] else 0.0
    )
    return res


def _pressures(log: RunLog) -> dict[str, Any]:
    res: dict[str, Any] = {"legs": {}}
    lo, hi = np.inf, -np.inf
    below = 0
    for i in range(1, 5):
        c = log.channels.get(f"/cylinder/{i}", {})
        if not c:
            continue
        pa, pb = c["p_A"], c["p_B"]
        lo = min(lo, pa.min(), pb.min())
        hi = max(hi, pa.max(), pb.max())
        below += int(np.sum((pa < MIN_PRESSURE_TARGET_PA) | (pb < MIN_PRESSURE_TARGET_PA)))
        res["legs"][str(i)] = {
            "p_A_min_mpa": float(pa.min() / 1e6), "p_A_max_mpa": float(pa.max() / 1e6),
            "p_B_min_mpa": float(pb.min() / 1e6), "p_B_max_mpa": float(pb.max() / 1e6),
        }  # fmt: skip
    res["min_mpa"] = float(lo / 1e6)
    res["max_mpa"] = float(hi / 1e6)
    res["cycles_below_0.5_mpa"] = below
    return res


def _allocation(log: RunLog) -> dict[str, Any]:
    a = log.channels.get("/allocation/forces", {})
    s = log.channels.get("/controller/sliding_surface", {})
    if not a:
        return {}
    lam = a["lambda"]
    mode = s.get("mode", np.zeros(len(lam)))
    changes = np.flatnonzero(np.diff(mode) != 0)
    t = a["t"]
    return {
        "saturation_count": int(np.sum(a["saturated"])),
        "preload_mean_n": float(lam.mean()),
        "preload_min_n": float(lam.min()),
        "preload_max_n": float(lam.max()),
        "mode_changes": [
            {"time_s": float(t[k + 1]), "mode": int(mode[k + 1])} for k in changes[:20]
        ],
        "fk_residual_max_m": float(s["fk_residual"].max()) if "fk_residual" in s else None,
        "force_loop": _force_loop(a),
    }


def _force_loop(a: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Measured minus desired leg force per leg, mean and RMS, kN (the inner loop's offset)."""
    err = (a["f_measured"] - a["f_desired"]) / 1e3
    return {
        str(i + 1): {
            "mean_error_kn": float(err[:, i].mean()),
            "rms_error_kn": float(np.sqrt(np.mean(err[:, i] ** 2))),
        }
        for i in range(err.shape[1])
    }


def _safety(
    log: RunLog, sc: dict[str, Any], q: np.ndarray, pressures: dict[str, Any],
    faults: list[dict[str, Any]],
) -> dict[str, Any]:  # fmt: skip
    from plant.workspace import Workspace

    try:
        ws = build(Workspace, sc.get("plant", {}).get("workspace", {}), "log metadata")
    except ConfigError:
        ws = Workspace()
    cyl = _logged_cylinder(sc)
    qdeg = np.degrees(q)
    res: dict[str, Any] = {}
    for i, axis in enumerate(AXES):
        lo, hi = ws.bounds_deg(axis)
        res[f"{axis}_beyond_workspace_deg"] = float(
            max(qdeg[:, i].max() - hi, lo - qdeg[:, i].min())
        )
    worst = max(res.values())
    positions = [log.channels[f"/cylinder/{i}"]["position"] for i in range(1, 5)
                 if f"/cylinder/{i}" in log.channels]  # fmt: skip
    margin = (
        float((cyl.stroke_m / 2 - max(np.abs(p).max() for p in positions)) * 1e3)
        if positions else float("nan")
    )  # fmt: skip
    res["beyond_workspace_deg"] = worst
    res["end_stop_margin_mm"] = margin
    active, failed = _chamber_minima(log, faults)
    res["active_chamber_min_mpa"] = active
    res["failed_leg_chamber_min_mpa"] = failed
    relief_mpa = cyl.relief_pressure_pa / 1e6
    res["safe"] = bool(
        worst <= WORKSPACE_TOLERANCE_DEG
        and margin > 0.0
        and active >= MIN_PRESSURE_TARGET_PA / 1e6
        and (
            not math.isfinite(failed) or failed >= CAVITATION_MARGIN * cyl.vapour_pressure_pa / 1e6
        )
        and pressures["max_mpa"] < relief_mpa
    )
    return res


def _chamber_minima(log: RunLog, faults: list[dict[str, Any]]) -> tuple[float, float]:
    """Lowest chamber pressure (MPa) of the legs in service, and of the failed
    legs after their faults (NaN without a fault; ``faults`` as
    :func:`_faults`). A failed leg is exempt from the 0.5 MPa margin:
    floating, its chambers are open to the tank by design; it must still
    not cavitate."""
    failed_at: dict[int, float] = {}
    for f in faults:  # (in time order: a leg's first fault)
        failed_at.setdefault(int(f["leg"]), float(f["time_s"]))
    active, failed = math.inf, math.nan
    for i in range(1, 5):
        c = log.channels.get(f"/cylinder/{i}", {})
        if not c:
            continue
        p = np.minimum(c["p_A"], c["p_B"]) / 1e6
        if i in failed_at:
            after = c["t"] >= failed_at[i] - 1e-12
        else:
            after = np.zeros(len(p), dtype=bool)
        if (~after).any():
            active = min(active, float(p[~after].min()))
        if after.any():
            low = float(p[after].min())
            failed = low if math.isnan(failed) else min(failed, low)
    return active, failed


def _timing(log: RunLog) -> dict[str, Any]:
    s = log.channels.get("/controller/sliding_surface", {})
    if "cycle_time_us" not in s:
        return {}
    c = s["cycle_time_us"]
    return {
        "cycle_time_median_us": float(np.median(c)),
        "cycle_time_p99_us": float(np.percentile(c, 99)),
        "cycle_time_max_us": float(c.max()),
    }
