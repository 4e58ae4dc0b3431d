"""The Appendix power model against values computed by hand for the §6.1 drone."""

import math

import pytest

from dorl_runtime.config import EnergyConfig
from dorl_runtime.env import energy


CFG = EnergyConfig()


def test_thrust_and_pitch_by_hand():
    w = (1.07 + 0.31) * 9.81  # 13.5378 N
    assert energy.weight_n(CFG) == pytest.approx(w)
    assert energy.flight_thrust_n(CFG) == pytest.approx(w + 4.1134)
    assert energy.pitch_rad(CFG) == pytest.approx(math.atan(4.1134 / w))


def test_induced_velocity_solves_its_equation():
    vi = energy.induced_velocity(CFG)
    T = energy.flight_thrust_n(CFG)
    th = energy.pitch_rad(CFG)
    v = CFG.speed_mps
    rhs = 2 * T / (math.pi * 0.35**2 * 4 * 1.225 * math.sqrt((v * math.cos(th)) ** 2 + (v * math.sin(th) + vi) ** 2))
    assert vi > 0
    assert vi == pytest.approx(rhs, rel=1e-9)
    # hand bisection of the same equation gives 2.3547 m/s
    assert vi == pytest.approx(2.3547, abs=1e-3)


def test_induced_velocity_follows_the_drone_not_a_constant():
    heavier = EnergyConfig(body_kg=2.0)
    assert energy.induced_velocity(heavier) > energy.induced_velocity(CFG)


def test_powers_match_hand_values():
    # C_f = (v sinθ + v_i)·T/ε = (2.0175 + 2.3547)·17.6512/0.7 ≈ 110.25 W
    assert energy.flight_power_w(CFG) == pytest.approx(110.25, abs=0.05)
    # C_h = W^1.5 / (ε·sqrt(½·π·d²·r·ρ)) = 49.811 / (0.7·0.97097) ≈ 73.28 W
    assert energy.hover_power_w(CFG) == pytest.approx(73.28, abs=0.05)


def test_endurance_on_a_full_battery():
    pm = energy.PowerModel.from_config(CFG)
    assert 25 <= pm.hover_endurance_min <= 45
    assert pm.flight_endurance_min == pytest.approx(24.16, abs=0.05)


def test_energy_fraction_is_eq6():
    e = energy.energy_fraction(CFG, flight_s=120, hover_s=600)
    expected = (energy.flight_power_w(CFG) * 120 + energy.hover_power_w(CFG) * 600) / 159_840
    assert e == pytest.approx(expected)
