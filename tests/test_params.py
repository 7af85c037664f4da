"""Vehicle parameters: defaults, files, and the named errors for invalid values."""

import pytest

from lmpcc import config
from lmpcc.vehicle.params import FialaParams, VehicleParams


def test_defaults_match_reference_static_loads():
    p = VehicleParams()
    assert p.static_load_front == pytest.approx(8720, rel=2e-3)
    assert p.static_load_rear == pytest.approx(6976, rel=2e-3)
    assert p.understeer_gradient == pytest.approx(0.0027, rel=0.05)


@pytest.mark.parametrize("suffix", [".toml", ".yaml", ".json"])
def test_round_trip_files(tmp_path, suffix):
    p = config.replace(VehicleParams(), mass=1500.0, tyre=FialaParams(mu=0.8))
    path = p.save(tmp_path / f"veh{suffix}")
    assert VehicleParams.load(path) == p


@pytest.mark.parametrize(
    "kwargs, field, text",
    [
        (dict(mass=-3.0), "mass", "(0, inf)"),
        (dict(l_f=1.2, l_r=1.5, wheelbase=2.9), "wheelbase", "l_f + l_r"),
    ],
)
def test_invalid_vehicle_values_name_the_field(kwargs, field, text):
    with pytest.raises(ValueError) as exc:
        VehicleParams(**kwargs)
    msg = str(exc.value)
    assert f"VehicleParams.{field}" in msg and text in msg and repr(list(kwargs.values())[-1]) in msg


@pytest.mark.parametrize("mu", [0.0, -0.5, 2.01, float("nan")])
def test_friction_outside_allowed_range(mu):
    with pytest.raises(ValueError, match=r"FialaParams\.mu = .* allowed range \(0, 2\]"):
        FialaParams(mu=mu)


def test_unknown_key_in_file_is_named(tmp_path):
    path = tmp_path / "v.json"
    path.write_text('{"mass": 1500, "masss": 1}')
    with pytest.raises(ValueError, match=r"unknown key\(s\) 'masss'.*allowed keys:.*mass"):
        VehicleParams.load(path)


def test_nested_unknown_key_and_wrong_type(tmp_path):
    path = tmp_path / "v.yaml"
    path.write_text("tyre:\n  muu: 0.9\n")
    with pytest.raises(ValueError, match=r"VehicleParams\.tyre: unknown key\(s\) 'muu'"):
        VehicleParams.load(path)
    path.write_text("mass: heavy\n")
    with pytest.raises(ValueError, match=r"VehicleParams\.mass = 'heavy'"):
        VehicleParams.load(path)
