"""The measuring chain (lfwd_jax.sensor) against scipy's Butterworth design, the analytic magnitude,
closed-form integrals and finite differences; the displayed settlement of a simulated standard test."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate as si
import scipy.signal as ss

import lfwd_jax as lf
from lfwd_jax import sensor
from conftest import E_L, E_U, K_P, simulate

RNG = np.random.default_rng(20261213)
NOISE = RNG.standard_normal(2000)


def scipy_sos(fs, band):
    parts = []
    if band.low_hz is not None:
        parts.append(ss.butter(band.order, band.low_hz, "highpass", fs=fs, output="sos"))
    if band.high_hz is not None:
        parts.append(ss.butter(band.order, band.high_hz, "lowpass", fs=fs, output="sos"))
    return np.vstack(parts)


@pytest.mark.parametrize("fs", [1e3, 2e4, 1e5])
@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_band_limit_matches_scipy_sosfilt(fs, order):
    band = sensor.BandLimit(8.0, 100.0, order)
    y = np.asarray(lf.band_limit(NOISE, fs, band))
    y_ref = ss.sosfilt(scipy_sos(fs, band), NOISE)
    # at fs = 1e5 the 8 Hz poles lie 2.5e-4 from z = 1 and the recursion's round-off grows ~1/Omega^2: both
    # implementations are then ~5e-11 (relative) off their own long-double run (measured), so allow 4e-10
    tol = 1e-10 if fs <= 2e4 else 4e-10
    assert np.max(np.abs(y - y_ref)) <= tol * np.max(np.abs(y_ref))


@pytest.mark.parametrize("band", [sensor.BandLimit(None, 100.0, 3), sensor.BandLimit(8.0, None, 2), sensor.BandLimit(None, None)])
def test_one_sided_and_open_bands(band):
    fs = 5e3
    y = np.asarray(lf.band_limit(NOISE, fs, band))
    y_ref = NOISE if band.low_hz is None and band.high_hz is None else ss.sosfilt(scipy_sos(fs, band), NOISE)
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-12 * np.max(np.abs(y_ref)))


def test_frequency_response_is_butterworth():
    """|H| of each digital part is 1 / sqrt(1 + (tan(pi f / fs) / tan(pi fc / fs))^(+-2N)) (bilinear with
    pre-warping maps the analog Butterworth magnitude onto the warped frequency), -3 dB at the corners,
    and close to the analog magnitude 1 / sqrt(1 + (f / fc)^(+-2N)) where f << fs."""
    fs, order = 2e4, 2
    band = sensor.BandLimit(8.0, 100.0, order)
    f = np.array([1.0, 4.0, 8.0, 20.0, 50.0, 100.0, 300.0, 1000.0])
    w = np.tan(np.pi * f / fs)
    wl, wh = np.tan(np.pi * 8.0 / fs), np.tan(np.pi * 100.0 / fs)
    mag = 1 / np.sqrt(1 + (wl / w) ** (2 * order)) / np.sqrt(1 + (w / wh) ** (2 * order))
    h = np.asarray(sensor.frequency_response(f, fs, band))
    # the section polynomials cancel near z = 1 (numerator and denominator ~ (2 pi f / fs)^2 ~ 1e-5 at 8 Hz),
    # which costs ~5 digits in either evaluation
    np.testing.assert_allclose(np.abs(h), mag, rtol=1e-8)
    _, h_sc = ss.sosfreqz(scipy_sos(fs, band), worN=f, fs=fs)
    np.testing.assert_allclose(h, h_sc, rtol=1e-8, atol=1e-14)
    analog = 1 / np.sqrt(1 + (8.0 / f) ** (2 * order)) / np.sqrt(1 + (f / 100.0) ** (2 * order))
    low = f <= 300.0  # warping tan(pi f / fs) ~ pi f / fs (1 + (pi f / fs)^2 / 3) is small there
    np.testing.assert_allclose(np.abs(h[low]), analog[low], rtol=2e-3)
    # a sine well inside the pass band passes with the magnitude of the response (steady state)
    t = np.arange(8000) / fs
    x = np.sin(2 * np.pi * 30.0 * t)
    y = np.asarray(lf.band_limit(x, fs, band))
    amp = np.max(np.abs(y[-2000:]))
    assert abs(amp / np.abs(sensor.frequency_response(30.0, fs, band)) - 1) < 1e-3


@pytest.mark.parametrize("fs, high, order", [(2e3, 150.0, 4), (5e3, 100.0, 2), (2e4, 100.0, 2), (1e3, 300.0, 3),
                                             (1e4, 150.0, 1)])
def test_lowpass_delay_is_the_group_delay_at_zero_hz(fs, high, order):
    """The closed form 1 / (W sin(pi / 2N)) against scipy's group delay of its own Butterworth design (the
    derivative of the phase, computed from the polynomial coefficients), and against the delay of a slow
    pulse's centroid through our sections (the centroid of h * x moves by the centroid of h, which is the
    group delay at 0 Hz)."""
    b, a = ss.butter(order, high, fs=fs)
    _, gd = ss.group_delay((b, a), w=[1e-6], fs=fs)
    tau = sensor.lowpass_delay(fs, high, order)
    assert tau == pytest.approx(gd[0] / fs, rel=1e-9)
    t = np.arange(int(0.2 * fs)) / fs
    x = np.exp(-0.5 * ((t - 0.05) / 0.01) ** 2)
    y = np.asarray(lf.band_limit(x, fs, sensor.BandLimit(None, high, order)))
    assert np.sum(t * y) / np.sum(y) - np.sum(t * x) / np.sum(x) == pytest.approx(tau, rel=1e-6)


def test_band_limit_gradients_match_finite_differences():
    fs = 2e3
    x = jnp.asarray(NOISE[:400])

    def out(p, xx):
        return lf.band_limit(xx, fs, sensor.BandLimit(p[0], p[1], 2))[::37]

    p = jnp.array([8.0, 100.0])
    J = np.asarray(jax.jacfwd(out)(p, x))
    for i in range(2):
        h = 1e-5 * float(p[i])
        e = jnp.zeros(2).at[i].set(h)
        fd = (np.asarray(out(p + e, x)) - np.asarray(out(p - e, x))) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, rtol=1e-6, atol=1e-8 * np.max(np.abs(fd)))
    # linear in x: the Jacobian applied to a direction is the filtered direction
    d = jnp.asarray(RNG.standard_normal(400))
    _, jv = jax.jvp(lambda xx: out(p, xx), (x,), (d,))
    ref = np.asarray(out(p, d))
    np.testing.assert_allclose(np.asarray(jv), ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
    g = jax.grad(lambda pp: jnp.sum(out(pp, x) ** 2))(p)
    np.testing.assert_allclose(np.asarray(g), 2 * np.asarray(out(p, x)) @ J, rtol=1e-8)


def test_band_limit_vmaps_over_signals_and_corners():
    fs = 2e3
    X = jnp.asarray(NOISE[:1200].reshape(3, 400))
    band = sensor.BandLimit()
    Y = jax.vmap(lambda x: lf.band_limit(x, fs, band))(X)
    np.testing.assert_allclose(np.asarray(Y), np.asarray(lf.band_limit(X, fs, band, axis=-1)), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(
        np.asarray(lf.band_limit(X.T, fs, band, axis=0)).T, np.asarray(Y), rtol=1e-13, atol=1e-15
    )
    lows = jnp.array([2.0, 8.0, 20.0])
    Yc = jax.vmap(lambda lo: lf.band_limit(X[0], fs, sensor.BandLimit(lo, 100.0)))(lows)
    for i, lo in enumerate(np.asarray(lows)):
        ref = ss.sosfilt(scipy_sos(fs, sensor.BandLimit(float(lo), 100.0)), np.asarray(X[0]))
        np.testing.assert_allclose(np.asarray(Yc[i]), ref, rtol=0, atol=1e-11)


def test_integrate_closed_forms():
    fs = 1e3
    t = np.arange(501) / fs
    np.testing.assert_allclose(np.asarray(lf.integrate(2 * t + 1, fs)), t**2 + t, rtol=0, atol=1e-13)
    w = 2 * np.pi * 7.0
    got = np.asarray(lf.integrate(np.cos(w * t), fs))
    # trapezoid error of a cosine: relative (h w)^2 / 12
    np.testing.assert_allclose(got, np.sin(w * t) / w, rtol=0, atol=(w / fs) ** 2 / 12 / w * 1.01)
    # on a 2-D array along axis 0
    two = np.stack([t, 3 * t], axis=1)
    np.testing.assert_allclose(np.asarray(lf.integrate(two, fs, axis=0)), np.stack([t**2 / 2, 1.5 * t**2], 1), atol=1e-13)


def test_band_limit_validation():
    with pytest.raises(lf.ParameterError, match="sensor.low_hz"):
        sensor.BandLimit(low_hz=-1.0)
    with pytest.raises(lf.ParameterError, match="sensor.low_hz"):
        sensor.BandLimit(low_hz=200.0, high_hz=100.0)
    with pytest.raises(lf.ParameterError, match="sensor.high_hz"):
        sensor.BandLimit(high_hz=float("inf"))
    with pytest.raises(lf.ParameterError, match="sensor.order"):
        sensor.BandLimit(order=9)
    with pytest.raises(lf.ParameterError, match="sensor.high_hz"):
        sensor.BandLimit().check_rate(150.0)
    with pytest.raises(lf.ParameterError, match="sensor.fs"):
        sensor.BandLimit().check_rate(-1.0)


@pytest.fixture(scope="module")
def standard_record():
    soil = lf.SawToothNearField(E_dyn_l=E_L, E_dyn_u=E_U, K_p=K_P)
    res = simulate(soil)
    fs = 1.0 / res.options.dt
    return res.series["ap"][0], fs, float(res.evaluation["s_max_mm"][0]) * 1e-3


def test_displayed_settlement_of_a_standard_test(standard_record):
    ap, fs, s_true = standard_record
    # the open chain is the plain double integral: trapezoid error only
    s_open = float(lf.displayed_s_max(ap, fs, sensor.BandLimit(None, None)))
    assert abs(s_open / s_true - 1) < 1e-4
    bands = [sensor.BandLimit(8.0, 100.0), sensor.BandLimit(2.0, 400.0), sensor.BandLimit(0.5, 2e3),
             sensor.BandLimit(0.05, 2e4)]
    ratios = np.array([float(lf.displayed_s_max(ap, fs, b)) / s_true for b in bands])
    assert ratios[0] < 0.9  # the standard chain shows clearly less than the true peak
    assert np.all(np.diff(ratios) > 0) and np.all(ratios < 1)
    assert ratios[-1] > 0.99
    # decimated to a device-like 10 kHz the standard chain shows about the same
    s10 = float(lf.displayed_s_max(ap[::10], fs / 10, sensor.BandLimit()))
    assert abs(s10 / (ratios[0] * s_true) - 1) < 0.02


def test_offset_does_not_drift():
    """A constant acceleration offset a0 (from the second sample on: the record starts at rest) grows to
    a0 t^2 / 2 under plain double integration; behind the band's high-pass (order 2) the displacement tends
    to the constant a0 / w^2 (w the pre-warped corner, H(s) / s^2 at s = 0), and with the second high-pass
    on the velocity back to zero."""
    fs, a0 = 2e3, 0.01
    t = np.arange(8000) / fs  # 4 s
    acc = np.full(t.size, a0)
    acc[0] = 0.0
    plain = np.asarray(lf.displayed_settlement(acc, fs, sensor.BandLimit(None, None)))
    v = np.asarray(lf.integrate(acc, fs))  # the trapezoid of the ramp over the first interval, then exact
    np.testing.assert_allclose(v[1:], a0 * (t[1:] - 0.5 / fs), rtol=1e-12)
    np.testing.assert_allclose(plain[1:], a0 * (t[1:] - 0.5 / fs) ** 2 / 2, rtol=0, atol=a0 / fs**2)
    band = sensor.BandLimit(8.0, 100.0)
    once = np.asarray(lf.displayed_settlement(acc, fs, band, highpass_velocity=False))
    w = np.tan(np.pi * 8.0 / fs) * 2 * fs  # pre-warped corner [rad/s]
    assert abs(once[-1] / (a0 / w**2) - 1) < 1e-6
    twice = np.asarray(lf.displayed_settlement(acc, fs, band))
    assert np.max(np.abs(twice)) < 0.3 * a0 / w**2 and abs(twice[-1]) < 1e-9 * a0 / w**2
    assert plain[-1] > 1e4 * a0 / w**2


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_free_responses_span_what_the_filter_carries_into_a_segment(order):
    """sensor.free_responses (the fit's filter-state basis) against scipy: every free response of scipy's
    cascade (sosfilt from a unit initial state, zero input) and an offset that entered the filter 137
    samples before the segment lie in their span, which has dimension 2 x order (the states a filter
    reaches: a first-order section's second state is always 0)."""
    fs, n = 5_000.0, 600
    band = sensor.BandLimit(8.0, 100.0, order)
    B = sensor.free_responses(fs, band, n)
    assert B.shape == (2 * order, n) and np.linalg.matrix_rank(B) == 2 * order
    sos = scipy_sos(fs, band)
    targets = [ss.sosfilt(sos, np.ones(137 + n))[137:], ss.sosfilt(sos, np.ones(n))]
    for i in range(sos.shape[0]):
        for j in range(2 if (sos[i, 2] != 0 or sos[i, 5] != 0) else 1):  # a first-order section's w2 stays 0
            zi = np.zeros((sos.shape[0], 2))
            zi[i, j] = 1.0
            targets.append(ss.sosfilt(sos, np.zeros(n), zi=zi)[0])
    for y in targets:
        c, *_ = np.linalg.lstsq(B.T, y, rcond=None)
        assert np.max(np.abs(B.T @ c - y)) <= 1e-10 * max(np.max(np.abs(y)), 1e-300) + 1e-300


def test_the_filters_check_the_rate_and_the_band():
    """A corner above the Nyquist frequency gave a finite but meaningless signal (1e181 for 100 Hz at
    fs = 150 Hz); fs <= 0, nan, or a band that is not a BandLimit gave nan or an AttributeError."""
    acc = np.sin(np.arange(600) / 150.0 * 200.0)
    for fn in (lf.displayed_settlement, lf.displayed_s_max, lf.band_limit):
        with pytest.raises(lf.ParameterError, match="sensor.high_hz.*Nyquist"):
            fn(acc, 150.0, lf.BandLimit(8.0, 100.0))
        for fs in (0.0, -1e4, float("nan"), "1e4"):
            with pytest.raises(lf.ParameterError, match="sensor.fs"):
                fn(acc, fs)
        with pytest.raises(lf.ParameterError, match="sensor.band"):
            fn(acc, 5000.0, (8.0, 100.0))
    a = np.asarray(lf.displayed_settlement(acc, np.array(5000.0)))  # a 0-d array is a number
    np.testing.assert_array_equal(a, np.asarray(lf.displayed_settlement(acc, 5000.0)))


@pytest.mark.parametrize("fs, band", [(10_000.0, lf.BandLimit(8.0, 100.0)), (2_000.0, lf.BandLimit(None, 100.0, order=3)),
                                      (20_000.0, lf.BandLimit(8.0, None, order=1)), (1_000.0, lf.BandLimit(8.0, 100.0, order=4))])
def test_noise_autocorrelation_is_that_of_white_noise_through_scipys_filter(fs, band):
    """The chain's noise autocorrelation (from |H|^2) against the autocorrelation of the impulse response of
    scipy's Butterworth sections, summed over 40 s; without a band it is that of independent noise."""
    n = 500
    impulse = np.zeros(int(40 * fs))
    impulse[0] = 1.0
    h = ss.sosfilt(scipy_sos(fs, band), impulse)
    ac = np.array([h[: len(h) - k] @ h[k:] for k in range(n)])
    rho = sensor.noise_autocorrelation(fs, band, n)
    assert rho[0] == 1.0 and np.max(np.abs(rho - ac / ac[0])) < 1e-11
    white = sensor.noise_autocorrelation(fs, lf.BandLimit(None, None), 4)
    assert list(white) == [1.0, 0.0, 0.0, 0.0]
    if band.low_hz is None:  # the integral of noise without a high-pass is not stationary
        with pytest.raises(lf.ParameterError, match="sensor.low_hz"):
            sensor.noise_autocorrelation(fs, band, n, integrated=True)
        return
    # integrated after the chain by the trapezoid rule (a device's velocity): the impulse response of
    # scipy's sections integrated by scipy's cumulative trapezoid from the rest before it (a zero sample
    # first: the stationary integral of noise), which decays behind the high-pass
    g = si.cumulative_trapezoid(np.concatenate([[0.0], h]), dx=1.0 / fs)
    ac = np.array([g[: len(g) - k] @ g[k:] for k in range(n)])
    rho = sensor.noise_autocorrelation(fs, band, n, integrated=True)
    assert rho[0] == 1.0 and np.max(np.abs(rho - ac / ac[0])) < 1e-9
