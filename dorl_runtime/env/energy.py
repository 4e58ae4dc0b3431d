"""The Appendix power model (Monwar et al.) for the §6.1 drone, as pure functions.

Forward flight: thrust T = (m_b + m_c)·g + F_d, pitch θ = atan(F_d / ((m_b + m_c)·g)),
power C_f = (v·sinθ + v_i)·T/ε with v_i the induced velocity, the positive root of
    v_i = 2T / (π·d²·r·ρ·sqrt((v·cosθ)² + (v·sinθ + v_i)²)).
Hover: no forward motion and so no drag, thrust is the weight, C_h = T^{3/2} / (ε·sqrt(½·π·d²·r·ρ)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dorl_runtime.config import EnergyConfig


def weight_n(cfg: EnergyConfig) -> float:
    return (cfg.body_kg + cfg.battery_kg) * cfg.gravity


def flight_thrust_n(cfg: EnergyConfig) -> float:
    return weight_n(cfg) + cfg.drag_n


def pitch_rad(cfg: EnergyConfig) -> float:
    return math.atan(cfg.drag_n / weight_n(cfg))


def _disc_area_term(cfg: EnergyConfig) -> float:
    """π·d²·r·ρ, the rotor-disc term shared by both power formulas."""
    return math.pi * cfg.rotor_diameter_m**2 * cfg.rotors * cfg.air_density


def induced_velocity(cfg: EnergyConfig) -> float:
    """Solve the induced-velocity equation for its positive root (m/s)."""
    thrust = flight_thrust_n(cfg)
    theta = pitch_rad(cfg)
    v, k = cfg.speed_mps, 2.0 * thrust / _disc_area_term(cfg)
    vc, vs = v * math.cos(theta), v * math.sin(theta)

    # f is strictly increasing in v_i >= 0 (product of two increasing positive terms minus a
    # constant), so it has exactly one positive root: bracket it and bisect until the bracket
    # holds no float between its ends. Plain bisection rather than scipy's brentq: a drone
    # process computes this too, and scipy.optimize alone is ~43 MB of its memory.
    def f(vi: float) -> float:
        return vi * math.sqrt(vc * vc + (vs + vi) ** 2) - k

    return bisect_root(f, 0.0, _bracket(f))


def _bracket(f) -> float:
    hi = 1.0
    while f(hi) < 0:
        hi *= 2.0
    return hi


def bisect_root(f, lo: float, hi: float) -> float:
    """The root of an increasing f in [lo, hi] (f(lo) <= 0 <= f(hi)) to the last float: the end
    of the final bracket where |f| is smaller."""
    for _ in range(2000):  # ~1100 halvings reach any float bracket's end; the bound is a guard
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if f(mid) < 0:
            lo = mid
        else:
            hi = mid
    return lo if abs(f(lo)) <= abs(f(hi)) else hi


def flight_power_w(cfg: EnergyConfig) -> float:
    theta = pitch_rad(cfg)
    return (cfg.speed_mps * math.sin(theta) + induced_velocity(cfg)) * flight_thrust_n(cfg) / cfg.efficiency


def hover_power_w(cfg: EnergyConfig) -> float:
    return weight_n(cfg) ** 1.5 / (cfg.efficiency * math.sqrt(0.5 * _disc_area_term(cfg)))


def energy_fraction(cfg: EnergyConfig, flight_s: float, hover_s: float) -> float:
    """Eq. 6: E = (C_f·t_f + C_h·t_h)/B, the fraction of the battery a trip spends."""
    return (flight_power_w(cfg) * flight_s + hover_power_w(cfg) * hover_s) / cfg.battery_j


@dataclass(frozen=True, slots=True)
class PowerModel:
    """The model's numbers computed once for a drone, for hot loops."""

    flight_w: float
    hover_w: float
    battery_j: float
    speed_mps: float

    @classmethod
    def from_config(cls, cfg: EnergyConfig) -> "PowerModel":
        return cls(flight_power_w(cfg), hover_power_w(cfg), cfg.battery_j, cfg.speed_mps)

    @property
    def flight_endurance_min(self) -> float:
        return self.battery_j / self.flight_w / 60.0

    @property
    def hover_endurance_min(self) -> float:
        return self.battery_j / self.hover_w / 60.0
