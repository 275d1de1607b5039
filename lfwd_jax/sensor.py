"""The measuring chain of the device: band limit, double integration and the displayed settlement.

What the paper says. The device section of the paper lists the measuring instruments of the standard
LFWD (German provisions, ref. [4]): "Frequency range 8 - 100 Hz, displacement amplitude 0.2 - 1.0 mm:
accuracy 0.02 mm, 1.0 - 2.0 mm: accuracy 2%" (MODEL_NOTES, last item).

What real devices do. A light falling weight device does not measure the settlement directly: an
accelerometer on the load plate records the plate's acceleration, and the electronics band-limit it
(anti-aliasing low-pass, and a high-pass that removes the sensor's offset and slow thermal drift) and
integrate it twice to obtain the displacement history whose maximum is displayed as s_max (and from which
Evd = 1.5 r sigma / s_max). An offset of the acceleration grows quadratically under double integration, so
the chain must remove the lowest frequencies before each integration: the 8 Hz lower corner of the
paper's frequency range is that high-pass. The 100 Hz upper corner smooths the ~16 ms pulse (its
fundamental is ~30 Hz). Both lower the displayed peak below the plate's true peak settlement.

What this module does (a model of such a chain, not of one manufacturer's firmware):

- :func:`band_limit` applies a causal digital Butterworth band-pass: a high-pass of ``order`` at
  ``low_hz`` in cascade with a low-pass of ``order`` at ``high_hz`` (each designed from the analog
  prototype by the bilinear transform with the corner pre-warped, 2 fs tan(pi f / fs), so the digital -3 dB
  points are exactly at the corners). The filter is a cascade of second-order sections run with
  ``jax.lax.scan`` along the time axis from rest (zero initial state: before the impact the record is ~0).
  The sections are designed in ``jax.numpy``, so the output is differentiable with respect to the input
  and to the corner frequencies; everything vmaps.
- :func:`integrate` is the cumulative trapezoid from 0.
- :func:`displayed_settlement`: acceleration -> band limit -> integrate (velocity) -> the band's
  high-pass again (against drift: a residual offset of the velocity would grow linearly in the
  displacement) -> integrate (displacement). ``highpass_velocity=False`` leaves out the second high-pass. With ``BandLimit(None, None)`` it is the plain double integral of the acceleration.
- :func:`displayed_s_max` is the maximum of the displayed settlement.

Units: acceleration [m/s^2], fs [Hz], velocity [m/s], settlement [m] (positive downward).
"""
from __future__ import annotations

import math
from functools import lru_cache, partial, wraps

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import check, concrete, pytree_dataclass, static_field
from .errors import ParameterError

#: Corner frequencies of the standard measuring chain [Hz] (the paper's frequency range 8 - 100 Hz).
STANDARD_BAND = (8.0, 100.0)


@pytree_dataclass
class BandLimit:
    """Band limit of the measuring chain: Butterworth high-pass at ``low_hz`` and low-pass at ``high_hz``.

    low_hz [Hz]: lower corner (-3 dB) of the high-pass; ``None``: no high-pass.
    high_hz [Hz]: upper corner (-3 dB) of the low-pass; ``None``: no low-pass.
    order: Butterworth order of each of the two parts (1..8; static). The default 8 - 100 Hz is the
    frequency range of the paper's device section. The corners are pytree leaves (vmap, grad); ``None``
    is an empty subtree, so a missing part is fixed at trace time.
    """

    low_hz: float | None = STANDARD_BAND[0]
    high_hz: float | None = STANDARD_BAND[1]
    order: int = static_field(default=2)

    def __post_init__(self):
        if isinstance(self.order, bool) or not isinstance(self.order, (int, np.integer)) or not 1 <= self.order <= 8:
            raise ParameterError("sensor.order", f"must be an integer in [1, 8], got {self.order!r}")
        if self.low_hz is not None:
            check("sensor.low_hz", self.low_hz, gt=0, unit="Hz")
        if self.high_hz is not None:
            check("sensor.high_hz", self.high_hz, gt=0, unit="Hz")
        if self.low_hz is not None and self.high_hz is not None:
            lo, hi = concrete(self.low_hz), concrete(self.high_hz)
            if lo is not None and hi is not None and not np.all(lo < hi):
                raise ParameterError(
                    "sensor.low_hz", f"must be < sensor.high_hz ({float(np.min(hi)):g} Hz), got {float(np.max(lo)):g} Hz"
                )

    def check_rate(self, fs: float) -> None:
        """Raise ParameterError unless the corners lie below the Nyquist frequency fs / 2 [Hz]."""
        check_fs(fs)
        for name, f in (("sensor.low_hz", self.low_hz), ("sensor.high_hz", self.high_hz)):
            if f is not None:
                check(name, f, gt=0, lt=fs / 2.0, unit=f"Hz (below the Nyquist frequency fs / 2 of fs = {fs:g} Hz)")


def band_corners(band, field: str, where: str) -> tuple:
    """(low, high) [Hz] of a band given as a :class:`BandLimit` with both corners or as a (low, high) pair of
    numbers; ParameterError on ``field`` otherwise (``where``: what needs it, e.g. "of a fit")."""
    if isinstance(band, BandLimit):
        if band.low_hz is None or band.high_hz is None:
            raise ParameterError(field, f"a BandLimit {where} needs both corners, got {band!r}")
        band = (band.low_hz, band.high_hz)
    try:
        lo, hi = (float(b) for b in band)
    except (TypeError, ValueError):
        raise ParameterError(field, f"must be (low, high) in Hz or a BandLimit, got {band!r}") from None
    return lo, hi


def check_fs(fs) -> float:
    """``fs`` as a float [Hz]; ParameterError unless it is a positive, finite number (a 0-d array counts)."""
    if isinstance(fs, (np.ndarray, jax.Array)) and fs.shape == () and not isinstance(fs, jax.core.Tracer):
        fs = fs.item()
    if isinstance(fs, bool) or not isinstance(fs, (int, float, np.integer, np.floating)):
        raise ParameterError("sensor.fs", f"must be a number in Hz, got {type(fs).__name__}")
    check("sensor.fs", float(fs), gt=0, unit="Hz")
    return float(fs)


def _checked(fn):
    """The public filters take ``(x, fs, band, ...)``: check ``fs`` and the band (its corners below fs / 2
    where they are concrete) before the jitted ``fn``, which would return a finite but meaningless signal
    for a corner above the Nyquist frequency (1e181 for 100 Hz at fs = 150 Hz)."""
    @wraps(fn)
    def checked(x, fs, band=BandLimit(), *args, **kwargs):
        fs = check_fs(fs)
        if not isinstance(band, BandLimit):
            raise ParameterError("sensor.band", f"must be a lf.BandLimit(low_hz, high_hz), got {band!r}")
        band.check_rate(fs)
        return fn(x, fs, band, *args, **kwargs)

    return checked


# ----------------------------------------------------------------------------------------------------------
# design: second-order sections (b0, b1, b2, a1, a2), a0 = 1


def _damping_ratios(order: int):
    """zeta_k of the conjugate pole pairs of the analog Butterworth prototype, and whether a real pole
    remains: the poles are exp(i pi (2k + N - 1) / (2N)), k = 1..N, so a pair has s^2 + 2 zeta s + 1 with
    zeta = sin(pi (2k - 1) / (2N))."""
    return [math.sin(math.pi * (2 * k - 1) / (2 * order)) for k in range(1, order // 2 + 1)], order % 2 == 1


def butterworth_sections(corner_hz, fs: float, order: int, kind: str):
    """Second-order sections of a digital Butterworth ``kind`` ("lowpass" or "highpass") filter.

    Bilinear transform s = 2 fs (1 - 1/z) / (1 + 1/z) of the analog filter with its corner pre-warped to
    Omega = tan(pi f / fs) (so |H| = 1/sqrt(2) exactly at f). A pole pair s^2 + 2 zeta W s + W^2 becomes
    the denominator (1 + 2 zeta O + O^2, 2 (O^2 - 1), 1 - 2 zeta O + O^2); numerators O^2 (1, 2, 1)
    (low-pass) or (1, -2, 1) (high-pass). Odd orders add the first-order section of the real pole.
    Returns a list of 5-tuples (b0, b1, b2, a1, a2) normalised to a0 = 1 (jax arrays; differentiable in
    ``corner_hz``). Unit gain at DC (low-pass) or at Nyquist (high-pass).
    """
    if kind not in ("lowpass", "highpass"):
        raise ParameterError("sensor.kind", f"must be lowpass or highpass, got {kind!r}")
    om = jnp.tan(jnp.pi * jnp.asarray(corner_hz, jnp.float64) / fs)
    om2 = om * om
    zetas, real_pole = _damping_ratios(order)
    sections = []
    for zeta in zetas:
        a0 = 1.0 + 2.0 * zeta * om + om2
        a1 = 2.0 * (om2 - 1.0) / a0
        a2 = (1.0 - 2.0 * zeta * om + om2) / a0
        if kind == "lowpass":
            g = om2 / a0
            sections.append((g, 2.0 * g, g, a1, a2))
        else:
            g = 1.0 / a0
            sections.append((g, -2.0 * g, g, a1, a2))
    if real_pole:  # s + W -> (1 + O) + (O - 1) / z
        a0 = 1.0 + om
        a1 = (om - 1.0) / a0
        zero = 0.0 * om
        if kind == "lowpass":
            g = om / a0
            sections.append((g, g, zero, a1, zero))
        else:
            g = 1.0 / a0
            sections.append((g, -g, zero, a1, zero))
    return sections


def band_sections(fs: float, band: BandLimit, part: str = "both"):
    """The sections of ``band`` at sampling rate fs [Hz]: high-pass then low-pass (``part``: "both",
    "highpass" or "lowpass")."""
    sections = []
    if band.low_hz is not None and part in ("both", "highpass"):
        sections += butterworth_sections(band.low_hz, fs, band.order, "highpass")
    if band.high_hz is not None and part in ("both", "lowpass"):
        sections += butterworth_sections(band.high_hz, fs, band.order, "lowpass")
    return sections


def lowpass_delay(fs: float, high_hz: float, order: int) -> float:
    """Group delay [s] at 0 Hz of the band limit's low-pass part: 1 / (W sin(pi / (2 N))), W = 2 fs tan(pi
    f_high / fs) the pre-warped corner [rad/s] and N the order. The analog Butterworth's delay at DC is
    sum 2 zeta_k / W over its pole pairs (plus 1 / W for a real pole), which that sum equals; the bilinear
    transform keeps it (its frequency map has slope 1 at 0 Hz). A pulse through the filter arrives about
    this much later: the fit's design tries impact times that much earlier (lfwd_jax.inverse.DESIGN_SHIFT_S)."""
    return 1.0 / (2.0 * fs * math.tan(math.pi * high_hz / fs) * math.sin(math.pi / (2 * order)))


def sos_array(fs: float, band: BandLimit = BandLimit()):
    """The sections as an (n, 6) array in scipy's layout [b0, b1, b2, 1, a1, a2] (for inspection/tests)."""
    rows = [jnp.stack([b0, b1, b2, 1.0 + 0.0 * b0, a1, a2]) for b0, b1, b2, a1, a2 in band_sections(fs, band)]
    return jnp.stack(rows) if rows else jnp.zeros((0, 6))


def frequency_response(f_hz, fs: float, band: BandLimit = BandLimit()):
    """Complex response H(exp(i 2 pi f / fs)) of the band limit at frequencies f_hz [Hz]."""
    zi = jnp.exp(-2j * jnp.pi * jnp.asarray(f_hz, jnp.float64) / fs)  # 1/z
    h = jnp.ones_like(zi)
    for b0, b1, b2, a1, a2 in band_sections(fs, band):
        h = h * (b0 + b1 * zi + b2 * zi * zi) / (1.0 + a1 * zi + a2 * zi * zi)
    return h


def noise_autocorrelation(fs: float, band: BandLimit, n: int, integrated: bool = False) -> np.ndarray:
    """rho[k], k = 0 .. n - 1: the autocorrelation (rho[0] = 1) of independent noise after the band limit, at
    lags of k samples of rate fs [Hz]: the inverse DFT of |H|^2 (:func:`frequency_response`) on a grid long
    enough that the filter's memory does not wrap around (the slowest pole pair decays as exp(-zeta 2 pi f t)).
    This is how sensor noise that entered before the chain looks in a record.

    ``integrated=True``: the same noise integrated once after the band limit by the trapezoid rule
    (:func:`integrate`), as in a velocity the device integrated from its accelerometer
    (:func:`displayed_velocity`): the inverse DFT of |H|^2 |I|^2, with the trapezoid's response
    |I| = (1 / (2 fs)) |cot(pi f / fs)|. The high-pass's zero at f = 0 (of order N) cancels the integrator's
    pole, so the spectrum is finite there (0 for N >= 2); without a high-pass corner the integral of noise
    is not stationary and this is a ``ParameterError``. ``fs`` and the corners must be concrete; numpy
    float64."""
    if integrated and band.low_hz is None:
        raise ParameterError("sensor.low_hz", "must be given (a high-pass) for the autocorrelation of integrated "
                                              "noise: without one the integral of noise is not stationary")
    if band.low_hz is None and band.high_hz is None:
        out = np.zeros(n)
        out[0] = 1.0
        return out
    corner = lambda c: None if c is None else float(c)  # noqa: E731 (hashable, for the cache)
    return _noise_autocorrelation(float(fs), corner(band.low_hz), corner(band.high_hz), band.order, int(n),
                                  bool(integrated)).copy()


@lru_cache(maxsize=64)
def _noise_autocorrelation(fs, low_hz, high_hz, order, n, integrated):
    zeta = min(_damping_ratios(order)[0] or [1.0])
    memory = 40.0 * fs / (2.0 * math.pi * zeta * min(c for c in (low_hz, high_hz) if c is not None))  # exp(-40)
    M = 1 << int(max(4 * n, memory, 64)).bit_length()
    f = np.arange(M // 2 + 1) * (fs / M)
    with jax.ensure_compile_time_eval():
        S = np.abs(np.asarray(frequency_response(f, fs, BandLimit(low_hz, high_hz, order)))) ** 2
    if integrated:
        S[1:] *= (0.5 / fs / np.tan(np.pi * f[1:] / fs)) ** 2  # |I|^2, ~0 at Nyquist
        # f = 0: |H|^2 ~ f^(2N), |I|^2 ~ f^-2, so 0 for N >= 2. For N = 1: the trapezoid is the bilinear
        # image of 1/s, so H I is that of the analog s / (s + W) / s = 1 / (s + W), W = 2 fs tan(pi f_low / fs)
        # the pre-warped corner, times the low-pass's unit gain at DC
        S[0] = (2.0 * fs * math.tan(math.pi * low_hz / fs)) ** -2 if order == 1 else 0.0
    ac = np.fft.irfft(S, n=M)[:n]
    return ac / ac[0]


# ----------------------------------------------------------------------------------------------------------
# filtering


def _sosfilt(sections, x, axis: int):
    """Run the cascade of sections (direct form II transposed) along ``axis`` from zero state."""
    if not sections:
        return x
    xt = jnp.moveaxis(x, axis, 0)
    zero = jnp.zeros(xt.shape[1:], xt.dtype)
    state0 = tuple((zero, zero) for _ in sections)

    def body(state, u):
        new = []
        for (b0, b1, b2, a1, a2), (w1, w2) in zip(sections, state):
            y = b0 * u + w1
            new.append((b1 * u - a1 * y + w2, b2 * u - a2 * y))
            u = y
        return tuple(new), u

    _, y = jax.lax.scan(body, state0, xt)
    return jnp.moveaxis(y, 0, axis)


def free_responses(fs: float, band: BandLimit, n: int) -> np.ndarray:
    """The filter's free responses: the output of :func:`band_limit`'s cascade over n samples with zero input,
    started from each unit internal state, as a (K, n) numpy array (K = 2 per second-order section and 1 per
    first-order one: ``band.order`` per corner; K = 0 without a filter).

    What a filter that ran before a record segment leaves in it is a combination of these: the output from
    the segment's first sample on is the filter from rest applied to the segment plus the free response of
    the state it had there. That covers a sensor offset that passed through the filter (a constant input
    from any earlier start: its step response has a numerator of lower degree than the cascade's
    denominator, so it lies in their span) and the tail of what came before. ``fs`` [Hz] and the corners
    must be concrete. Computed once in numpy (float64), up to where every response has decayed below
    1e-16 of its start; zero after that.
    """
    with jax.ensure_compile_time_eval():  # concrete numbers even when called while a fit is traced
        sections = [tuple(float(c) for c in sec) for sec in band_sections(float(fs), band)]
    states = [(i, j) for i, (_, _, b2, _, a2) in enumerate(sections) for j in range(2 if (b2 != 0 or a2 != 0) else 1)]
    K = len(states)
    out = np.zeros((K, n))
    w = np.zeros((len(sections), 2, K))  # the states of every section, for each of the K starts
    for k, (i, j) in enumerate(states):
        w[i, j, k] = 1.0
    for t in range(n):
        u = np.zeros(K)
        for i, (b0, b1, b2, a1, a2) in enumerate(sections):
            y = b0 * u + w[i, 0]
            w[i, 0], w[i, 1] = b1 * u - a1 * y + w[i, 1], b2 * u - a2 * y
            u = y
        out[:, t] = u
        if t % 256 == 255 and np.max(np.abs(w)) < 1e-16:
            break
    return out


@_checked
@partial(jax.jit, static_argnames=("fs", "axis", "part"))
def band_limit(x, fs: float, band: BandLimit = BandLimit(), axis: int = -1, part: str = "both"):
    """Band-limit a sampled signal ``x`` (any unit) at sampling rate ``fs`` [Hz, Python float] along ``axis``.

    Causal digital Butterworth high-pass (``band.low_hz``) and low-pass (``band.high_hz``) of order
    ``band.order`` each, as cascaded second-order sections run from rest with ``jax.lax.scan``. Pure, jitted
    (``fs``, ``axis``, ``part`` static), differentiable (x and the corners), vmappable, float64. The corners must lie below fs / 2
    (``band.check_rate(fs)`` checks that for concrete values). ``part`` selects "highpass" or "lowpass" only.
    """
    x = jnp.asarray(x, jnp.float64)
    return _sosfilt(band_sections(float(fs), band, part), x, axis)


@partial(jax.jit, static_argnames=("fs", "axis"))
def integrate(x, fs: float, axis: int = -1):
    """Cumulative trapezoid of ``x`` sampled at ``fs`` [Hz] along ``axis``, starting from 0 at the first sample.

    The filters start from rest, i.e. they read a nonzero first sample as a ramp from 0 over the interval
    before it, while the trapezoid reads it as the value from t = 0+; the two agree when the record starts
    at rest (first sample 0, e.g. a pre-trigger segment) and differ by O(x[0] / fs) otherwise."""
    x = jnp.moveaxis(jnp.asarray(x, jnp.float64), axis, -1)
    inc = 0.5 * (x[..., 1:] + x[..., :-1]) / fs
    out = jnp.concatenate([jnp.zeros(x.shape[:-1] + (1,), x.dtype), jnp.cumsum(inc, axis=-1)], axis=-1)
    return jnp.moveaxis(out, -1, axis)


@_checked
def displayed_velocity(acc, fs: float, band: BandLimit = BandLimit(), axis: int = -1):
    """Plate velocity [m/s] as the chain sees it: the band-limited acceleration [m/s^2] integrated once."""
    return integrate(band_limit(acc, fs, band, axis), fs, axis)


@_checked
@partial(jax.jit, static_argnames=("fs", "axis", "highpass_velocity"))
def displayed_settlement(acc, fs: float, band: BandLimit = BandLimit(), axis: int = -1, highpass_velocity: bool = True):
    """Device-style displacement history [m] from the plate acceleration ``acc`` [m/s^2] sampled at fs [Hz].

    acc -> band limit (high-pass and low-pass) -> integrate -> high-pass again (``highpass_velocity``,
    static: removes the drift a residual offset would leave in the velocity) -> integrate. The record
    must start at rest (before or at the impact). With ``BandLimit(None, None)`` this is the plain double
    integral. Drift: a constant offset a0 of the acceleration becomes a0 t^2 / 2 under plain double
    integration; behind a high-pass of order N >= 2 the displacement tends to a constant instead (the
    filter's H(s) / s^2 is finite at s = 0), and the second high-pass brings it back to zero.
    """
    v = displayed_velocity(acc, fs, band, axis)
    if highpass_velocity:
        v = band_limit(v, fs, band, axis, part="highpass")
    return integrate(v, fs, axis)


@_checked
@partial(jax.jit, static_argnames=("fs", "axis", "highpass_velocity"))
def displayed_s_max(acc, fs: float, band: BandLimit = BandLimit(), axis: int = -1, highpass_velocity: bool = True):
    """Maximum [m] of :func:`displayed_settlement` (the settlement amplitude the device displays)."""
    return jnp.max(displayed_settlement(acc, fs, band, axis, highpass_velocity), axis=axis)
