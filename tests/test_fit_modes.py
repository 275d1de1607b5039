"""Back-calculation, second half: other channels and soil models, starting values from the record alone,
failed fits, the first-order stage, batches with broken records, band-limited records, the load-driven mode
and pre-triggers. The records are made by tests/reference.py, as in test_fit.py (whose soils, start and
tolerances these share). A separate file so that the two test workers can share the fit tests.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

import lfwd_jax as lf
from lfwd_jax import inverse
from records_ref import device_chain as _device_chain, reference_record
from test_fit import SOILS, START, TOL, _gradient_point, _impact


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
    """A near field 250 x stiffer than the cone is hard to tell from an infinitely stiff one. Its node needs fine
    steps: the fit, at 1e-4 s by default, is made again at 2e-5 s; a dt_max the user gives is kept, with a warning."""
    truth = lf.NearField(E_dyn=8e7, K_p=5e9)
    rec = reference_record(truth, fs=5_000, seed=2, name="stiff_nearfield")
    start = lf.NearField(E_dyn=1e8, K_p=1e9)
    res = lf.fit(rec, soil=start, bounds={"K_p": (1e7, 1e11)})
    assert res.step_refined and res.step_s == pytest.approx(2e-5, rel=1e-12)  # 5 kHz: 10 substeps
    assert res.summary_dict()["step_refined"] is True and "steps of 2e-05 s" in res.summary()
    assert res.step_reason == res.summary_dict()["step_reason"] == "stiff near field"
    assert abs(res.parameters["E_dyn"] / 8e7 - 1) < 0.01
    assert any("K_p" in w and "poorly determined" in w for w in res.warnings)
    assert not any("stiff near field" in w for w in res.warnings)  # the step is fine enough now
    lo, hi = res.ci95["K_p"]
    assert lo < 5e9 < hi and hi / lo > 2
    assert 1e7 <= lo and hi <= 1e11  # an interval ends at the bounds
    batch = lf.fit_many([rec], soil=start, bounds={"K_p": (1e7, 1e11)}, progress=False)  # the same programs
    assert batch.results[0].step_refined and batch.rows()[0]["step_s"] == pytest.approx(2e-5, rel=1e-12)
    assert batch.results[0].parameters == res.parameters
    assert "steps of 2e-05 s (stiff near field)" in batch.summary()
    coarse = lf.fit(rec, soil=start, bounds={"K_p": (1e7, 1e11)}, dt_max=1e-4)  # given: kept, and warned about
    assert not coarse.step_refined and coarse.step_s == pytest.approx(1e-4, rel=1e-12)
    assert any("stiff near field" in w and "dt_max <= 2e-05" in w for w in coarse.warnings)


def test_which_fits_are_made_again_with_finer_steps():
    """inverse._refit_step on estimates (no fit): a stiff near field gets 2e-5 s; a soil whose stiffest mode
    the default 0.1 ms step does not resolve gets the largest step that lf.check_inputs accepts for it; neither
    where dt_max was given, in the load-driven mode (its own substeps) or where the step is already fine. A start
    that stiff sets the finer step before the fit (inverse.prepare)."""
    from types import SimpleNamespace as NS

    def prepared(step=1e-4, auto=True, driven=False):
        return NS(auto_step=auto, spec=NS(step=step, driven=driven, options=lambda: lf.Options(dt=step, duration=0.04)))

    def estimate(soil, r_squared=0.99):
        return NS(soil=soil, device=lf.Device(), r_squared=r_squared)

    medium = lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7)
    assert inverse._refit_step(estimate(medium), prepared()) is None
    stiff_nf = lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=1e11)
    assert inverse._refit_step(estimate(stiff_nf), prepared()) == (2e-5, "stiff near field")
    assert inverse._refit_step(estimate(stiff_nf), prepared(step=2e-5)) is None
    stiff = lf.SawToothNearField(E_dyn_l=2e9, E_dyn_u=3e9, K_p=1e10)  # K_p about 10 K: only the soil is stiff
    with pytest.raises(lf.ParameterError, match="stiffest mode"):
        lf.check_inputs(lf.Device(), stiff, lf.Options(dt=1e-4, duration=0.04))
    step, reason = inverse._refit_step(estimate(stiff), prepared())
    assert reason == "stiff soil" and 0.5e-4 < step < 1e-4
    lf.check_inputs(lf.Device(), stiff, lf.Options(dt=step, duration=0.04))  # accepted
    with pytest.raises(lf.ParameterError):
        lf.check_inputs(lf.Device(), stiff, lf.Options(dt=step * 1.01, duration=0.04))  # the largest such step
    for p in (prepared(auto=False), prepared(step=2e-5, driven=True)):
        assert inverse._refit_step(estimate(stiff), p) is None and inverse._refit_step(estimate(stiff_nf), p) is None
    for r2 in (0.0, -3.0, float("nan")):  # a failed fit, which explains none of its record, is not made again
        assert inverse._refit_step(estimate(stiff, r2), prepared()) is None
        assert inverse._refit_step(estimate(stiff_nf, r2), prepared()) is None
    # a start that stiff is fitted at the finer step from the outset (10 kHz: 2 substeps), unless dt_max is given
    rec = reference_record(stiff, fs=10_000, seed=1, name="stiff_soil")
    p = inverse.prepare(rec, soil=stiff)
    assert p.step_reason == "stiff soil" and p.spec.step == pytest.approx(5e-5, rel=1e-12)
    lf.check_inputs(lf.Device(), stiff, p.spec.options())
    assert inverse.prepare(rec, soil=medium).spec.step == pytest.approx(1e-4, rel=1e-12)
    with pytest.raises(lf.ParameterError, match="dt_max: the starting soil"):
        inverse.prepare(rec, soil=stiff, dt_max=1e-4)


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
    # its estimate needs finer steps (a fit that explained the record would be made again), but a failed fit is
    # not: it was the second of two compiled programs, and could only fail again
    p = inverse.prepare(rec, soil=START)
    assert inverse._refit_step(dataclasses.replace(res, r_squared=0.5), p) is not None
    assert inverse._refit_step(res, p) is None and not res.step_refined


def test_optax_first_order_stage():
    import optax

    truth = SOILS["medium"]
    rec = reference_record(truth, fs=5_000, impact_time=_impact(1), seed=4, name="optax")
    res = lf.fit(rec, soil=START, first_order=optax.adam(2e-2), first_order_steps=20)
    assert res.converged, res.message
    for k, tol in TOL.items():
        assert abs(res.parameters[k] / getattr(truth, k) - 1) < tol, k


def test_a_new_optimiser_object_for_the_same_fit_is_warned_about():
    """optax compares optimisers by identity, so a new one is a new compiled program: say so."""
    import warnings

    import optax

    rec = reference_record(SOILS["medium"], fs=5_000, impact_time=_impact(1), seed=4, name="optax")
    opt = optax.adam(2e-2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inverse.prepare(rec, soil=START, first_order=opt, first_order_steps=5)
        inverse.prepare(rec, soil=START, first_order=opt, first_order_steps=5)  # the same object: no warning
        inverse.prepare(rec, soil=START, first_order=optax.adam(2e-2), first_order_steps=6)  # another setting
    with pytest.warns(UserWarning, match="first_order: a new optimiser object compiles the fit again"):
        inverse.prepare(rec, soil=START, first_order=optax.adam(2e-2), first_order_steps=5)


def test_first_order_step_follows_the_cost_gradient():
    """One optax update inside a Levenberg-Marquardt chain: plain gradient descent (optax.sgd) on cost / cost(start)
    in the scaled variables x = u / scale moves u by -lr scale^2 grad(cost) / cost(start), with the gradient from
    central differences of the residual (the chain takes it as J^T r from its own forward-mode evaluation)."""
    import jax
    import jax.numpy as jnp
    import optax

    lr, steps = 1e-3, 3
    rec = reference_record(SOILS["medium"], fs=5_000, impact_time=_impact(3), seed=7)
    p = inverse.prepare(rec, soil=START, first_order=optax.sgd(lr), first_order_steps=steps)
    spec, obs = p.spec, inverse._obs(p)
    lo, hi = jnp.asarray(p.lo), jnp.asarray(p.hi)
    u0, h = _gradient_point(p)
    chain = inverse._lm_chain(spec, obs, p.soil, p.device, lo, hi)
    init, body = chain.init, chain.body
    start, after = jax.jit(lambda u: (lambda s: (s, body(s)))(body(init(u))))(u0)

    def cost(u):
        r = inverse._residual(spec, u, obs, p.soil, p.device)
        return 0.5 * jnp.sum(r * r)

    f = jax.jit(cost)
    grad = np.array([(f(u0 + e) - f(u0 - e)) / (2 * e[i]) for i, e in enumerate(np.diag(h))])
    c0 = float(f(u0))
    assert float(start["cost"]) == pytest.approx(c0, rel=1e-12)  # the start's evaluation, no step
    scale = np.asarray(spec.scale())
    expected = np.asarray(u0) - lr * scale**2 * grad / c0
    assert np.all((expected > np.asarray(lo)) & (expected < np.asarray(hi)))  # no bound in the way
    moved = np.asarray(after["u"]) - np.asarray(u0)
    np.testing.assert_allclose(moved, expected - np.asarray(u0), rtol=1e-3, atol=1e-6 * np.max(np.abs(moved)))
    assert int(after["fo_left"]) == steps - 1 and int(after["it"]) == 0 and int(after["code"]) == 0
    assert float(after["cost"]) < c0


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
    with pytest.raises(lf.ParameterError, match="^parameters: unknown parameter"):
        lf.fit_many(files, soil=START, parameters="E_dyn_l,nonsense", progress=False)


#: What a band-limited record of _chain_record holds: its column, and where the sensor noise entered.
CHAIN_CHANNELS = {"acceleration": ("plate_acceleration_m_s2", "plate_acceleration_m_s2"),
                  "velocity": ("plate_velocity_m_s", "plate_velocity_m_s"),  # a geophone's
                  "device-velocity": ("plate_velocity_m_s", "plate_acceleration_m_s2")}


def _chain_record(truth, fs, seed, noise="before", channel="acceleration", sensor_seed=None, name=None):
    """A reference-solver record (impact time _impact(seed)) through the device's 8-100 Hz chain
    (_device_chain), with 1 % of the peak as noise: ``noise`` "before" the chain (sensor noise, drawn with
    ``sensor_seed``, default 300 + seed), "after" it (independent, default_rng(seed)) or "mix" (both).
    ``channel`` (CHAIN_CHANNELS): the acceleration; a geophone's velocity; or "device-velocity", the
    acceleration through the chain and then integrated from rest by scipy's cumulative trapezoid, as a device
    makes its velocity."""
    column, sensed = CHAIN_CHANNELS[channel]
    raw = reference_record(truth, fs=fs, impact_time=_impact(seed), seed=300 + seed if sensor_seed is None else sensor_seed,
                           offset=0.0, channels=(sensed,), noise=0.0 if noise == "after" else 0.01, name=name)
    y = _device_chain(raw.channels[sensed], fs)
    if channel == "device-velocity":
        y = cumulative_trapezoid(y, dx=1.0 / fs, initial=0.0)  # the record starts at rest, before the impact
    if noise in ("after", "mix"):
        y = y + 0.01 * np.max(np.abs(y)) * np.random.default_rng(seed).standard_normal(len(y))
    return lf.Record(raw.time, {column: y}, name=raw.name, metadata={"band_limit_hz": "8, 100"})


def test_band_limited_record_is_fitted_through_the_same_filter():
    """The record went through the device's 8-100 Hz chain (scipy's Butterworth sections, not ours)."""
    truth = SOILS["medium"]
    fs = 5_000.0
    clean = reference_record(truth, fs=fs, impact_time=_impact(3), noise=0.0, offset=0.0, name="clean")
    x = clean.channels["plate_acceleration_m_s2"]
    y = _device_chain(x, fs)
    y = y + 0.01 * np.max(np.abs(y)) * np.random.default_rng(8).standard_normal(len(y))
    rec = lf.Record(clean.time, {"plate_acceleration_m_s2": y}, name="band_limited",
                    metadata={"band_limit_hz": "8, 100"})
    res = lf.fit(rec, soil=START)  # band_limit="record": the metadata says the chain filters
    assert res.converged and res.band == (8.0, 100.0)
    assert abs(res.parameters["E_dyn_l"] / truth.E_dyn_l - 1) < 0.02
    # ignoring the filter fits much worse (its K_p runs to the bound; at the default dt_max the fit would be made
    # again with finer steps for that stiff near field, 35 s more of this test for the same contrast)
    raw = lf.fit(rec, soil=START, band_limit=None, dt_max=1e-4)
    assert raw.rms_residual > 3 * res.rms_residual


def test_noise_that_went_through_the_filter_widens_the_intervals_to_its_scatter():
    """Sensor noise before the device's 8-100 Hz chain comes out of it coloured: neighbouring residuals are
    correlated over tens of samples, and the independent-noise covariance made the intervals 4-6 times too
    narrow (the estimates scattered over seeds 4-6 x their reported sd, the 95 % intervals held the truth in
    about a third of the fits). With the chain's noise model (inverse.chain_noise: all of the variance found to
    be filtered) and Student's t for its few degrees of freedom, the intervals must match the scatter over 16
    noise seeds and cover the truth at about the nominal rate (scatter 1.03-1.12 x the sd, 15 of 16 covered;
    with the residuals' AR model, used until 2026-12-24, 1.0-1.34 x and 14 of 16)."""
    truth, fs = SOILS["medium"], 5_000.0
    recs = [_chain_record(truth, fs, seed, name=f"coloured{seed}") for seed in range(16)]  # noise through the filter
    fits = lf.fit_many(recs, soil=START, progress=False, chunk=len(recs)).results
    assert all(r is not None and r.converged for r in fits)
    noise = [r.residual_noise for r in fits]
    assert all(x["chain_fraction"] > 0.75 and x["interval_factor"] > 2 and x["dof"] < 20 for x in noise)
    assert np.median([x["chain_fraction"] for x in noise]) > 0.93  # all of the noise went through the filter
    assert "noise through the band limit" in fits[0].summary()
    for k in TOL:
        vals = np.array([r.parameters[k] for r in fits])
        sd = np.median([r.std[k] for r in fits])
        inside = np.mean([r.ci95[k][0] <= getattr(truth, k) <= r.ci95[k][1] for r in fits])
        assert 0.6 < np.std(vals) / sd < 1.6, (k, np.std(vals) / sd)
        assert inside >= 0.8, (k, inside)  # binomial(16, 0.95): 13 of 16 is 2.6 sd below the mean


def test_noise_before_and_after_the_filter_is_told_apart():
    """Sensor noise before the chain and as much independent noise after it (1 % of the peak each, 5 kHz, 16
    seeds). The residuals' AR model alone (until 2026-12-24) made these intervals up to 1.9 times too narrow:
    the estimates scattered 1.33-1.87 times their sd and the intervals held the truth in 10-13 of 16 fits,
    because the band-limited part, most of which the fit absorbs, hardly shows in the residuals. The chain's
    noise model (inverse.chain_noise) finds the filtered share of the variance and gives honest intervals."""
    truth, fs = SOILS["medium"], 5_000.0
    recs = [_chain_record(truth, fs, seed, noise="mix", name=f"mixed{seed}") for seed in range(16)]
    fits = lf.fit_many(recs, soil=START, progress=False, chunk=len(recs)).results
    assert all(r is not None and r.converged for r in fits)
    share = np.median([r.residual_noise["chain_fraction"] or 0.0 for r in fits])
    assert 0.05 < share < 0.5, share  # of the variance; the filtered noise varies less from sample to sample
    for k in TOL:
        vals = np.array([r.parameters[k] for r in fits])
        sd = np.median([r.std[k] for r in fits])
        inside = np.mean([r.ci95[k][0] <= getattr(truth, k) <= r.ci95[k][1] for r in fits])
        assert 0.6 < np.std(vals) / sd < 1.5, (k, np.std(vals) / sd)
        assert inside >= 0.8, (k, inside)


def test_residual_noise_model_against_known_processes():
    """residual_autocorrelation: independent noise gives order 0; an AR(2) process (a damped oscillation of
    the noise, as a band-pass makes) gives its theoretical autocorrelation. correlated_information equals
    J^T R J with the dense Toeplitz R, over several drops and a mask."""
    rng = np.random.default_rng(11)
    white = rng.standard_normal((2, 600))
    mask = np.ones((2, 600), bool)
    mask[:, :50] = False
    order, rho = inverse.residual_autocorrelation(white, mask)
    assert order == 0 and rho[0] == 1.0 and not np.any(rho[1:])
    a1, a2 = 1.5, -0.8  # x_t = a1 x_(t-1) + a2 x_(t-2) + e_t
    e = rng.standard_normal(40_000)
    x = np.zeros_like(e)
    for t in range(2, len(e)):
        x[t] = a1 * x[t - 1] + a2 * x[t - 2] + e[t]
    order, rho = inverse.residual_autocorrelation(x[1000:].reshape(3, -1), np.ones((3, 13_000), bool))
    theory = np.zeros(40)
    theory[0], theory[1] = 1.0, a1 / (1 - a2)
    for k in range(2, 40):
        theory[k] = a1 * theory[k - 1] + a2 * theory[k - 2]
    assert order >= 2 and np.max(np.abs(rho[:40] - theory)) < 0.03
    n, drops = 90, 3
    J = rng.standard_normal((drops * n, 4))
    rho = 0.9 ** np.arange(n) * np.cos(0.4 * np.arange(n))
    R = rho[np.abs(np.subtract.outer(np.arange(n), np.arange(n)))]
    dense = sum(J[d * n:(d + 1) * n].T @ R @ J[d * n:(d + 1) * n] for d in range(drops))
    assert np.allclose(inverse.correlated_information(J, drops, rho), dense, rtol=1e-12, atol=1e-9)


def _linear_fit_setup(n=400, drops=2, fs=5_000.0):
    """A linear least-squares problem shaped like a fit's: a pulse and a 30 Hz wave shared by the drops, an
    offset and a slope per drop, the first 30 samples of each drop not fitted."""
    t = np.arange(n) / fs
    mask = np.ones((drops, n), bool)
    mask[:, :30] = False
    J = np.zeros((drops, n, 2 + 2 * drops))
    for d in range(drops):
        J[d, :, 0] = np.exp(-((t - 0.02) / 0.006) ** 2) * (1 + d)
        J[d, :, 1] = np.sin(2 * np.pi * 30 * t) * (t > 0.01)
        J[d, :, 2 + 2 * d], J[d, :, 3 + 2 * d] = 1.0, t
    J = (J * mask[:, :, None]).reshape(drops * n, -1)
    G = np.linalg.inv(J.T @ J)
    P = np.diag(mask.ravel().astype(float)) - J @ G @ J.T  # the residual maker
    return J, G, P, mask


@pytest.mark.parametrize("a, b", [(1.0, 0.2), (0.0, 1.0)])
def test_chain_noise_moments_and_degrees_of_freedom_against_monte_carlo(a, b):
    """Noise of covariance a R_f + b I (R_f: white noise through the 8-100 Hz chain at 5 kHz) in a linear fit:
    the moment estimate of (a, b) from the residuals (inverse.chain_noise) is unbiased over 600 draws, although
    the residuals' own variance is smaller than a + b (the fit absorbs a share of the band-limited noise),
    and Satterthwaite's degrees of freedom (inverse.effective_dof) give the scatter of the residuals' sum of
    squares, var(SSR) = 2 E[SSR]^2 / nu. Independent noise gives nu = N - p exactly."""
    rng = np.random.default_rng(5)
    n, drops = 400, 2
    J, G, P, mask = _linear_fit_setup(n, drops)
    rho_f = lf.sensor.noise_autocorrelation(5_000.0, lf.BandLimit(8.0, 100.0), n)
    chol = np.linalg.cholesky(rho_f[np.abs(np.subtract.outer(np.arange(n), np.arange(n)))] + 1e-12 * np.eye(n))
    est, ssr = [], []
    for _ in range(600):
        e = math.sqrt(a) * (chol @ rng.standard_normal((n, drops))).T.ravel() + math.sqrt(b) * rng.standard_normal(drops * n)
        r = P @ e
        est.append(inverse.chain_noise(r.reshape(drops, n), J, mask, G, rho_f))
        ssr.append(r @ r)
    est, ssr = np.array(est), np.array(ssr)
    assert abs(est[:, 0].mean() - a) < 0.05 * (a + b) and abs(est[:, 1].mean() - b) < 0.02 * (a + b), est.mean(axis=0)
    if a > 0:
        assert ssr.mean() < 0.95 * (a + b) * mask.sum()  # the fit absorbed a share of the noise
    rho = (a * rho_f + b * (np.arange(n) == 0)) / (a + b)
    nu = inverse.effective_dof(J, mask, G, rho)
    assert abs(nu / (2 * ssr.mean() ** 2 / ssr.var()) - 1) < 0.2, (nu, 2 * ssr.mean() ** 2 / ssr.var())
    white = inverse.effective_dof(J, mask, G, (np.arange(n) == 0).astype(float))
    assert white == pytest.approx(mask.sum() - J.shape[1], rel=1e-12)


@pytest.mark.parametrize("integrated, a, b", [(False, 1.0, 0.2), (True, 1.0, 0.1)])
def test_restricted_likelihood_estimates_the_noise_variances(integrated, a, b):
    """In the linear fit above, noise of covariance a R_f + b I, R_f the 8-100 Hz chain's (or the chain's
    followed by a device's integration): the restricted likelihood's (a, b) (noise_shape_likelihood with mix,
    what the fit's intervals use) are unbiased over 100 draws, and scatter less than the moment equations'
    (chain_noise), which see the residuals' autocovariance at a few lags only."""
    rng = np.random.default_rng(11)
    n, drops, fs = 400, 2, 5_000.0
    J, G, P, mask = _linear_fit_setup(n, drops, fs)
    rho_f = lf.sensor.noise_autocorrelation(fs, lf.BandLimit(8.0, 100.0), n, integrated=integrated)
    chol = np.linalg.cholesky(rho_f[np.abs(np.subtract.outer(np.arange(n), np.arange(n)))] + 1e-12 * np.eye(n))
    reml, moments = [], []
    for _ in range(100):
        e = math.sqrt(a) * (chol @ rng.standard_normal((n, drops))).T.ravel() + math.sqrt(b) * rng.standard_normal(drops * n)
        r = (P @ e).reshape(drops, n)
        reml.append(inverse.noise_shape_likelihood(r, J, mask, rho_f, mix=True)[1:])
        moments.append(inverse.chain_noise(r, J, mask, G, rho_f))
    assert inverse.chain_noise_shape(r, J, mask, G, [rho_f], by_likelihood=(0,))[1:] == pytest.approx(reml[-1])
    reml, moments = np.array(reml), np.array(moments)
    se = reml.std(axis=0) / math.sqrt(len(reml))
    assert np.all(np.abs(reml.mean(axis=0) - [a, b]) < 3 * se + 0.02 * np.array([a, b])), (reml.mean(axis=0), se)
    assert reml[:, 0].std() < moments[:, 0].std(), (reml[:, 0].std(), moments[:, 0].std())


def test_noise_shape_is_told_apart_by_the_restricted_likelihood():
    """In the linear fit above, noise that went through the 8-100 Hz chain and noise that was integrated after it
    (a device's velocity from its accelerometer), each with independent noise added (10 % of its variance):
    inverse.noise_shape_likelihood prefers the shape that made the noise in every one of 20 draws, and
    chain_noise_shape returns it with its (a, b). (The moment equations' misfit, tried first, chose the right
    shape for 8 of 16 device-integrated and 13 of 16 geophone records like those of the next test.)"""
    rng = np.random.default_rng(8)
    n, drops, fs = 400, 2, 5_000.0
    J, G, P, mask = _linear_fit_setup(n, drops, fs)
    band = lf.BandLimit(8.0, 100.0)
    shapes = [lf.sensor.noise_autocorrelation(fs, band, n), lf.sensor.noise_autocorrelation(fs, band, n, integrated=True)]
    lags = np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    chols = [np.linalg.cholesky(rho[lags] + 1e-12 * np.eye(n)) for rho in shapes]
    for draw in range(20):
        truth = draw % 2
        e = (chols[truth] @ rng.standard_normal((n, drops))).T.ravel() + math.sqrt(0.1) * rng.standard_normal(drops * n)
        r = (P @ e).reshape(drops, n)
        ll = [inverse.noise_shape_likelihood(r, J, mask, rho) for rho in shapes]
        assert np.argmax(ll) == truth and abs(ll[1] - ll[0]) > 5, (draw, ll)
        i, a, b = inverse.chain_noise_shape(r, J, mask, G, shapes)
        assert i == truth and (a, b) == inverse.chain_noise(r, J, mask, G, shapes[truth])
    assert inverse.chain_noise_shape(r, J, mask, G, shapes[:1])[0] == 0  # one shape: nothing to compare


def test_low_rate_velocity_behind_a_steep_low_pass_finds_the_impact_and_the_minimum():
    """A geophone's velocity at 2 kHz through 4-150 Hz Butterworth sections of order 4 (scipy's): the low-pass
    delays the record's 10 % crossing by about its group delay (2.7 ms), so the first guess of the impact
    time lay 1.6-2.6 ms late, beyond the 0.7 ms that the design tried earlier. From there the chains crawled
    along a curved valley (the impact time against E_dyn_u and K_p) and their stop tests passed on a
    millionth of relative decrease per step, far from the minimum (the undamped Gauss-Newton model still
    promised 92-99 % of the cost): 6 of 12 such records were reported converged at R^2 0.986-0.988, E_dyn_u
    5-7 times the truth and the impact 0.86-1.01 ms late, R^2 0.99996 at the truth. Now the design also tries
    the low-pass's delay earlier (sensor.lowpass_delay), and such a chain does not stop there. Three of
    those six records (the 2nd, 6th and 8th of that draw)."""
    truth, fs, chan = SOILS["stiff"], 2_000.0, "plate_velocity_m_s"
    band = lf.BandLimit(4.0, 150.0, 4)
    draws = 2.0e-3 + 2.5e-3 * np.random.default_rng(99).random(12)
    recs, imps = [], []
    for i in (1, 5, 7):
        raw = reference_record(truth, fs=fs, impact_time=draws[i], seed=700 + i, offset=0.0, channels=(chan,), name=f"v{i}")
        recs.append(lf.Record(raw.time, {chan: _device_chain(raw.channels[chan], fs, band.low_hz, band.high_hz, band.order)}, name=raw.name))
        imps.append(draws[i])
    for res, t_imp in zip(lf.fit_many(recs, soil=START, channel=chan, band_limit=band, progress=False).results, imps):
        assert res.converged, res.message
        assert res.r_squared > 0.9999, res.r_squared
        assert abs(res.impact_time_s[0] - t_imp) < 0.2 / fs
        for k in TOL:
            assert abs(res.parameters[k] - getattr(truth, k)) < 3 * res.std[k], (res.record, k)


def test_low_rate_acceleration_behind_a_steep_low_pass_reaches_the_minimum():
    """2 kHz acceleration records through 4-150 Hz Butterworth sections of order 4 (scipy's), where two rules
    of the chains had left the fit away from its minimum:

    - stiff soil: one chain converged at a wrong minimum (cost 1.94, K_p at its upper bound); another, still
      descending at 3.05, was dropped at once because the undamped Gauss-Newton model of its position
      promised no less than 1.94. The fit ended at R^2 0.99789, E_dyn_l and E_dyn_u 3.3 and 6.2 sd (14 and
      23 %) low, the impact half a sample early. Run on, that chain reached the minimum (0.20, R^2 0.99978:
      the noise through the chain at 2 kHz) in 7 iterations. Now a chain is dropped only after
      inverse.DROP_PATIENCE such iterations in a row.
    - a softer drawn soil: three chains stopped at an interval's edge half a sample from the minimum beyond
      it, and the trial across that edge was not made because a rejected step had crossed it (to a worse
      point); the fit ended at a kink of the cost (R^2 0.99964, the moduli 3-4 % low). Now the trial is made.
    """
    fs, chan, band = 2_000.0, "plate_acceleration_m_s2", lf.BandLimit(4.0, 150.0, 4)
    cases = [(SOILS["stiff"], 2.57e-3, 902, 0.9995),
             (lf.SawToothNearField(E_dyn_l=4.38e7, E_dyn_u=9.07e7, K_p=7.0e7), 3.23e-3, 900, 0.9999)]
    recs = []
    for truth, t_imp, seed, _ in cases:
        raw = reference_record(truth, fs=fs, impact_time=t_imp, seed=seed, offset=0.0, channels=(chan,))
        recs.append(lf.Record(raw.time, {chan: _device_chain(raw.channels[chan], fs, band.low_hz, band.high_hz, band.order)}))
    for res, (truth, t_imp, seed, r2) in zip(lf.fit_many(recs, soil=START, channel=chan, band_limit=band, progress=False).results, cases):
        assert res.converged, res.message
        assert res.r_squared > r2, (seed, res.r_squared)
        assert abs(res.impact_time_s[0] - t_imp) < 0.2 / fs, seed
        for k in TOL:
            assert abs(res.parameters[k] - getattr(truth, k)) < 3 * res.std[k], (seed, k)


def test_device_integrated_velocity_is_told_from_a_geophones():
    """Velocity records, 8-100 Hz, medium soil at 5 kHz, 1 % noise (6 seeds each): from a geophone (the noise
    enters with the velocity, before the filter) and integrated by the device from its band-limited
    accelerometer (the noise enters with the acceleration and is integrated after the filter, as
    sensor.displayed_velocity). The fit's noise model finds which (residual_noise["chain_integrated"]) in
    every record, and the intervals hold the truth. With the geophone's shape for both (until 2026-12-24) the
    integrated records' estimates scattered 1.7-2.3 times their sd and 10-14 of 16 intervals held the truth."""
    truth, fs = SOILS["medium"], 5_000.0
    recs = [_chain_record(truth, fs, seed, channel="device-velocity" if seed % 2 else "velocity", sensor_seed=400 + seed,
                          name=f"velocity{seed}") for seed in range(12)]
    fits = lf.fit_many(recs, soil=START, channel="plate_velocity_m_s", progress=False, chunk=len(recs)).results
    assert all(r is not None and r.converged for r in fits)
    assert [r.residual_noise["chain_integrated"] for r in fits] == [seed % 2 == 1 for seed in range(12)]
    assert all(r.residual_noise["chain_fraction"] > 0.9 for r in fits)
    for k in TOL:
        inside = sum(r.ci95[k][0] <= getattr(truth, k) <= r.ci95[k][1] for r in fits)
        assert inside >= 10, (k, inside)  # binomial(12, 0.95): 10 of 12 is 2.3 sd below the mean


def test_student_t_quantile_against_scipy():
    from scipy.stats import t

    for nu in (1.0, 1.7, 3.0, 8.3, 40.0, 1e4):
        assert inverse.student_t_quantile(0.975, nu) == pytest.approx(t.ppf(0.975, nu), rel=1e-9)
    assert inverse.student_t_quantile(0.975, 1e9) == pytest.approx(inverse.Z95, rel=1e-12)


@pytest.mark.parametrize("fs", [2_000.0, 5_000.0])
def test_load_driven_mode_recovers_the_soil(fs):
    """Load-cell records (buffer force and plate acceleration from the reference solver, 0.1 % noise on both,
    an acceleration offset) at 2 and 5 kHz drive the plate: the soils and the impact times come back within
    their intervals. The impact falls inside a sample interval, where the buffer force jumps by c v: the
    fitted onset resolves that (driven.onset_state); interpolating the force across it instead moved K_p by
    4-5 sd at 5 kHz (2.7-10 %). At 2 kHz the force joined by lines put K_p of the soft and medium soils 3.2
    and 3.5 sd low (3.5 and 5.3 %); the cubic with the uplift located (driven.cubic_nodes) keeps every
    estimate of these records within 1.0 sd (the stiff soil's K_p, 3.8 % off, has an sd of 3.8 %). The load
    cell reads -100, 0 and +100 N at rest: with that reading left in the force E_dyn_l came out 2.1 sd high and
    up to 7.0 sd low at 5 kHz."""
    recs, truths, imps = [], [], []
    for seed, name in enumerate(("soft", "medium", "stiff")):
        truth, imp = SOILS[name], 2.0e-3 + 0.37e-3 * seed + 1e-5 * seed
        ref = reference_record(truth, fs=fs, impact_time=imp, seed=seed, noise=0.0, offset=0.0,
                               channels=("buffer_force_N", "plate_acceleration_m_s2"), name="load_cell")
        a, F = ref.channels["plate_acceleration_m_s2"], ref.channels["buffer_force_N"]
        rng = np.random.default_rng(seed)
        # a load-cell reading at rest of -100, 0 and +100 N: the model's force is the change from rest
        noisy = {"buffer_force_N": F + 100.0 * (seed - 1) + 1e-3 * np.max(F) * rng.standard_normal(len(F)),
                 "plate_acceleration_m_s2": a + 0.2 + 1e-3 * np.max(np.abs(a)) * rng.standard_normal(len(a))}
        recs.append(lf.Record(ref.time, noisy, name=f"load_cell_{name}"))
        truths.append(truth)
        imps.append(imp)
    batch = lf.fit_many(recs, soil=START, driven=True, progress=False)
    for res, truth, imp in zip(batch.results, truths, imps):
        assert res.converged, res.message
        for k in TOL:
            assert abs(res.parameters[k] - getattr(truth, k)) < 3 * res.std[k], (k, res.parameters, res.std)
            assert abs(res.parameters[k] / getattr(truth, k) - 1) < (0.02 if fs >= 5_000 else 0.05), (k, res.parameters)
        lo, hi = res.impact_time_ci95[0]
        assert lo < imp < hi and hi - lo < 1e-4, (imp, lo, hi)
    if fs != 5_000.0:
        return
    # the fit's figure drives the fitted soil as the fit did: at rest until the fitted onset
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = batch.results[1]
    fig = res.plot()
    t_ms, zp = fig.axes[2].lines[0].get_data()
    plt.close(fig)
    assert np.all(zp[t_ms < res.impact_time_s[0] * 1e3] == 0.0) and zp.max() > 0.1, zp
    rec = recs[1]
    with pytest.raises(lf.ParameterError, match="^channel: the load-driven mode"):
        lf.fit(rec, soil=START, driven=True, channel="buffer_force_N")
    # the force is taken piecewise linear between samples: below 2 kHz the mode refuses the record (a drop
    # fit of the same record takes it: records.MIN_RATE_HZ is 1 kHz)
    slow = reference_record(SOILS["medium"], fs=1_500, impact_time=_impact(6), seed=13, channels=("buffer_force_N", "plate_acceleration_m_s2"))
    with pytest.raises(lf.RecordError, match=r"time_s: sampling rate 1500 Hz is below the 2000 Hz minimum of the load-driven mode"):
        lf.fit(slow, soil=START, driven=True)


def test_force_onset_finds_the_first_loaded_sample():
    """The load-driven fit's first guess and interval of each onset: the first sample after the impact, in
    a pre-triggered force with 0.5 or 1 % noise, the jump c v being 5 % of the peak (at 1 % noise 6 sd are
    above it: the step back finds it) or 0 (a pure spring buffer: the force starts from 0 with a slope)."""
    fs, k_imp = 5_000.0, 40
    t = (np.arange(400) - k_imp + 0.3) / fs
    for jump in (0.05, 0.0):
        pulse = np.where(t > 0, jump + (1 - jump) * np.sin(np.pi * np.clip(t, 0, 0.016) / 0.016), 0.0)
        for noise in (0.005, 0.01):
            for seed in range(20):
                F = 7000.0 * (pulse + noise * np.random.default_rng(seed).standard_normal(t.size))
                k, rest, sd = inverse._force_onset(F, fs)
                # without a jump the first samples after the impact are inside the noise (82 N at 1 %
                # noise, 70 N sd): found up to two late there, where they carry 1-4 % of the peak
                late = 0 if jump else round(noise / 0.005)
                assert k_imp <= k <= k_imp + late, (jump, noise, seed, k)
                # the force at rest and the noise sd (35 and 70 N)
                assert abs(rest) < noise * 7000.0 and 0.7 < sd / (noise * 7000.0) < 1.3, (noise, rest, sd)


def _through_the_filter(truth, impact, offset_frac, seed, duration=0.07, fs=5_000.0):
    """A reference record that went through the device's 8-100 Hz chain (scipy's sections) from its first
    sample, with a sensor offset (a fraction of the peak) added before the filter and 1 % noise after it."""
    clean = reference_record(truth, fs=fs, impact_time=impact, noise=0.0, offset=0.0, duration=duration, name="chain")
    x = clean.channels["plate_acceleration_m_s2"]
    y = _device_chain(x + offset_frac * np.max(np.abs(x)), fs)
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
