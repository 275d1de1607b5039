"""Result conveniences: plausibility warnings, inputs recorded in the JSON, series by CSV name, unit labels."""
from __future__ import annotations

import numpy as np
import pytest

import lfwd_jax as lf
from lfwd_jax.inverse import display_unit

OPTS = dict(duration=0.03, dt=2e-5)


@pytest.fixture(scope="module")
def results():
    soils = {
        "standard": lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7),
        "mpa": lf.SawToothNearField(E_dyn_l=80.0, E_dyn_u=160.0, K_p=80.0),  # moduli typed in MPa
        "softer_unloading": lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=4e7, K_p=8e7),
    }
    return {k: lf.simulate(s, **OPTS) for k, s in soils.items()}


def test_plausibility_warnings(results):
    assert results["standard"].warnings == []
    w = results["mpa"].warnings
    assert len(w) == 1 and "outside the range of a load plate test" in w[0]
    assert results["mpa"].evaluation["s_max_mm"][0] > 20  # what the warning is about
    # the plate sinks through the whole record: the one line says s_max is then the last sample's
    zp = np.asarray(results["mpa"].series["zp"])[0]
    assert zp[-1] == zp.max() and "still sinks at the end of the record in drop(s) 1" in w[0], w
    w = results["softer_unloading"].warnings
    assert len(w) == 1 and "E_dyn_u" in w[0]
    assert results["softer_unloading"].evaluation["permanent_set_mm"][0] < 0  # the plate heaves back
    assert "warning: " in results["mpa"].summary()
    assert results["mpa"].summary_dict()["warnings"] == results["mpa"].warnings


def test_json_records_the_inputs(results):
    d = results["standard"].summary_dict()
    assert d["soil"]["E_dyn_l"] == 8e7 and d["soil"]["K_p"] == 8e7 and d["soil"]["poisson"] == 0.3
    dev = lf.Device()
    assert d["device"]["drop_mass"] == dev.drop_mass and d["device"]["plate_radius"] == dev.plate_radius


def test_series_by_csv_column_name(results):
    r = results["standard"]
    np.testing.assert_array_equal(r.column("plate_acceleration_m_s2"), r.series["ap"])
    np.testing.assert_array_equal(r.column("loading_branch"), 1.0 - r.series["branch"])
    with pytest.raises(KeyError, match="CSV columns are"):
        r.column("plate_jerk")


def test_unit_labels():
    from lfwd_jax.units import axis_label, split_unit

    assert axis_label("buffer_force_max_N") == "buffer force max [N]"
    assert axis_label("Evd_MN_m2") == "Evd [MN/m²]"
    assert axis_label("s_over_v_ms") == "s/v [ms]"
    assert axis_label("plate_acceleration_max_m_s2") == "plate acceleration max [m/s²]"
    # the fitted channels: the unit of the residuals and the suffix of the JSON's rms key
    assert split_unit("plate_acceleration_m_s2") == ("plate acceleration", "m_s2", "m/s²")
    assert split_unit("plate_displacement_m")[1:] == ("m", "m") and split_unit("buffer_force_N")[1:] == ("N", "N")
    assert split_unit("plate_velocity_m_s")[1:] == ("m_s", "m/s")
    assert display_unit("E_dyn_l") == ("MPa", 1e-6) and display_unit("device.drop_height") == ("m", 1.0)


def test_a_rigid_soil_over_the_standard_sequence():
    """A calibration stand (rigid ground) over 3 + 3 drops: s_max = 0 gives Evd = inf (null in the JSON) for
    the test as for each drop, not a ZeroDivisionError in the summary."""
    import json

    res = lf.simulate(lf.Rigid(), lf.STANDARD_DEVICE, drops=6, options=lf.Options(duration=0.03, dt=2e-5))
    test = res.test_evaluation()
    assert test["s_mean_mm"] == 0 and test["Evd_MN_m2"] == np.inf
    doc = json.loads(json.dumps(res.summary_dict(), allow_nan=False))  # valid JSON: no NaN or Infinity tokens
    assert doc["test"]["Evd_MN_m2"] is None and doc["test"]["s_over_v_ms"] is None
    assert "Evd = inf" in res.summary()
    assert res.warnings == []  # no unit-slip advice for a soil that cannot settle


def test_a_record_too_short_for_its_figures_is_warned():
    """A duration that ends before the settlement's peak: s_max, Evd and s/v are those of the last sample,
    and the weight has not lifted off. The same soil over 30 ms has its peak at about 8 ms and no warning."""
    soil = lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7)
    short = lf.simulate(soil, options=lf.Options(duration=0.005, dt=2e-5))
    w = short.warnings
    assert any("still grows at the end of the record in drop(s) 1" in x for x in w), w
    assert any("did not lift off" in x for x in w), w
    full = lf.simulate(soil, options=lf.Options(duration=0.03, dt=2e-5))
    assert full.warnings == []
    assert full.evaluation["s_max_mm"][0] > 1.3 * short.evaluation["s_max_mm"][0]  # what the warning is about


def test_a_drop_out_of_range_names_drop(results):
    res = results["standard"]
    for bad in (1, -1, 2.0, True):
        with pytest.raises(lf.ParameterError, match="drop: must be an integer in \\[0, 0\\]"):
            res.drop(bad)
    with pytest.raises(lf.ParameterError, match="drop"):
        res.plot(drop=5)
    assert res.drop(np.int64(0))["s_max_mm"] > 0


def test_a_weight_bouncing_on_the_buffer_stop_is_warned():
    """A 1.5 mm drop onto a buffer precompressed by 1.5 mm, about 26 times the compression m g / k under the
    weight: the weight cannot rest on the buffer, and the model bounces on its stop without end (the reference
    solver counts 46 uplifts in 60 ms). Caught after the first rebound, it does not; nor does the same weight
    on a buffer without precompression."""
    device = dict(drop_mass=16.29, guide_rod_mass=1.596, plate_mass=5.783, plate_radius=0.1307, drop_height=0.001538,
                  buffer_stiffness=2.854e6, buffer_damping=15.89, buffer_precompression=0.001474)
    soil = lf.Cone(E_dyn=1.641e8, poisson=0.3554, density=2304.0)
    options = lf.Options(dt=5e-5, duration=0.06)
    res = lf.simulate(soil, lf.Device(**device), options)
    assert res.evaluation["n_uplifts"][0] > 10
    w = [x for x in res.warnings if "bounced on the buffer's stop" in x]
    assert len(w) == 1 and "drop(s) 1" in w[0] and "m g / k" in w[0], res.warnings
    assert not any("bounced" in x for x in lf.simulate(soil, lf.Device(**device), options.replace(catch=True)).warnings)
    relaxed = lf.simulate(soil, lf.Device(**{**device, "buffer_precompression": 0.0}), options)
    assert not any("bounced" in x for x in relaxed.warnings)
