"""Geometry validation and the strict TOML loader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from plant.config import ConfigError, ParameterError
from plant.geometry import Geometry
from plant.params import load_plant_config


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "plant.toml"
    p.write_text(text)
    return p


def test_defaults_load_from_empty_file(tmp_path):
    cfg = load_plant_config(write(tmp_path, ""))
    assert cfg.geometry == Geometry()


def test_override_is_applied(tmp_path):
    cfg = load_plant_config(write(tmp_path, "[geometry]\nr_base_m = 0.7\n"))
    assert cfg.geometry.r_base_m == 0.7
    assert cfg.geometry.base_points[0, 0] == pytest.approx(0.7)


@pytest.mark.parametrize(
    ("text", "field", "message"),
    [
        ("[geometry]\nr_base = 0.7\n", "geometry.r_base", "unknown key"),
        ("[geometri]\n", "geometri", "unknown key"),
        ("[geometry]\nr_base_m = '0.7'\n", "geometry.r_base_m", "must be a number"),
        ("[geometry]\nr_base_m = -0.7\n", "geometry.r_base_m", "outside [0.02, 20] m"),
        ("[geometry]\nbeta_deg = [0, 120]\n", "geometry.beta_deg", "3 elements"),
        ("[geometry]\nbeta_deg = [0, 120, 'x']\n", "geometry.beta_deg[2]", "number"),
        ("[geometry]\ngamma_deg = [0, 0, 240]\n", "geometry.gamma_deg", "coincide"),
        ("[geometry]\nbeta_deg = [0, 0, 240]\n", "geometry.beta_deg", "coincide"),
        ("geometry = 3\n", "geometry", "must be a table"),
        ("[workspace]\npsi_deg = [3, -3]\n", "workspace.psi_deg", "exceeds"),
    ],
)
def test_bad_files_name_field_and_file(tmp_path, text, field, message):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_plant_config(path)
    assert info.value.field == field
    assert message in info.value.message
    assert str(path) in str(info.value)


def test_syntax_error_names_file(tmp_path):
    path = write(tmp_path, "[geometry\n")
    with pytest.raises(ConfigError, match="invalid TOML") as info:
        load_plant_config(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_plant_config(tmp_path / "nope.toml")


def test_leg_through_o_rejected():
    # With h_platform = -h_base r_platform / r_base every B_i lies on the ray
    # O->b_i: legs 1-3 point at O and exert no torque.
    with pytest.raises(ParameterError, match="passes through O") as info:
        Geometry(h_platform_m=-1.0 * 0.25 / 0.62)
    assert info.value.field == "gamma_deg"


def test_singular_geometry_flagged():
    # Lines that all meet (or are parallel to) one axis through O exert no
    # moment about it. Leg 4 is parallel to n = its own direction; place
    # each B_i in the plane spanned by n and b_i so legs 1-3 meet the n-axis.
    r_base, r_plat, h_base, h_plat, alpha4 = 1.5, 0.25, 1.0, 0.2, -60.0
    a4 = np.radians(alpha4)
    n = np.array([-np.sin(a4), np.cos(a4)])
    k = h_base / h_plat
    betas = []
    for gamma, root in zip(np.radians([0.0, 120.0, 240.0]), (1.0, 1.0, -1.0), strict=True):
        b_xy = r_plat * np.array([np.cos(gamma), np.sin(gamma)])
        # |a n - k b_xy| = r_base; the root is picked so the B_i stay distinct
        nb = n @ b_xy
        a = k * nb + root * np.sqrt((k * nb) ** 2 - (k * k * r_plat * r_plat - r_base * r_base))
        bxy = a * n - k * b_xy
        betas.append(float(np.degrees(np.arctan2(bxy[1], bxy[0]))))
    with pytest.raises(ParameterError, match="rank-deficient"):
        Geometry(
            r_base_m=r_base,
            r_platform_m=r_plat,
            h_base_m=h_base,
            h_platform_m=h_plat,
            alpha4_deg=alpha4,
            beta_deg=(betas[0], betas[1], betas[2]),
        )
    # Turning one base point off that plane restores full rank.
    Geometry(
        r_base_m=r_base,
        r_platform_m=r_plat,
        h_base_m=h_base,
        h_platform_m=h_plat,
        alpha4_deg=alpha4,
        beta_deg=(betas[0] + 10.0, betas[1], betas[2]),
    )


def test_singular_geometry_in_toml_names_file(tmp_path):
    path = write(tmp_path, "[geometry]\nh_platform_m = -0.4032258064516129\n")
    with pytest.raises(ConfigError, match="passes through O") as info:
        load_plant_config(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("text", "field", "message"),
    [
        ("[cylinder]\nbore = 0.07\n", "cylinder.bore", "unknown key"),
        ("[cylinder]\nrod_m = 0.07\n", "cylinder.rod_m", "thinner than the bore"),
        ("[cylinder]\nrelief_pressure_pa = 20e6\n", "cylinder.relief_pressure_pa", "exceed"),
        ("[cylinder]\nbulk_modulus_pa = 0\n", "cylinder.bulk_modulus_pa", "outside"),
        ("[payload]\nmass_kg = -1\n", "payload.mass_kg", "outside"),
        ("[payload]\ninertia_kg_m2 = [1, 1, 5, 0, 0, 0]\n", "payload.inertia_kg_m2", "I1 + I2"),
        ("[sensors]\npressure_noise_pa = -1\n", "sensors.pressure_noise_pa", "1e+06] Pa"),
        ("[simulation]\nstep_s = 0.01\n", "simulation.step_s", "resolve the spool"),
        ("[simulation]\nseed = 1.5\n", "simulation.seed", "integer"),
    ],
)
def test_bad_plant_parameters_name_field_and_file(tmp_path, text, field, message):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_plant_config(path)
    assert info.value.field == field
    assert message in info.value.message
    assert str(path) in str(info.value)
