"""Synthetic field records: a simulated test sampled the way a device records it.

The simulation is started at the impact and sampled exactly at the record's instants (fine substeps of
at most 10 µs, an exact partial first step for the trigger delay), then the sensor is applied: optional
band-limiting filter, constant offset and white noise of a given fraction of the peak. For demos,
examples and tutorials; the test suite makes its records with the independent reference solver instead.
"""
from __future__ import annotations

import math

import jax
import numpy as np

from .device import Device
from .errors import ParameterError
from .records import CHANNELS, MIN_RATE_HZ, Record
from .solver import Options, simulate_shifted
from .system import assemble


def synthetic_record(soil, device: Device | None = None, *, fs: float = 10_000.0, duration: float = 0.08,
                     impact_time: float = 3e-3, noise: float = 0.01, offset: float = 0.0, seed: int = 0,
                     drops: int = 1, spacing: float = 0.3, channels=("plate_acceleration_m_s2",),
                     band_limit=None, name: str = "synthetic") -> Record:
    """A Record of ``drops`` drops (``spacing`` s apart, weight caught after each) sampled at ``fs`` Hz.

    impact_time [s]: the first impact after the trigger (t = 0); noise: standard deviation as a fraction of
    each channel's peak; offset: constant added to every channel; band_limit: (low, high) Hz to filter the
    channels with :func:`lfwd_jax.sensor.band_limit` of order 2 (recorded in the metadata), or a
    :class:`~lfwd_jax.sensor.BandLimit` with both corners and any order (recorded as ``band_order`` where it
    is not 2).
    """
    device = Device() if device is None else device
    if not fs >= MIN_RATE_HZ:
        raise ParameterError("fs", f"must be >= {MIN_RATE_HZ:g} Hz (the lowest rate of a record), got {fs!r}")
    if not 0 <= impact_time < duration:
        raise ParameterError("impact_time", f"must be in [0, duration), got {impact_time!r}")
    for c in channels:
        if c not in CHANNELS:
            raise ParameterError("channels", f"unknown channel {c!r}; allowed: {', '.join(CHANNELS)}")
    T = 1.0 / fs
    total = duration + (drops - 1) * spacing
    n = int(round(total * fs))
    t = np.arange(n) * T
    q = max(1, int(math.ceil(T / 1e-5 - 1e-9)))
    system = assemble(device, soil.coefficients(device.plate_radius))
    keep = tuple(dict.fromkeys([CHANNELS[c] for c in channels] + ["zpl"]))
    out = {c: np.zeros(n) for c in channels}
    rest, prev_stop = 0.0, 0
    for d in range(drops):
        t_imp = impact_time + d * spacing
        k0 = int(math.ceil(t_imp / T - 1e-12))
        tau = k0 * T - t_imp
        stop = n if d == drops - 1 else int(round((impact_time + (d + 1) * spacing) / T))
        steps = stop - k0
        opts = Options(dt=T / q, duration=max(steps - 1, 10) * T, catch=True)
        sim = jax.jit(simulate_shifted, static_argnames=("options", "keep"))(system, opts, float(tau), keep)
        sim = {k: np.asarray(v)[::q][:steps] for k, v in sim.items()}
        for c in channels:
            x = sim[CHANNELS[c]]
            if CHANNELS[c] == "zp":  # displacement from the rest position before the first drop
                x = x + rest
                out[c][prev_stop:k0] = rest
            out[c][k0:stop] = x
        rest += float(sim["zpl"][-1])
        prev_stop = stop
    meta = {"source": f"lfwd_jax synthetic record ({soil.name})"}
    if band_limit is not None:
        from .sensor import BandLimit, band_corners, band_limit as apply

        if isinstance(band_limit, BandLimit) and (band_limit.low_hz is None or band_limit.high_hz is None):
            raise ParameterError("band_limit", "a BandLimit here needs both corners (what a record's "
                                 f"band_limit_hz metadata names), got {band_limit!r}")
        order = band_limit.order if isinstance(band_limit, BandLimit) else 2
        lo, hi = band_corners(band_limit, "band_limit", "here")
        for c in channels:
            out[c] = np.asarray(apply(out[c], fs, BandLimit(low_hz=lo, high_hz=hi, order=order)))
        meta["band_limit_hz"] = f"{lo:g}, {hi:g}"
        if order != 2:
            meta["band_order"] = str(order)
    rng = np.random.default_rng(seed)
    for c in channels:
        peak = float(np.max(np.abs(out[c])))
        out[c] = out[c] + offset + noise * peak * rng.standard_normal(n)
    return Record(time=t, channels=out, name=name, metadata=meta)
