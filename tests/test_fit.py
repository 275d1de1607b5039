"""Back-calculation: recovery from reference-solver records, interval coverage, gradients, failures.

The records are made by tests/reference.py (expm + brentq, numpy/scipy), never by the scan that is fitted.
They carry noise (1 % of peak), an offset and an impact time the fit is not told. One compiled fit serves
every record of a sampling rate (records are padded to one length), so the records of a rate are fitted
in one ``fit_many`` call.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lfwd_jax as lf
from lfwd_jax import inverse
from lfwd_jax.records import detect_drops
from records_ref import reference_record

DEVICE = lf.Device()
#: A spread of soils: soft, medium and stiff base courses, with different E_u/E_l and near fields.
SOILS = {
    "soft": lf.SawToothNearField(E_dyn_l=4.0e7, E_dyn_u=1.0e8, K_p=6.0e7),
    "medium": lf.SawToothNearField(E_dyn_l=8.0e7, E_dyn_u=1.6e8, K_p=1.2e8),
    "stiff": lf.SawToothNearField(E_dyn_l=1.6e8, E_dyn_u=2.4e8, K_p=3.0e8),
}
#: The scenario's starting values (deliberately off for every soil).
START = lf.SawToothNearField(E_dyn_l=1.0e8, E_dyn_u=2.0e8, K_p=1.0e8)
TOL = {"E_dyn_l": 0.01, "E_dyn_u": 0.02, "K_p": 0.03}
N_COVERAGE = 45


def _impact(seed):
    return 2.0e-3 + 0.37e-3 * (seed % 7) + 1e-5 * seed  # unknown, off the sample grid


_BATCHES: dict = {}


def _batch(fs):
    """Fits of the reference records at one rate: the three soils, plus the coverage seeds at 10 kHz."""
    if fs not in _BATCHES:
        recs = [reference_record(s, fs=fs, impact_time=_impact(i), seed=100 + i, offset=0.3 * (i - 1), name=k)
                for i, (k, s) in enumerate(SOILS.items())]
        if fs == 10_000:
            recs += [reference_record(SOILS["medium"], fs=fs, impact_time=_impact(i % 5), seed=i, offset=0.4,
                                      name=f"cov{i}") for i in range(N_COVERAGE)]
        _BATCHES[fs] = (recs, lf.fit_many(recs, soil=START, progress=False, chunk=len(recs)))
    return _BATCHES[fs]


@pytest.mark.parametrize("fs", [5_000, 10_000, 20_000])
def test_recovers_the_soil_from_reference_records(fs):
    recs, batch = _batch(fs)
    for i, (name, truth) in enumerate(SOILS.items()):
        res = batch.results[i]
        assert res is not None and res.converged, (name, res and res.message)
        for k, tol in TOL.items():
            err = res.parameters[k] / getattr(truth, k) - 1
            assert abs(err) < tol, (fs, name, k, err)
        assert abs(res.impact_time_s[0] - _impact(i)) < 0.1 / fs
        assert abs(res.offset[0] - 0.3 * (i - 1)) < 4 * res.offset_std[0]
        assert res.r_squared > 0.99
        assert all(math.isfinite(v) for v in res.summary_dict()["parameters"].values())


def test_95_percent_intervals_cover_the_truth_at_the_nominal_rate():
    _, batch = _batch(10_000)
    truth = SOILS["medium"]
    fits = batch.results[len(SOILS):]
    assert all(r.converged for r in fits)
    for k in TOL:
        inside = [r.ci95[k][0] <= getattr(truth, k) <= r.ci95[k][1] for r in fits]
        rate = np.mean(inside)
        # binomial(45, 0.95): mean 42.75, sd 1.46; [0.84, 1] is about 3 sd below the mean
        assert 0.84 <= rate <= 1.0, (k, rate)
    # the noise estimate from the residuals matches the noise put in (1 % of the peak)
    peak = np.max(np.abs(reference_record(truth, noise=0.0, offset=0.0).channels["plate_acceleration_m_s2"]))
    est = np.median([r.noise_std for r in fits])
    assert est == pytest.approx(0.01 * peak, rel=0.05)
    # the spread of the estimates over seeds agrees with the reported standard deviations
    for k in TOL:
        vals = np.array([r.parameters[k] for r in fits])
        sd = np.median([r.std[k] for r in fits])
        assert 0.6 < np.std(vals) / sd < 1.5, k


def test_loss_gradient_matches_finite_differences():
    rec = reference_record(SOILS["medium"], fs=5_000, impact_time=_impact(3), seed=7)
    p = inverse.prepare(rec, soil=START)
    spec, obs = p.spec, inverse._obs(p)

    def loss(u):
        r = inverse._residual(spec, u, obs, p.soil, p.device)
        return 0.5 * jnp.sum(r * r)

    u = jnp.asarray(np.concatenate([np.log([7e7, 1.5e8, 1.1e8]), [p.t_imp0[0] + 1e-4], [0.2]]))
    g = jax.jit(jax.jacfwd(loss))(u)
    f = jax.jit(loss)
    steps = np.array([1e-5, 1e-5, 1e-5, 1e-8, 1e-4])
    for i, h in enumerate(steps):
        e = np.zeros(len(u))
        e[i] = h
        fd = (f(u + e) - f(u - e)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=2e-4, abs=1e-6 * abs(float(fd)) + 1e-9), i


def test_poor_start_does_not_fall_into_the_near_field_trap():
    """From K_p five times too large and E_dyn_l off by 2, the multi-start fit still finds the soil."""
    truth = SOILS["medium"]
    rec = reference_record(truth, fs=5_000, impact_time=_impact(2), seed=11, name="trap")
    bad = lf.SawToothNearField(E_dyn_l=2 * truth.E_dyn_l, E_dyn_u=truth.E_dyn_u, K_p=5 * truth.K_p)
    batch = lf.fit_many([rec, rec, rec], soil=bad, progress=False, chunk=3)
    res = batch.results[0]
    assert res.converged
    for k, tol in TOL.items():
        assert abs(res.parameters[k] / getattr(truth, k) - 1) < tol, k


#: Soils, on-grid impact times and seeds where a plain LM needed 29-34 iterations (found by a scan).
ON_GRID = [
    (lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.44e8, K_p=1.2e8), 3.4e-3, 45),
    (lf.SawToothNearField(E_dyn_l=1.2e8, E_dyn_u=1.8e8, K_p=2e8), 3.0e-3, 46),
    (lf.SawToothNearField(E_dyn_l=1.2e8, E_dyn_u=1.8e8, K_p=2e8), 3.1e-3, 47),
    (lf.SawToothNearField(E_dyn_l=6e7, E_dyn_u=1.5e8, K_p=6e7), 3.4e-3, 51),
]


def test_impact_exactly_on_a_sample_time():
    """The cost jumps where the impact time crosses a sample time (the acceleration jumps at impact). An
    impact that falls on a sample is the worst case: the minimum sits on the jump. The fit must still find
    it, in few iterations (a plain LM zig-zagged towards the edge for ~30 iterations on these records)."""
    recs = [reference_record(soil, fs=10_000, impact_time=t, seed=seed, name=f"grid{i}")
            for i, (soil, t, seed) in enumerate(ON_GRID)]
    batch = lf.fit_many(recs, soil=START, progress=False, chunk=len(recs))
    for res, (truth, t, _) in zip(batch.results, ON_GRID):
        assert res.converged, res.message
        assert res.iterations <= 15, (res.record, res.iterations)
        for k, tol in TOL.items():
            assert abs(res.parameters[k] / getattr(truth, k) - 1) < tol, (res.record, k)
        # the record's sample at the impact holds the post-impact value: the impact lies in the interval before it
        assert t - 0.05e-4 <= res.impact_time_s[0] <= t + 1e-9, (res.record, res.impact_time_s[0])


def test_precompressed_buffer_stop_next_to_a_sample():
    """With a precompressed buffer the acceleration jumps again at the stop (eq 17). Here the stop falls
    0.011 samples after a sample time when the impact is on one, so the plain cost jumps where the stop
    crosses that sample, and every chain ended 0.28 samples early with the moduli 1.4-2.5 % low and twice the
    noise in the residuals. The sample next to the stop is weighted down (inverse._stop_weight), which makes
    the cost continuous there; the fit then finds the truth."""
    truth = lf.SawToothNearField(E_dyn_l=8.0e7, E_dyn_u=1.6e8, K_p=1.2e8)
    device = lf.Device(buffer_precompression=0.002)
    rec = reference_record(truth, fs=10_000, impact_time=3.0e-3, seed=1, device=device, name="stop")
    res = lf.fit(rec, soil=START, device=device)
    assert res.converged
    for k, tol in TOL.items():
        assert abs(res.parameters[k] / getattr(truth, k) - 1) < tol, k
    sigma = 0.01 * np.max(np.abs(rec.channels["plate_acceleration_m_s2"] - 0.5))
    assert res.rms_residual < 1.15 * sigma, (res.rms_residual, sigma)
    assert abs(res.impact_time_s[0] - 3.0e-3) < 0.02e-4


def test_chain_started_in_the_wrong_sample_interval_walks_back():
    """A chain started one sample interval late converges inside that interval to a worse local minimum
    (the first sample after impact cannot take the jump); the neighbour trial must find the right one."""
    truth = SOILS["medium"]
    t_true = 3.0e-3
    rec = reference_record(truth, fs=10_000, impact_time=t_true, seed=7, name="late")
    p = inverse.prepare(rec, soil=START)
    T, P = p.spec.T, p.spec.n_theta
    theta = [math.log(getattr(truth, k)) for k in ("E_dyn_l", "E_dyn_u", "K_p")]
    t_rel = t_true - p.t_start[0]
    late = np.array([theta + [t_rel + 0.4 * T, 0.5]])
    out = inverse._levenberg_marquardt(p.spec, jnp.asarray(late), inverse._obs(p), p.soil, p.device,
                                       jnp.asarray(p.lo), jnp.asarray(p.hi))
    assert int(out["code"][0]) in inverse._CONVERGED_CODES
    t_fit = float(out["u"][0, P])
    assert t_rel - 0.05 * T <= t_fit <= t_rel + 1e-6 * T
    # the residuals are the record's noise (1 % of peak); the late interval's minimum leaves the jump in them
    sigma = 0.01 * np.max(np.abs(rec.channels["plate_acceleration_m_s2"] - 0.5))
    rms = math.sqrt(2.0 * float(out["cost"][0]) / float(out["m"][0]))
    assert rms < 1.15 * sigma, (rms, sigma)


def test_velocity_record_started_early():
    """A velocity has a kink at the impact, not a jump: its cost is continuous in the impact time. Confined
    to sample intervals like the acceleration's, a chain started 4 samples early stopped half a sample to
    three samples early with the moduli 6-12 std off; free, it reaches the truth's optimum."""
    truth = lf.SawToothNearField(E_dyn_l=5.67e7, E_dyn_u=1.57e8, K_p=4.05e7)
    fs, chan = 5_000.0, "plate_velocity_m_s"
    t_true = 40.3 / fs
    rec = reference_record(truth, fs=fs, impact_time=t_true, seed=101, channels=(chan,), name="early")
    p = inverse.prepare(rec, soil=START, channel=chan)
    res = inverse._run_batch([dataclasses.replace(p, t_imp0=p.t_imp0 - 4.0 / fs)])[0]
    assert res.converged
    assert abs(res.impact_time_s[0] - t_true) < 0.1 / fs
    for k in TOL:
        assert abs(res.parameters[k] - getattr(truth, k)) < 3 * res.std[k], k


def test_displacement_record_starts_at_its_impact():
    """A displacement grows like (t - t_imp)^2 from the impact, so its 10 % crossing lies about a
    millisecond after it: the acceleration's start (that crossing less 0.3 ms) was 5 samples late at 5 kHz,
    and the fits converged one sample early (rms 5.5e-6 against the noise's 4.4e-6 m) with the moduli 9-16 %
    low and K_p 19 % high, 6-7 std from the truth. The start is extrapolated from two crossings."""
    truth = lf.SawToothNearField(E_dyn_l=1.068e8, E_dyn_u=3.142e8, K_p=5.241e7)
    fs, t_true = 5_000.0, 44 / 5_000.0
    chan = "plate_displacement_m"
    rec = reference_record(truth, fs=fs, impact_time=t_true, seed=13006, channels=(chan,), name="disp")
    p = inverse.prepare(rec, soil=START, channel=chan)
    assert abs(p.t_start[0] + p.t_imp0[0] - t_true) < 1.0 / fs
    res = lf.fit(rec, soil=START, channel=chan)
    assert res.converged
    for k in TOL:
        assert abs(res.parameters[k] - getattr(truth, k)) < 3 * res.std[k], k
    assert abs(res.impact_time_s[0] - t_true) < 0.2 / fs


def test_several_drops_by_index_and_jointly():
    truth = SOILS["soft"]
    rec = reference_record(truth, fs=5_000, impact_time=2.4e-3, drops=3, spacing=0.25, seed=5, name="three")
    one = lf.fit(rec, soil=START, drop=2)
    assert one.converged and one.impact_time_s[0] == pytest.approx(0.5024, abs=1e-4)
    joint = lf.fit(rec, soil=START, joint=True)
    assert joint.converged and len(joint.impact_time_s) == 3
    for k, tol in TOL.items():
        assert abs(joint.parameters[k] / getattr(truth, k) - 1) < tol, k
        assert joint.std[k] < one.std[k]  # three drops determine the soil better than one
    with pytest.raises(lf.ParameterError, match="--drop"):
        lf.fit(rec, soil=START, drop=3)


def test_several_drops_of_a_displacement_record():
    """A displacement keeps each drop's permanent set, so the record is a staircase: its deviation from the
    median held the plateaus, and a soft soil's three drops were found as two (the joint fit then had one
    impact time 0.25 s off). The drops are found in the change over 2 ms instead."""
    truth, chan = SOILS["soft"], "plate_displacement_m"
    rec = reference_record(truth, fs=5_000, impact_time=2.37e-3, drops=3, spacing=0.25, seed=62, channels=(chan,),
                           name="staircase")
    x = rec.channels[chan]
    assert len(detect_drops(x, rec.fs, cumulative=True)) == 3
    assert len(detect_drops(rec.channels[chan][: int(0.2 * rec.fs)], rec.fs, cumulative=True)) == 1
    joint = lf.fit(rec, soil=START, channel=chan, joint=True)
    assert joint.converged and len(joint.impact_time_s) == 3
    for d, t in enumerate(joint.impact_time_s):
        assert abs(t - (2.37e-3 + 0.25 * d)) < 0.5 / rec.fs
    for k in TOL:
        assert abs(joint.parameters[k] - getattr(truth, k)) < 3 * joint.std[k], k


@pytest.mark.parametrize("channel", ["plate_velocity_m_s", "plate_displacement_m", "buffer_force_N"])
def test_other_channels(channel):
    truth = SOILS["medium"]
    rec = reference_record(truth, fs=5_000, impact_time=_impact(4), seed=3, channels=(channel,), name=channel)
    res = lf.fit(rec, soil=START, channel=channel)
    assert res.converged, res.message
    assert abs(res.parameters["E_dyn_l"] / truth.E_dyn_l - 1) < 0.02
    assert res.r_squared > 0.99


def test_non_convergence_is_reported_as_failure_without_nan():
    rec = reference_record(SOILS["stiff"], fs=5_000, seed=1)
    res = lf.fit(rec, soil=START, max_iter=1)
    assert not res.converged
    assert "max_iter" in res.message
    assert any("did not converge" in w for w in res.warnings)
    doc = res.summary_dict()
    assert doc["converged"] is False

    def finite(x):
        if isinstance(x, dict):
            return all(finite(v) for v in x.values())
        if isinstance(x, (list, tuple)):
            return all(finite(v) for v in x)
        return not (isinstance(x, float) and not math.isfinite(x))

    assert finite(doc)


def test_poorly_identifiable_parameter_is_flagged():
    """A near field 250 x stiffer than the cone is hard to tell from an infinitely stiff one."""
    truth = lf.NearField(E_dyn=8e7, K_p=5e9)
    rec = reference_record(truth, fs=5_000, seed=2, name="stiff_nearfield")
    start = lf.NearField(E_dyn=1e8, K_p=1e9)
    res = lf.fit(rec, soil=start, bounds={"K_p": (1e7, 1e11)}, dt_max=2e-5)  # a stiff node needs fine steps
    assert abs(res.parameters["E_dyn"] / 8e7 - 1) < 0.01
    assert any("K_p" in w and "poorly determined" in w for w in res.warnings)
    assert not any("stiff near field" in w for w in res.warnings)  # the step is fine enough now
    lo, hi = res.ci95["K_p"]
    assert lo < 5e9 < hi and hi / lo > 2


def test_starting_values_from_the_record_alone():
    truth = SOILS["stiff"]
    rec = reference_record(truth, fs=5_000, impact_time=_impact(5), seed=9, name="no_scenario")
    res = lf.fit(rec, soil="sawtooth+nearfield")
    assert res.converged
    for k, tol in TOL.items():
        assert abs(res.parameters[k] / getattr(truth, k) - 1) < tol, k


def test_lumped_soil_from_the_record_alone():
    """soil="lumped": K from the record's settlement and C at a damping ratio of 1/2 (it started at
    K = C = 1e8 before, an overdamped plate far from any record, and stalled there)."""
    truth = lf.Lumped(K=4.0e7, C=2.0e4)
    rec = reference_record(truth, fs=5_000, impact_time=_impact(3), seed=4, name="lumped")
    res = lf.fit(rec, soil="lumped", starts=8)
    assert res.converged and res.r_squared > 0.99
    assert abs(res.parameters["K"] / truth.K - 1) < 0.01
    assert abs(res.parameters["C"] / truth.C - 1) < 0.03


def test_record_that_starts_after_the_impact_is_a_failed_fit():
    """A record whose first sample lies 0.3 ms after the impact (no pre-trigger): the fitted impact time
    stops at its lower bound, the segment's first sample, and the moduli come out 15-30 % high. That is
    reported as a failed fit with a warning that says why, not as converged."""
    from lfwd_jax.records import Record

    rec = reference_record(SOILS["medium"], fs=10_000, impact_time=3.0e-3, seed=2, name="late")
    k = 33
    late = Record(time=rec.time[k:] - rec.time[k], channels={c: v[k:] for c, v in rec.channels.items()}, name="late",
                  metadata=rec.metadata)
    res = lf.fit(late, soil=START)
    assert not res.converged
    assert any("precedes the record" in w for w in res.warnings), res.warnings
    assert res.impact_time_s[0] < 1e-6


def test_record_of_pure_noise_is_a_failed_fit():
    """No impact in the record at all: whatever the optimiser stops at explains none of it (R^2 <= 0), and
    that is reported as a failure, not as converged."""
    from lfwd_jax.records import Record

    rng = np.random.default_rng(0)
    rec = Record(time=np.arange(800) / 10_000, channels={"plate_acceleration_m_s2": rng.standard_normal(800)},
                 name="noise", metadata={})
    res = lf.fit(rec, soil=START)
    assert not res.converged and res.r_squared <= 0
    assert any("explains none of the record" in w for w in res.warnings), res.warnings


def test_optax_first_order_stage():
    import optax

    truth = SOILS["medium"]
    rec = reference_record(truth, fs=5_000, impact_time=_impact(1), seed=4, name="optax")
    res = lf.fit(rec, soil=START, first_order=optax.adam(2e-2), first_order_steps=20)
    assert res.converged
    assert abs(res.parameters["E_dyn_l"] / truth.E_dyn_l - 1) < 0.01


def test_batch_keeps_going_past_broken_records(tmp_path):
    good = reference_record(SOILS["soft"], fs=5_000, seed=21, name="good.csv")
    good.write(tmp_path / "good.csv")
    (tmp_path / "bad.csv").write_text("time_s,plate_acceleration_m_s2\n0,1\n0.0002,nan\n")
    flat = lf.Record(time=np.arange(400) / 5000.0, channels={"plate_acceleration_m_s2": np.zeros(400)}, name="flat.csv")
    flat.write(tmp_path / "flat.csv")
    files = [tmp_path / n for n in ("good.csv", "bad.csv", "flat.csv", "missing.csv")]
    batch = lf.fit_many(files, soil=START, progress=False)
    assert batch.results[0] is not None and batch.results[0].converged
    assert batch.results[1] is None and "NaN" in batch.errors[1]
    assert batch.results[2] is None and "no impact" in batch.errors[2]
    assert batch.results[3] is None and "not found" in batch.errors[3]
    rows = batch.rows()
    assert [r["status"] for r in rows] == ["ok", "error", "error", "error"]
    with pytest.raises(lf.ParameterError, match="--fit"):
        lf.fit_many(files, soil=START, parameters="E_dyn_l,nonsense", progress=False)


def test_band_limited_record_is_fitted_through_the_same_filter():
    """The record went through the device's 8-100 Hz chain (scipy's Butterworth sections, not ours)."""
    from scipy.signal import butter, sosfilt

    truth = SOILS["medium"]
    fs = 5_000.0
    clean = reference_record(truth, fs=fs, impact_time=_impact(3), noise=0.0, offset=0.0, name="clean")
    x = clean.channels["plate_acceleration_m_s2"]
    sos = np.vstack([butter(2, 8.0, "highpass", fs=fs, output="sos"), butter(2, 100.0, "lowpass", fs=fs, output="sos")])
    y = sosfilt(sos, x)
    y = y + 0.01 * np.max(np.abs(y)) * np.random.default_rng(8).standard_normal(len(y))
    rec = lf.Record(clean.time, {"plate_acceleration_m_s2": y}, name="band_limited",
                    metadata={"band_limit_hz": "8, 100"})
    res = lf.fit(rec, soil=START)  # band_limit="record": the metadata says the chain filters
    assert res.converged and res.band == (8.0, 100.0)
    assert abs(res.parameters["E_dyn_l"] / truth.E_dyn_l - 1) < 0.02
    raw = lf.fit(rec, soil=START, band_limit=None)  # ignoring the filter fits much worse
    assert raw.rms_residual > 3 * res.rms_residual


def test_load_driven_mode_recovers_the_soil():
    """A load-cell record (buffer force and plate acceleration from the reference solver) drives the plate."""
    truth = SOILS["medium"]
    rec = reference_record(truth, fs=10_000, impact_time=_impact(6), seed=13, noise=0.0, offset=0.0,
                           channels=("buffer_force_N", "plate_acceleration_m_s2"), name="load_cell")
    a = rec.channels["plate_acceleration_m_s2"]
    noisy = a + 0.2 + 0.01 * np.max(np.abs(a)) * np.random.default_rng(3).standard_normal(len(a))
    rec = lf.Record(rec.time, {"buffer_force_N": rec.channels["buffer_force_N"], "plate_acceleration_m_s2": noisy},
                    name="load_cell")
    res = lf.fit(rec, soil=START, driven=True)
    assert res.converged, res.message
    for k, tol in TOL.items():
        assert abs(res.parameters[k] / getattr(truth, k) - 1) < tol, k
    with pytest.raises(lf.ParameterError, match="--channel"):
        lf.fit(rec, soil=START, driven=True, channel="buffer_force_N")


def _through_the_filter(truth, impact, offset_frac, seed, duration=0.07, fs=5_000.0):
    """A reference record that went through the device's 8-100 Hz chain (scipy's sections) from its first
    sample, with a sensor offset (a fraction of the peak) added before the filter and 1 % noise after it."""
    from scipy.signal import butter, sosfilt

    clean = reference_record(truth, fs=fs, impact_time=impact, noise=0.0, offset=0.0, duration=duration, name="chain")
    x = clean.channels["plate_acceleration_m_s2"]
    sos = np.vstack([butter(2, 8.0, "highpass", fs=fs, output="sos"), butter(2, 100.0, "lowpass", fs=fs, output="sos")])
    y = sosfilt(sos, x + offset_frac * np.max(np.abs(x)))
    y = y + 0.01 * np.max(np.abs(y)) * np.random.default_rng(seed).standard_normal(len(y))
    return lf.Record(clean.time, {"plate_acceleration_m_s2": y}, name=f"chain{seed}", metadata={"band_limit_hz": "8, 100"})


def test_offset_through_the_filter_and_a_long_pre_trigger():
    """Through a high-pass an offset is no constant: from the filter's start it decays over tens of ms (the
    fit adds the filter's free responses, the state it had at the segment's start, to the offset). One
    record with offsets of 0 and +-2 % of the peak before the filter must give the same soil (the old
    model, an offset after the filter, moved E_dyn_l by 3.9 %). Records with a 30 ms pre-trigger: a chain
    that ends 0.39 samples inside the sample interval next to the impact's is tried across the edge (before:
    the stiff soil's E_dyn_u 10-11 % and K_p 26-27 % off, intervals excluding the truth)."""
    truth = SOILS["medium"]
    recs = [_through_the_filter(truth, 3.25e-3, off, seed=43) for off in (0.0, 0.02, -0.02)]
    long_pre = [(truth, 33.59e-3 + 0.07e-3 * k, 0.01, 50 + k) for k in range(2)]
    long_pre += [(SOILS["stiff"], 33.59e-3, 0.0, 113), (SOILS["stiff"], 33.59e-3, 0.0, 114)]
    recs += [_through_the_filter(s, t, o, seed=sd, duration=0.1) for s, t, o, sd in long_pre]
    batch = lf.fit_many(recs, soil=START, progress=False, chunk=len(recs))
    res = batch.results
    assert all(r is not None and r.converged for r in res), [r and r.message for r in res]
    for k in TOL:
        same = [r.parameters[k] for r in res[:3]]
        assert max(same) / min(same) - 1 < 2e-3, (k, same)  # the offset does not move the estimate
    for r, (s, t, _, _) in zip(res, [(truth, 3.25e-3, 0, 0)] * 3 + long_pre):
        assert abs(r.impact_time_s[0] - t) < 0.25 / 5_000.0, (r.record, r.impact_time_s)
        for k in TOL:
            v = getattr(s, k)
            assert abs(r.parameters[k] / v - 1) < {"E_dyn_l": 0.02, "E_dyn_u": 0.03, "K_p": 0.08}[k], (r.record, k)
            assert r.ci95[k][0] <= v <= r.ci95[k][1], (r.record, k, r.ci95[k])


def test_onset_is_not_taken_from_a_noise_sample_of_a_long_pre_trigger():
    """inverse._onset on 400 samples of noise (sd 4 % of the peak) before a half-sine pulse: a noise
    sample beyond 10 % of the peak (2.5 sd) comes long before the pulse; the onset must be the pulse's."""
    rng = np.random.default_rng(5)
    x = 0.04 * rng.standard_normal(600)
    x[400:440] += np.sin(np.pi * np.arange(40) / 40)
    assert np.any(np.abs(x[:400]) > 0.1)  # the plain 10 % threshold would fire in the pre-trigger
    _, k1, k_peak = inverse._onset(x, fs=10_000.0)
    assert 400 <= k1 <= 405 and 415 <= k_peak <= 425


def test_short_pre_trigger_at_a_high_rate():
    """A pre-trigger shorter than the 2 ms baseline window (here 0.85 ms at 25 kHz, precompressed buffer:
    the acceleration jumps at impact). The median of the first 2 ms then fell inside the pulse, every
    pre-trigger sample counted as the onset, and the fit converged (code 'ftol') 20 samples early with
    K_p at its upper bound and the moduli 37-44 % low. The baseline must come from before the pulse."""
    truth = SOILS["medium"]
    device = lf.Device(buffer_precompression=0.003)
    fs, t_true = 25_000.0, 21.2 / 25_000.0
    rec = reference_record(truth, fs=fs, impact_time=t_true, seed=4001, device=device, name="short")
    _, k1, _ = inverse._onset(rec.channels["plate_acceleration_m_s2"], fs)
    assert k1 == 22  # the first sample after the impact
    res = lf.fit(rec, soil=START, device=device)
    assert res.converged
    for k, tol in TOL.items():
        assert abs(res.parameters[k] / getattr(truth, k) - 1) < tol, k
    assert abs(res.impact_time_s[0] - t_true) < 0.1 / fs
