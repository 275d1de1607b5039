"""Scenarios and input validation through the Python API (no simulation runs: nothing compiles here)."""
from __future__ import annotations

import sys

import numpy as np
import pytest

import lfwd_jax as lf
from scenario_cases import BAD, GOOD

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def test_error_hierarchy():
    assert issubclass(lf.ScenarioError, lf.ParameterError)
    assert issubclass(lf.ParameterError, ValueError)
    assert issubclass(lf.ParameterError, lf.LFWDError)
    e = lf.ScenarioError("soil.K_p", "must be > 0 N/m")
    assert e.field == "soil.K_p" and str(e) == "soil.K_p: must be > 0 N/m"


def _check_one_line(err, field, fragment):
    assert err.field == field
    assert str(err).startswith(f"{field}: ")
    assert fragment in str(err), str(err)
    assert "\n" not in str(err)


# ------------------------------------------------------------------------------------------- good input


def test_good_scenario(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(GOOD)
    scen = lf.load(path)
    assert isinstance(scen.soil, lf.SawToothNearField)
    assert (scen.soil.E_dyn_l, scen.soil.E_dyn_u, scen.soil.K_p) == (8e7, 1.6e8, 8e7)
    assert (scen.soil.poisson, scen.soil.density, scen.soil.damping) == (0.3, 2000.0, "wolf")
    assert scen.options.duration == 0.03 and scen.options.drops == 2 and scen.options.dt == 1e-5
    assert scen.options.n_steps == 3000
    assert scen.device == lf.STANDARD_DEVICE  # drop_height 0.72 is the default


def test_defaults_and_round_trip():
    scen = lf.from_dict({"soil": {"model": "cone", "E_dyn": 8e7}})
    assert scen.device == lf.Device() and scen.options == lf.Options()
    again = lf.from_dict(scen.to_dict())
    assert again == scen


@pytest.mark.parametrize("model", list(lf.SOIL_MODELS))
def test_every_model_builds(model):
    from lfwd_jax.scenario import SOIL_KEYS

    required, _ = SOIL_KEYS[model]
    values = {"E_dyn": 8e7, "E_dyn_l": 8e7, "E_dyn_u": 1.6e8, "K_p": 8e7, "K": 2e7, "C": 3e4}
    scen = lf.from_dict({"soil": {"model": model, **{k: values[k] for k in required}}})
    assert scen.soil.name == model


def test_integers_are_accepted_as_numbers():
    scen = lf.from_dict({"device": {"drop_mass": 10}, "soil": {"model": "lumped", "K": 20000000, "C": 30000}})
    assert scen.device.drop_mass == 10.0 and isinstance(scen.device.drop_mass, float)


def test_other_sections_are_kept():
    scen = lf.from_dict({"soil": {"model": "rigid"}, "montecarlo": {"samples": 10}})
    assert scen.extra == {"montecarlo": {"samples": 10}}


# -------------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("name", [n for n in BAD if n != "malformed_toml"])
def test_from_dict_rejects(name):
    text, field, fragment = BAD[name]
    with pytest.raises(lf.ScenarioError) as info:
        lf.from_dict(tomllib.loads(text))
    _check_one_line(info.value, field, fragment)


@pytest.mark.parametrize("name", list(BAD))
def test_load_rejects(tmp_path, name):
    text, field, fragment = BAD[name]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(lf.ScenarioError) as info:
        lf.load(path)
    _check_one_line(info.value, field, fragment)


def test_load_missing_file(tmp_path):
    with pytest.raises(lf.ScenarioError) as info:
        lf.load(tmp_path / "nope.toml")
    _check_one_line(info.value, "scenario", "file not found")


def test_load_directory(tmp_path):
    with pytest.raises(lf.ScenarioError) as info:
        lf.load(tmp_path)
    _check_one_line(info.value, "scenario", "is a directory")


@pytest.mark.parametrize(
    "data, field",
    [
        ([], "scenario"),
        ({"soil": "cone"}, "soil"),
        ({"soil": {"model": "cone", "E_dyn": 8e7, "damping": "exact"}}, "soil.damping"),
        ({"soil": {"model": "cone", "E_dyn": 8e7, "density": 0}}, "soil.density"),
        ({"soil": {"model": "rigid", "E_dyn": 8e7}}, "soil.E_dyn"),
        ({"soil": {"model": "rigid"}, "simulation": {"catch": 1}}, "simulation.catch"),
        ({"soil": {"model": "rigid"}, "simulation": {"drops": 0}}, "simulation.drops"),
        ({"soil": {"model": "rigid"}, "device": {"plate_radius": 3.0}}, "device.plate_radius"),
        ({"soil": {"model": "rigid"}, "device": {"drop_mass": float("nan")}}, "device.drop_mass"),
        ({"soil": {"model": "lumped", "K": 2e7}}, "soil.C"),
    ],
)
def test_from_dict_rejects_more(data, field):
    with pytest.raises(lf.ScenarioError) as info:
        lf.from_dict(data)
    assert info.value.field == field


# ------------------------------------------------------------------------------- the objects themselves


def test_device_rejects_negative_mass():
    with pytest.raises(lf.ParameterError) as info:
        lf.Device(drop_mass=-1)
    _check_one_line(info.value, "device.drop_mass", "> 0 kg")


def test_cone_rejects_poisson_half():
    with pytest.raises(lf.ParameterError) as info:
        lf.Cone(E_dyn=8e7, poisson=0.5)
    _check_one_line(info.value, "soil.poisson", ">= 0 and < 0.5")


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=-1.0), "soil.K_p"),
        (lambda: lf.SawTooth(E_dyn_l=0.0, E_dyn_u=1.6e8), "soil.E_dyn_l"),
        (lambda: lf.Lumped(K=2e7, C=-1.0), "soil.C"),
        (lambda: lf.Device(plate_mass=0.0), "device.plate_mass"),
    ],
)
def test_models_reject(make, field):
    with pytest.raises(lf.ParameterError) as info:
        make()
    assert info.value.field == field


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"dt": -1}, "simulation.dt"),
        ({"dt": 0.0}, "simulation.dt"),
        ({"duration": -0.06}, "simulation.duration"),
        ({"drops": 0}, "simulation.drops"),
        ({"switching": "fuzzy"}, "simulation.switching"),
        ({"smooth_width": -1e-5}, "simulation.smooth_width"),
    ],
)
def test_options_reject(kwargs, field):
    with pytest.raises(lf.ParameterError) as info:
        lf.Options(**kwargs)
    assert info.value.field == field


def test_coarse_dt_is_rejected_before_compiling():
    with pytest.raises(lf.ParameterError) as info:
        lf.check_inputs(lf.Device(), lf.Cone(E_dyn=8e7), lf.Options(dt=1e-3))
    _check_one_line(info.value, "simulation.dt", "dt must be <=")
    with pytest.raises(lf.ParameterError) as info:
        lf.simulate(lf.Cone(E_dyn=8e7), dt=1e-3)
    assert info.value.field == "simulation.dt"


@pytest.mark.parametrize("soil", [lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7), lf.Lumped(K=2e7, C=1e7)])
def test_the_dt_limit_an_error_names_is_itself_accepted(soil):
    """The printed limit is rounded down (2.365e-4 s was printed as 2.37e-4, "%.3g", which failed again)."""
    import re

    for dt in (1e-3, 2.37e-4, 2e-6, 1.5e-6):
        try:
            lf.check_inputs(lf.Device(), soil, lf.Options(dt=dt))
        except lf.ParameterError as e:
            limit = float(re.search(r"dt (?:must be )?<= ([0-9.e+-]+) s", str(e)).group(1))
            assert limit < dt
            lf.check_inputs(lf.Device(), soil, lf.Options(dt=limit))  # passes


@pytest.mark.parametrize("value", ["10", None, 1j, True, np.array([]), {"a": 1}])
def test_a_field_that_is_not_a_number_is_rejected_when_built(value):
    """Device and soil fields that are not real numbers were accepted and failed later inside the
    simulation (a string as "can't multiply sequence by non-int of type 'float'")."""
    with pytest.raises(lf.ParameterError) as info:
        lf.Device(drop_mass=value)
    assert info.value.field == "device.drop_mass" and "must be a number" in str(info.value)
    with pytest.raises(lf.ParameterError, match="soil.E_dyn"):
        lf.Cone(E_dyn=value)
    with pytest.raises(lf.ParameterError, match="simulation.dt"):
        lf.Options(dt=value)
    with pytest.raises(lf.ParameterError, match="simulation.dt: must be one number"):
        lf.Options(dt=np.array([1e-5, 2e-5]))
    assert lf.Device(drop_mass=np.array([10.0, 12.0])).drop_mass.shape == (2,)  # arrays, for vmap, still are
