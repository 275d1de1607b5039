"""Synthetic field records made with the independent reference solver (tests/reference.py), not the scan.

A record samples the reference solution at t_k = k / fs after a trigger; the impact happens at
``impact_time``; before it the plate is at rest. Sensor effects: constant offset, white noise of a
fraction of the peak. Several drops are separate impacts ``spacing`` apart, each from rest (the linear
saw-tooth model is translation invariant, so a drop from the previous drop's plastic state gives the same
acceleration, velocity and force; the displacement channel gets the accumulated permanent set).
"""
from __future__ import annotations

import numpy as np

import lfwd_jax as lf
from conftest import ref_params
from reference import reference_solution  # noqa: F401  (the independent solver)

COLUMN_SERIES = {
    "plate_acceleration_m_s2": "ap",
    "plate_velocity_m_s": "vp",
    "plate_displacement_m": "zp",
    "buffer_force_N": "Fb",
}


def device_chain(x, fs, low=8.0, high=100.0, order=2):
    """x through a band limit as scipy builds it (Butterworth sections of ``order`` each side; by default the
    device's 8-100 Hz chain of order 2), from rest: independent of lfwd_jax's own filter."""
    from scipy.signal import butter, sosfilt

    sos = np.vstack([butter(order, low, "highpass", fs=fs, output="sos"), butter(order, high, "lowpass", fs=fs, output="sos")])
    return sosfilt(sos, x)


_CACHE: dict = {}


def _reference(params, t_eval):
    key = (repr(sorted(params.items())), t_eval[0], len(t_eval), t_eval[-1])
    if key not in _CACHE:
        _CACHE[key] = reference_solution(params, t_eval, catch=True)
    return _CACHE[key]


def reference_record(soil, fs=10_000.0, impact_time=3.1e-3, duration=0.07, noise=0.01, offset=0.5, seed=0,
                     device=None, channels=("plate_acceleration_m_s2",), drops=1, spacing=0.25, name=None):
    device = lf.Device() if device is None else device
    params = ref_params(device, soil)
    total = duration + (drops - 1) * spacing
    n = int(round(total * fs))
    t = np.arange(n) / fs
    out = {c: np.zeros(n) for c in channels}
    rest = 0.0
    for d in range(drops):
        t0 = impact_time + d * spacing
        end = t0 + spacing if d < drops - 1 else np.inf
        sel = (t >= t0) & (t < end)
        ref = _reference(params, t[sel] - t0)
        for c in channels:
            x = ref[COLUMN_SERIES[c]]
            if c == "plate_displacement_m":
                out[c][t >= t0] = rest  # at rest until the next impact
                x = x + rest
            out[c][sel] = x
        if "plate_displacement_m" in channels:
            rest += float(ref["zp"][-1])
    rng = np.random.default_rng(seed)
    for c in channels:
        peak = np.max(np.abs(out[c]))
        out[c] = out[c] + offset * (1.0 if c == "plate_acceleration_m_s2" else peak / 50.0) \
            + noise * peak * rng.standard_normal(n)
    return lf.Record(time=t, channels=out, name=name or f"ref_{soil.name}_{int(fs)}_{seed}")
