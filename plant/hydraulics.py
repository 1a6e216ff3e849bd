"""Valve-controlled asymmetric cylinder (docs/model.md §4).

Parameters are a frozen dataclass; the formulas are small numba kernels the
assembled plant calls per leg. Pressures are absolute, in Pa; flows in
m^3/s; positions in m (piston position x = l - l_home, zero at mid-stroke).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from numba import njit

from plant.config import ParameterError, require_non_negative, require_positive
from plant.ranges import Range, check_ranges

_L_PER_MIN = 1e-3 / 60.0


@dataclass(frozen=True)
class CylinderParams:
    """One servo-valve-controlled cylinder; defaults from docs/model.md §4."""

    bore_m: float = 0.063
    rod_m: float = 0.036
    stroke_m: float = 0.100
    """Full stroke; the piston moves +-stroke/2 about home (mid-stroke)."""
    dead_volume_m3: float = 0.25e-3
    """Per chamber, including hose, at the chamber's end of stroke."""
    bulk_modulus_pa: float = 1.2e9
    """Effective bulk modulus of the oil (without entrained air)."""
    air_fraction: float = 0.0
    """Entrained air volume fraction at atmospheric pressure; 0 = constant bulk modulus."""
    supply_pressure_pa: float = 21e6
    tank_pressure_pa: float = 0.3e6
    relief_pressure_pa: float = 23e6
    vapour_pressure_pa: float = 1e4
    """Absolute pressure at which the oil cavitates: a chamber whose oil no longer
    fills it holds a vapour void at this pressure (docs/model.md §4)."""
    rated_flow_l_per_min: float = 40.0
    rated_drop_pa: float = 7e6
    """Total valve pressure drop at rated flow (half per land)."""
    laminar_drop_pa: float = 2e5
    """Width p_cr of the smooth laminar region of the orifice law near dp = 0."""
    spool_frequency_hz: float = 120.0
    spool_damping: float = 0.7
    leakage_m3_per_s_pa: float = 1e-12
    """Internal (cross-piston) leakage coefficient C_in."""
    null_leakage_l_per_min: float = 0.0
    """The servo valve's internal leakage at null: the total flow from P to T
    with the spool centred and the control ports blocked, at a supply-to-tank
    drop of ``rated_drop_pa`` (servo valves: a few tenths of L/min). Every
    land leaks as an orifice of the same fixed opening (the radial clearance
    of a critically lapped spool), so a centred valve pulls its chambers
    towards (p_S + p_T) / 2; 0 = an ideal land (docs/model.md §4)."""
    check_cracking_pa: float = 0.3e6
    """Cracking pressure of the load-holding (pilot-operated check) valves in
    both lines, when they are closed (plant input ``hold``): oil flows into a
    held chamber only while the valve side beats the chamber by this much,
    never out of it (:func:`held_valve_flows`, docs/model.md §4)."""
    check_lines_vented: bool = False
    """The block that closes the load-holding valves also vents the servo
    valve's lines to tank (a dump valve, as a fail-safe manifold has), so a
    closed check sees tank pressure behind it and stays shut: nothing enters
    or leaves a held chamber through the valve, however much it leaks. False:
    the lines dead-head at the leaking valve's pressure, about (p_S + p_T) / 2,
    and feed any held chamber below that less the cracking pressure."""
    viscous_n_s_per_m: float = 3000.0
    coulomb_n: float = 300.0
    stribeck_peak_n: float = 500.0
    """Extra breakaway force above Coulomb at zero velocity (static = Coulomb + this)."""
    stribeck_velocity_m_per_s: float = 5e-3
    friction_smoothing_m_per_s: float = 1e-3
    """Velocity scale of the tanh that smooths the sign of the Coulomb term."""
    end_stop_stiffness_n_per_m: float = 1e9
    end_stop_damping_n_s_per_m: float = 2e6

    RANGES: ClassVar[dict[str, Range]] = {
        "bore_m": Range(0.005, 1.0, "m", "industrial cylinder bores"),
        "rod_m": Range(0.002, 0.9, "m", "industrial rod diameters"),
        "stroke_m": Range(0.005, 5.0, "m", "industrial strokes"),
        "dead_volume_m3": Range(1e-8, 1.0, "m^3", "hoses and ports"),
        "bulk_modulus_pa": Range(1e8, 3e9, "Pa", "mineral oil with air to water-glycol"),
        "air_fraction": Range(0.0, 0.49, "", "entrained air volume fraction"),
        "supply_pressure_pa": Range(1e6, 70e6, "Pa", "servo hydraulics runs at 1-70 MPa"),
        "tank_pressure_pa": Range(1e4, 2e6, "Pa", "return line pressure"),
        "relief_pressure_pa": Range(1.1e6, 80e6, "Pa", "relief above supply"),
        "vapour_pressure_pa": Range(0.0, 1e5, "Pa", "absolute vapour pressure of oil"),
        "rated_flow_l_per_min": Range(
            0.1, 5000.0, "L/min", "servo valves from micro to main stage"
        ),
        "rated_drop_pa": Range(1e5, 35e6, "Pa", "catalogue rating drops"),
        "laminar_drop_pa": Range(1e2, 5e6, "Pa", "smoothing width of the orifice law"),
        "spool_frequency_hz": Range(1.0, 1000.0, "Hz", "servo and proportional valve bandwidths"),
        "spool_damping": Range(0.05, 5.0, "", "valve spool damping ratios"),
        "leakage_m3_per_s_pa": Range(0.0, 1e-9, "m^3/(s Pa)", "cross-piston leakage"),
        "null_leakage_l_per_min": Range(
            0.0, 50.0, "L/min", "servo-valve null leakage, below a tenth of rated flow"
        ),
        "check_cracking_pa": Range(
            0.05e6, 1e6, "Pa", "cracking pressures of pilot-operated check valves"
        ),
        "viscous_n_s_per_m": Range(0.0, 1e7, "N s/m", "seal and load damping"),
        "coulomb_n": Range(0.0, 1e5, "N", "seal friction"),
        "stribeck_peak_n": Range(0.0, 1e5, "N", "breakaway above Coulomb"),
        "stribeck_velocity_m_per_s": Range(1e-5, 1.0, "m/s", "Stribeck velocities"),
        "friction_smoothing_m_per_s": Range(1e-6, 0.1, "m/s", "smoothing of the Coulomb sign"),
        "end_stop_stiffness_n_per_m": Range(
            1e5, 1e12, "N/m", "end stops; the plant step must resolve them"
        ),
        "end_stop_damping_n_s_per_m": Range(0.0, 1e9, "N s/m", "end-stop damping"),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        for name in (
            "bore_m", "rod_m", "stroke_m", "dead_volume_m3", "bulk_modulus_pa",
            "supply_pressure_pa", "tank_pressure_pa", "relief_pressure_pa",
            "vapour_pressure_pa", "rated_flow_l_per_min", "rated_drop_pa", "laminar_drop_pa",
            "spool_frequency_hz", "spool_damping", "stribeck_velocity_m_per_s",
            "friction_smoothing_m_per_s", "end_stop_stiffness_n_per_m", "check_cracking_pa",
        ):  # fmt: skip
            require_positive(name, getattr(self, name))
        for name in (
            "air_fraction", "leakage_m3_per_s_pa", "null_leakage_l_per_min",
            "viscous_n_s_per_m", "coulomb_n",
            "stribeck_peak_n", "end_stop_damping_n_s_per_m",
        ):  # fmt: skip
            require_non_negative(name, getattr(self, name))
        if self.rod_m >= self.bore_m:
            raise ParameterError("rod_m", f"rod ({self.rod_m} m) must be thinner than the bore")
        if not self.vapour_pressure_pa < self.tank_pressure_pa:
            raise ParameterError("tank_pressure_pa", "must exceed the vapour pressure")
        if not self.tank_pressure_pa < self.supply_pressure_pa:
            raise ParameterError("supply_pressure_pa", "must exceed the tank pressure")
        if not self.supply_pressure_pa < self.relief_pressure_pa:
            raise ParameterError("relief_pressure_pa", "must exceed the supply pressure")
        if self.air_fraction >= 0.5:
            raise ParameterError("air_fraction", "must be a small fraction (< 0.5)")
        if self.null_leakage_l_per_min > 0.1 * self.rated_flow_l_per_min:
            raise ParameterError(
                "null_leakage_l_per_min",
                f"{self.null_leakage_l_per_min} L/min is more than a tenth of the rated flow "
                f"({self.rated_flow_l_per_min} L/min): that is an underlapped valve, not leakage",
            )

    @property
    def area_a_m2(self) -> float:
        """Piston-side area A_A."""
        return math.pi / 4.0 * self.bore_m**2

    @property
    def area_b_m2(self) -> float:
        """Rod-side (annulus) area A_B."""
        return math.pi / 4.0 * (self.bore_m**2 - self.rod_m**2)

    @property
    def volume_a0_m3(self) -> float:
        """V_A at home (mid-stroke): dead volume plus half a stroke."""
        return self.dead_volume_m3 + self.area_a_m2 * self.stroke_m / 2.0

    @property
    def volume_b0_m3(self) -> float:
        return self.dead_volume_m3 + self.area_b_m2 * self.stroke_m / 2.0

    @property
    def valve_coefficient(self) -> float:
        """K_v = Q_N / sqrt(dp_N / 2), m^3/(s sqrt(Pa))."""
        return self.rated_flow_l_per_min * _L_PER_MIN / math.sqrt(self.rated_drop_pa / 2.0)

    @property
    def null_leak_opening(self) -> float:
        """The fixed opening y_0 (normalised) through which every land leaks.

        At null with the ports blocked, both paths P->A->T and P->B->T are two
        equal lands in series, each dropping half of dp_N = ``rated_drop_pa``:
        Q_null = 2 K_v y_0 sq(dp_N / 2) (:func:`land_flows`).
        """
        q = self.null_leakage_l_per_min * _L_PER_MIN
        return q / (
            2.0
            * self.valve_coefficient
            * signed_sqrt(self.rated_drop_pa / 2.0, self.laminar_drop_pa)
        )

    def stiffness_n_per_m(self, x_m: float = 0.0) -> float:
        """Hydraulic stiffness k = beta (A_A^2/V_A + A_B^2/V_B) at piston position x."""
        va = self.volume_a0_m3 + self.area_a_m2 * x_m
        vb = self.volume_b0_m3 - self.area_b_m2 * x_m
        return self.bulk_modulus_pa * (self.area_a_m2**2 / va + self.area_b_m2**2 / vb)

    def force_limits_n(self) -> tuple[float, float]:
        """Achievable static force range [f_min, f_max] from p_S, p_T and the areas."""
        ps, pt = self.supply_pressure_pa, self.tank_pressure_pa
        return pt * self.area_a_m2 - ps * self.area_b_m2, ps * self.area_a_m2 - pt * self.area_b_m2

    def holding_pressures_pa(self, force_n: float) -> tuple[float, float]:
        """Chamber pressures of a cylinder at rest producing ``force_n``.

        At rest the valve's lands pass only the internal leakage; a
        critically lapped valve passes equal flows through both lands only
        with equal drops across them, p_S - p_A = p_B - p_T (y > 0) or
        p_A - p_T = p_S - p_B (y < 0), i.e. p_A + p_B = p_S + p_T in both
        cases. With p_A A_A - p_B A_B = f this fixes both pressures (and it
        is the limit of the leaking case as C_in -> 0).
        """
        aa, ab = self.area_a_m2, self.area_b_m2
        total = self.supply_pressure_pa + self.tank_pressure_pa
        pa = (force_n + total * ab) / (aa + ab)
        return pa, total - pa

    def holding_point(self, force_n: float) -> tuple[float, float, float]:
        """(p_A Pa, p_B Pa, spool y) of a cylinder at rest producing ``force_n``.

        Without null leakage: :meth:`holding_pressures_pa` and
        :meth:`holding_spool`. With it, the leaking lands pull both chambers
        towards (p_S + p_T) / 2, and the holding spool solves Q_A(y, p_A, p_B)
        = Q_B(y, p_A, p_B) = C_in (p_A - p_B) with p_A A_A - p_B A_B = f:
        each port's balance is linear in y on either side of null (the spool
        it needs, :meth:`_port_spool`), and the spool port A needs grows with
        p_A while port B's shrinks, so one root in p_A (Brent's method).
        """
        pa, pb = self.holding_pressures_pa(force_n)
        y = self.holding_spool(pa, pb)
        if self.null_leak_opening <= 0.0:
            return pa, pb, y
        from scipy.optimize import brentq

        aa, ab, ps, pt = (
            self.area_a_m2,
            self.area_b_m2,
            self.supply_pressure_pa,
            self.tank_pressure_pa,
        )
        cin = self.leakage_m3_per_s_pa

        def pb_of(p_a: float) -> float:
            return (p_a * aa - force_n) / ab

        def mismatch(p_a: float) -> float:
            p_b = pb_of(p_a)
            ql = cin * (p_a - p_b)
            return self._port_spool(ql, ps - p_a, p_a - pt) - self._port_spool(
                ql, p_b - pt, ps - p_b
            )

        # p_A and p_B both inside (p_T, p_S):
        lo = max(pt, (pt * ab + force_n) / aa)
        hi = min(ps, (ps * ab + force_n) / aa)
        if not lo < hi:
            raise ParameterError(
                "force", f"{force_n} N is beyond the cylinder's static force range"
            )
        inset = 1e-9 * (hi - lo)  # at the ends a land has no drop: the spool needed is infinite
        pa = float(brentq(mismatch, lo + inset, hi - inset, xtol=1e-6, rtol=1e-15))
        pb = pb_of(pa)
        return pa, pb, self._port_spool(cin * (pa - pb), ps - pa, pa - pt)

    def _port_spool(self, q: float, dp_open: float, dp_close: float) -> float:
        """Spool y at which one port passes ``q`` (m^3/s) in its positive sense
        (into A, out of B) with drops ``dp_open`` across the land that opens for
        y > 0 and ``dp_close`` across the one that opens for y < 0, both lands
        leaking through :attr:`null_leak_opening` (:func:`valve_flows`)."""
        kv, pcr, y0 = self.valve_coefficient, self.laminar_drop_pa, self.null_leak_opening
        s_open, s_close = signed_sqrt(dp_open, pcr), signed_sqrt(dp_close, pcr)
        y = (q / kv + y0 * s_close) / s_open - y0  # y >= 0: the opening land passes q + leak
        if y >= 0.0:
            return y
        return -((y0 * s_open - q / kv) / s_close - y0)

    def holding_spool(self, pa: float, pb: float) -> float:
        """Spool opening (normalised) whose land flows replace the leakage at rest
        (without null leakage; :meth:`holding_point` in general)."""
        ql = self.leakage_m3_per_s_pa * (pa - pb)
        if ql == 0.0:
            return 0.0
        kv, p_cr = self.valve_coefficient, self.laminar_drop_pa
        if ql > 0.0:
            return ql / (kv * signed_sqrt(self.supply_pressure_pa - pa, p_cr))
        return ql / (kv * signed_sqrt(pa - self.tank_pressure_pa, p_cr))


# --------------------------------------------------------------------------
# Kernels (scalar, compiled)
# --------------------------------------------------------------------------


@njit(cache=True, fastmath=True)
def signed_sqrt(dp: float, p_cr: float) -> float:
    """sq(dp) = dp / (dp^2 + p_cr^2)^(1/4): sign(dp) sqrt|dp| with a laminar core."""
    return dp / math.sqrt(math.sqrt(dp * dp + p_cr * p_cr))


@njit(cache=True, fastmath=True)
def valve_flows(
    y: float, pa: float, pb: float, ps: float, pt: float, kv: float, p_cr: float, y0: float
) -> tuple[float, float]:
    """Critically lapped 4/3 valve: (Q_A into A, Q_B out of B), m^3/s, spool y in [-1, 1].

    Each land is an orifice of opening max(+-y, 0) + y0: y0 (the land's
    null leakage, :attr:`CylinderParams.null_leak_opening`) leaks through a
    closed land as well, so Q_A = K_v ((y+ + y0) sq(p_S - p_A) - (y- + y0)
    sq(p_A - p_T)) and likewise for B. With y0 = 0 only the two open lands
    pass oil.
    """
    if y0 <= 0.0:
        if y >= 0.0:
            return kv * y * signed_sqrt(ps - pa, p_cr), kv * y * signed_sqrt(pb - pt, p_cr)
        return kv * y * signed_sqrt(pa - pt, p_cr), kv * y * signed_sqrt(ps - pb, p_cr)
    yp = (y if y > 0.0 else 0.0) + y0
    yn = (-y if y < 0.0 else 0.0) + y0
    qa = kv * (yp * signed_sqrt(ps - pa, p_cr) - yn * signed_sqrt(pa - pt, p_cr))
    qb = kv * (yp * signed_sqrt(pb - pt, p_cr) - yn * signed_sqrt(ps - pb, p_cr))
    return qa, qb


@njit(cache=True, fastmath=True)
def held_valve_flows(
    y: float, pa: float, pb: float, ps: float, pt: float, kv: float, p_cr: float, y0: float,
    p_crack: float,
) -> tuple[float, float]:  # fmt: skip
    """:func:`valve_flows` through closed load-holding valves: (Q_A into A, Q_B out of B), m^3/s.

    A pilot-operated check valve with its pilot off is a check valve between
    the servo valve's port and the chamber: it seats against flow out of the
    chamber and opens into it once the line beats the chamber by the
    cracking pressure ``p_crack`` (Pa). The line between them holds no oil
    of its own, so while the check passes oil the line sits at p + p_crack
    (an ideal poppet: no further drop) and the servo valve's orifice law
    sets the flow; when that flow would leave the chamber the poppet seats
    and nothing flows. The flow falls to 0 continuously as it seats (the
    right-hand side stays Lipschitz, as at the lands' switch at y = 0).
    """
    qa, qb = valve_flows(y, pa + p_crack, pb + p_crack, ps, pt, kv, p_cr, y0)
    return (qa if qa > 0.0 else 0.0), (qb if qb < 0.0 else 0.0)


@njit(cache=True, fastmath=True)
def friction_force(
    v: float, viscous: float, coulomb: float, stribeck: float, v_s: float, v_eps: float
) -> float:
    """Viscous + smoothed Coulomb + Stribeck friction, N, opposing velocity v (m/s)."""
    r = v / v_s
    return viscous * v + (coulomb + stribeck * math.exp(-r * r)) * math.tanh(v / v_eps)


@njit(cache=True, fastmath=True)
def end_stop_force(x: float, v: float, half_stroke: float, k: float, c: float) -> float:
    """Spring-damper force (N, positive = extending) beyond +-half_stroke; never pulls."""
    if x > half_stroke:
        f = -k * (x - half_stroke) - c * v
        return f if f < 0.0 else 0.0
    if x < -half_stroke:
        f = -k * (x + half_stroke) - c * v
        return f if f > 0.0 else 0.0
    return 0.0


@njit(cache=True, fastmath=True)
def effective_bulk_modulus(p: float, beta: float, air: float) -> float:
    """Oil with entrained air (isentropic, n = 1.4), p absolute in Pa.

    beta_e = beta (1 + a (p0/p)^(1/n)) / (1 + a (p0/p)^(1/n) beta / (n p)),
    a = air volume fraction at p0 = 101325 Pa; a = 0 gives beta.
    """
    if air <= 0.0:
        return beta
    p = max(p, 1.0)  # a vapour pressure of 0 Pa: no division by zero
    g = air * (101325.0 / p) ** (1.0 / 1.4)
    return beta * (1.0 + g) / (1.0 + g * beta / (1.4 * p))


@njit(cache=True, fastmath=True)
def chamber_pressure(s: float, pvap: float) -> float:
    """Absolute pressure (Pa) of a chamber whose pressure state is ``s`` (Pa).

    Above the vapour pressure the state is the pressure; below it the
    chamber holds a vapour void at ``pvap`` and ``s`` encodes the void's size
    (:func:`vapour_volume`).
    """
    return s if s > pvap else pvap


@njit(cache=True, fastmath=True)
def chamber_state_rate(
    s: float, q_net: float, q_in: float, v: float, beta: float, air: float, pvap: float
) -> float:
    """ds/dt (Pa/s) of a chamber's pressure state: the oil's mass balance.

    ``q_net`` = Q_in - dV/dt and ``q_in`` = Q_in (m^3/s): the flows into
    the chamber (valve, leakage, bypass) and its volume rate; ``v`` its
    volume (m^3). The chamber's oil mass is m = rho_0 V exp(s / beta_e)
    in both regimes, and dm/dt = rho(p) Q_in:

    * s >= p_vap (filled): ds/dt = beta_e(s) / V (Q_in - dV/dt), the
      usual pressure equation, unchanged;
    * s < p_vap (a void at p_vap): the oil at p_vap fills
      V_oil = V exp((s - p_vap) / beta_v), beta_v = beta_e(p_vap), and
      dV_oil/dt = Q_in gives ds/dt = beta_v / V (Q_in exp((p_vap - s) / beta_v) - dV/dt).

    So nothing is clipped: oil that leaves a cavitating chamber (or a volume
    that grows) is a void that the same oil volume must refill before the
    pressure rises again.
    """
    if s >= pvap:
        return effective_bulk_modulus(s, beta, air) / v * q_net
    bv = effective_bulk_modulus(pvap, beta, air)
    return bv / v * (q_net + q_in * (math.exp((pvap - s) / bv) - 1.0))


@njit(cache=True, fastmath=True)
def vapour_volume(s: float, v: float, beta: float, air: float, pvap: float) -> float:
    """Volume (m^3) of the vapour void of a chamber of volume ``v`` at state ``s``."""
    if s >= pvap:
        return 0.0
    return v * (1.0 - math.exp((s - pvap) / effective_bulk_modulus(pvap, beta, air)))


def hydraulic_frequency_hz(
    cyl: CylinderParams, equivalent_mass_kg: float, x_m: float = 0.0
) -> float:
    """Closed-form w_h = sqrt(k / m_eq) of one leg (docs/model.md §4), in Hz."""
    return math.sqrt(cyl.stiffness_n_per_m(x_m) / equivalent_mass_kg) / (2.0 * math.pi)
