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
#: Records of the medium soil beside the three soils at the lowest accepted rate, 1 kHz.
N_LOWEST_RATE = 21


def _impact(seed):
    # unknown to the fit, and mostly between samples; but seed 0 lies on every rate's sample grid, and finer grids
    # hold more (5 kHz: 0, 32, 43; 10 kHz: 0, 5, 16, 32, 43), where the first sample after the impact holds the
    # damper's jump whole and a fitted impact time sticks to the grid point (the fit then beats linear theory)
    return 2.0e-3 + 0.37e-3 * (seed % 7) + 1e-5 * seed


_BATCHES: dict = {}


def _batch(fs):
    """Fits of the reference records at one rate: the three soils, plus seeds of the medium soil at 10 kHz
    (N_COVERAGE) and 1 kHz (N_LOWEST_RATE)."""
    if fs not in _BATCHES:
        recs = [reference_record(s, fs=fs, impact_time=_impact(i), seed=100 + i, offset=0.3 * (i - 1), name=k)
                for i, (k, s) in enumerate(SOILS.items())]
        extra = {10_000: N_COVERAGE, 1_000: N_LOWEST_RATE}.get(fs, 0)
        recs += [reference_record(SOILS["medium"], fs=fs, impact_time=_impact(i % 5), seed=i, offset=0.4,
                                  name=f"cov{i}") for i in range(extra)]
        _BATCHES[fs] = (recs, lf.fit_many(recs, soil=START, progress=False, chunk=len(recs)))
    return _BATCHES[fs]


# (a 25 kHz record is fitted to the same tolerances in test_fit_modes.py::test_short_pre_trigger_at_a_high_rate,
# and 1 kHz records below, to their reported sd; a 20 kHz case here took 43 s of CI for the code path of 10 kHz)
@pytest.mark.parametrize("fs", [5_000, 10_000])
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


def test_fit_many_on_a_cpu_gives_each_record_the_fit_of_fit():
    """fit_many runs each record with the single-record program of lf.fit on a CPU (threads, two here):
    the same numbers to the last bit, whichever thread fitted a record. The vmapped path that accelerators
    take (vmap=True, in chunks: 2 + 1 padded) gives the same optimum to the fit's tolerances."""
    recs, batch = _batch(5_000)
    singles = [lf.fit(r, soil=START) for r in recs]
    for a, b in zip(batch.results, singles):
        assert a.parameters == b.parameters and a.std == b.std and a.rms_residual == b.rms_residual
    vmapped = lf.fit_many(recs, soil=START, progress=False, vmap=True, chunk=2)
    for a, b in zip(vmapped.results, singles):
        assert a.converged and b.converged
        for k, v in b.parameters.items():
            assert a.parameters[k] == pytest.approx(v, rel=1e-5, abs=1e-12), k
    with pytest.raises(lf.LFWDError, match=r"^workers: must be an integer >= 1 or None, got 0$"):
        lf.fit_many(recs, soil=START, workers=0)
    with pytest.raises(lf.LFWDError, match=r"^chunk: must be an integer >= 1, got 0$"):
        lf.fit_many(recs, soil=START, chunk=0)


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


def _reference_figures(soil, device=None):
    """s_max [mm], Evd [MN/m^2] and s/v [ms] of one drop from rest by the event-located reference solver."""
    from conftest import ref_params
    from reference import reference_solution

    device = lf.Device() if device is None else device
    sol = reference_solution(ref_params(device, soil), np.linspace(0.0, 0.06, 61), duration=0.06)
    s = sol["s_max"]
    return {"s_max_mm": s * 1e3, "Evd_MN_m2": 1.5 * device.plate_radius * 0.1e6 / s / 1e6,
            "s_over_v_ms": s / sol["vp_max"] * 1e3}


def test_the_fitted_models_evd_and_its_interval_against_the_reference_solver():
    """FitResult.evaluation: s_max, Evd and s/v of a drop from rest of the fitted model. Over the 45 records of
    the medium soil their 95 % intervals (delta method from the parameters' covariance) hold the reference
    solver's figures of the true soil at the nominal rate, and the figures scatter as their intervals say;
    for the three soils at 5 kHz they lie within 3 of their sd of the truth's."""
    _, batch = _batch(10_000)
    truth = _reference_figures(SOILS["medium"])
    fits = batch.results[len(SOILS):]
    for k, x in truth.items():
        inside = [r.evaluation["ci95"][k][0] <= x <= r.evaluation["ci95"][k][1] for r in fits]
        assert 0.84 <= np.mean(inside) <= 1.0, (k, np.mean(inside))
        vals = np.log([r.evaluation[k] for r in fits])
        half = np.median([np.log(r.evaluation["ci95"][k][1] / r.evaluation["ci95"][k][0]) / 2 for r in fits])
        assert 0.6 < np.std(vals) / (half / 1.97) < 1.5, k  # t = 1.97 at ~420 degrees of freedom
    _, batch5 = _batch(5_000)
    for (name, soil), res in zip(SOILS.items(), batch5.results):
        ref = _reference_figures(soil)
        for k, x in ref.items():  # within 3 sd: 1.5 half-widths of the interval (0.24-0.44 % off, measured)
            lo, hi = res.evaluation["ci95"][k]
            assert abs(math.log(x / res.evaluation[k])) < 1.5 * math.log(hi / lo) / 2, (name, k)
            assert abs(x / res.evaluation[k] - 1) < 0.01, (name, k)
        assert res.summary_dict()["evaluation"]["Evd_MN_m2"] == res.evaluation["Evd_MN_m2"]
        assert "fitted model, one drop from rest: s_max = " in res.summary()
    # the figures are those of lf.run_reduced for the fitted soil (its own simulation, at 1e-5 s)
    res = batch5.results[1]
    fig = lf.run_reduced(res.device, res.soil, lf.Options(dt=1e-5, duration=0.06))
    for k in inverse.EVALUATION_FIGURES:
        assert res.evaluation[k] == pytest.approx(float(fig[k][0]), rel=1e-8), k


def test_lowest_rate_recovers_the_soil_with_honest_intervals():
    """At 1 kHz (records.MIN_RATE_HZ) the contact pulse holds 15-20 samples: the moduli are less sharply
    determined than at 10 kHz (E_dyn_l to about 1 % instead of 0.3 %), but the estimates are unbiased and the
    reported sd are their scatter. 24 records (the three soils and 21 seeds of the medium one): every
    estimate within 4 sd of the truth, the z-scores' mean near 0 and their RMS near 1 for each parameter."""
    recs, batch = _batch(1_000)
    truths = list(SOILS.values()) + [SOILS["medium"]] * N_LOWEST_RATE
    assert all(r is not None and r.converged for r in batch.results)
    z = np.array([[(r.parameters[k] - getattr(t, k)) / r.std[k] for k in TOL] for r, t in zip(batch.results, truths)])
    assert np.all(np.abs(z) < 4.0), z
    # the mean of 24 standard normals has sd 0.2; the RMS of 24 lies in [0.7, 1.3] with ~99 % probability
    assert np.all(np.abs(z.mean(axis=0)) < 0.6), z.mean(axis=0)
    assert np.all((0.65 < np.sqrt(np.mean(z**2, axis=0))) & (np.sqrt(np.mean(z**2, axis=0)) < 1.4)), z
    sd = np.median([[r.std[k] / r.parameters[k] for k in TOL] for r in batch.results], axis=0)
    assert np.all(sd < [0.02, 0.04, 0.05]), sd  # still informative: E_dyn_l to ~1 %, K_p to ~2 %
    for i in range(len(SOILS)):
        assert abs(batch.results[i].impact_time_s[0] - _impact(i)) < 0.1 / 1_000
    with pytest.raises(lf.RecordError, match="below the 1000 Hz minimum"):
        lf.Record(time=np.arange(400) / 990.0, channels={"plate_acceleration_m_s2": np.zeros(400)})


def _gradient_point(p):
    """A point off the optimum of a 5 kHz acceleration fit (log moduli, impact time, offset) and the
    central-difference steps of its unknowns, for the gradient checks here and in test_fit_modes.py."""
    u = jnp.asarray(np.concatenate([np.log([7e7, 1.5e8, 1.1e8]), [p.t_imp0[0] + 1e-4], [0.2]]))
    return u, np.array([1e-5, 1e-5, 1e-5, 1e-8, 1e-4])


def test_loss_gradient_matches_finite_differences():
    rec = reference_record(SOILS["medium"], fs=5_000, impact_time=_impact(3), seed=7)
    p = inverse.prepare(rec, soil=START)
    spec, obs = p.spec, inverse._obs(p)

    def loss(u):
        r = inverse._residual(spec, u, obs, p.soil, p.device)
        return 0.5 * jnp.sum(r * r)

    u, steps = _gradient_point(p)
    # the gradient as the fit takes it, J^T r from its own forward-mode Jacobian (a plain jax.jacfwd of the
    # loss compiles in 37 s instead of about 15 on the slow host of 2026-12-21: inverse._residual_and_jacobian)
    r, J = jax.jit(lambda u: inverse._residual_and_jacobian(spec, u, obs, p.soil, p.device))(u)
    g = np.asarray(J).T @ np.asarray(r)
    f = jax.jit(loss)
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


#: A precompressed, damped buffer: the plate acceleration jumps at the impact (by (k z0pre + c v1) / M), so
#: the 10 % crossing is the first sample after it, where the first guess assumes a few tenths of a ms later.
JUMP_DEVICE = lf.Device(drop_mass=13.47, plate_mass=16.85, drop_height=0.4445, buffer_stiffness=8.28e5,
                        buffer_damping=588.0, buffer_precompression=1e-3)


def test_chain_started_two_intervals_early_walks_on_past_an_inner_minimum():
    """From the first guess, two sample intervals early on this record, the chain's first trial finds the
    next interval better but its minimum there inside the interval (0.69 of it, not at the far edge, with
    E_dyn 13 % low): the trial must walk on into the interval of the truth (it stopped there, R^2 0.82)."""
    truth = lf.Cone(E_dyn=9.484e7, poisson=0.228, density=2175.0)
    fs, t_true = 6_000.0, 5.971e-3
    rec = reference_record(truth, fs=fs, impact_time=t_true, seed=0, device=JUMP_DEVICE, name="jump")
    p = inverse.prepare(rec, soil=lf.Cone(E_dyn=1e8, poisson=0.228, density=2175.0), device=JUMP_DEVICE)
    T, P = p.spec.T, p.spec.n_theta
    t_rel = t_true - p.t_start[0]
    assert math.floor(t_rel / T) - math.floor(p.t_imp0[0] / T) == 2  # the case: the guess two intervals early
    start = np.array([[math.log(1e8), p.t_imp0[0], 0.5]])
    out = inverse._levenberg_marquardt(p.spec, jnp.asarray(start), inverse._obs(p), p.soil, p.device,
                                       jnp.asarray(p.lo), jnp.asarray(p.hi))
    assert int(out["code"][0]) in inverse._CONVERGED_CODES
    assert math.floor(float(out["u"][0, P]) / T) == math.floor(t_rel / T)
    assert abs(math.exp(float(out["u"][0, 0])) / truth.E_dyn - 1) < 0.01
    sigma = 0.01 * np.max(np.abs(rec.channels["plate_acceleration_m_s2"] - 0.5))
    assert math.sqrt(2.0 * float(out["cost"][0]) / float(out["m"][0])) < 1.15 * sigma


@pytest.mark.parametrize("case", [
    (dict(E_dyn_l=5.512e7, E_dyn_u=7.168e7, poisson=0.31, density=1994.0),
     dict(drop_mass=9.466, plate_mass=18.83, drop_height=0.511, buffer_stiffness=4.039e5, buffer_damping=572.5),
     3.889e-3, 1),
    (dict(E_dyn_l=1.115e8, E_dyn_u=2.449e8, poisson=0.396, density=1790.0),
     dict(drop_mass=8.788, plate_mass=13.05, drop_height=0.6334, buffer_stiffness=4.198e5, buffer_damping=580.1),
     4.851e-3, 5),
], ids=["two_intervals", "on_a_sample_time"])
def test_impact_intervals_after_the_first_guess_is_found_by_the_design(case):
    """The same kind of device at 5 kHz: the first guess lies on the sample time two intervals before the
    impact, and a chain started there stays at the near edge of its interval, pulled away from the truth
    (E_dyn_l 15-16 % low, R^2 0.71-0.82). The design tries each start at whole-interval shifts of the impact
    time (inverse.DESIGN_SHIFT_S), so the chains start in the right interval: at its centre, since the
    guess moved by whole intervals lies on a sample time, and rounding put it into the interval before
    (the second case)."""
    soil_kw, dev_kw, t_true, seed = case
    truth = lf.SawTooth(**soil_kw)
    device = dataclasses.replace(JUMP_DEVICE, **dev_kw)
    fs = 5_000.0
    rec = reference_record(truth, fs=fs, impact_time=t_true, seed=seed, device=device, name="jump5k")
    start = lf.SawTooth(E_dyn_l=1e8, E_dyn_u=2e8, poisson=soil_kw["poisson"], density=soil_kw["density"])
    res = lf.fit(rec, soil=start, device=device)
    assert res.converged and res.r_squared > 0.99, res.warnings
    assert abs(res.impact_time_s[0] - t_true) < 0.1 / fs
    for k in ("E_dyn_l", "E_dyn_u"):
        assert abs(res.parameters[k] - getattr(truth, k)) < 3 * res.std[k], k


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
    with pytest.raises(lf.ParameterError, match="^drop: must be an integer in"):  # the keyword, in Python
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
