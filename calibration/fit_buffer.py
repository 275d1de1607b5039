"""Fit the standard device's buffer stiffness k and damping c to the published calibration record.

Record (the project's model notes, reference figures: a commercial 10 kg device, 2019): drop height 72.0 cm on rigid ground; three series
with mean peak forces 7,072 / 7,085 / 7,091 N and pulse lengths 16.08 / 16.11 / 16.14 ms.

The fit matches the means of the three series (peak 7,082.7 N, pulse 16.11 ms) with the package's own
rigid-ground simulation (Gauss-Newton on log k, log c with jax.jacfwd), checks the result against the
closed-form damped SDOF, writes it to lfwd_jax/data/standard_device.json (where Device reads its defaults)
and prints how well each series is matched.

Run:  python calibration/fit_buffer.py [--check] [--force]   (--check: fit and compare, do not write)

The defaults file is rewritten only where the fitted k or c differ from the stored ones by more than
REWRITE_TOL (relative; the fit converges to about 1e-10, so a rerun on another machine or JAX version
reproduces the stored values to that and leaves the tracked file, and the package's defaults, as they are);
``--force`` rewrites it anyway.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf
from lfwd_jax.constants import GRAVITY

SERIES_PEAK_N = (7072.0, 7085.0, 7091.0)
SERIES_PULSE_S = (16.08e-3, 16.11e-3, 16.14e-3)
DROP_HEIGHT_M = 0.720
REWRITE_TOL = 1e-6
OUT = Path(__file__).resolve().parents[1] / "lfwd_jax" / "data" / "standard_device.json"
BASE = dict(drop_mass=10.0, guide_rod_mass=5.0, plate_mass=15.0, plate_radius=0.15, drop_height=DROP_HEIGHT_M,
            buffer_precompression=0.0)
OPTIONS = lf.Options(dt=1e-5, duration=0.03)


def simulated(log_kc):
    """(peak buffer force [N], pulse length [s]) on rigid ground for k, c = exp(log_kc)."""
    k, c = jnp.exp(log_kc[0]), jnp.exp(log_kc[1])
    dev = lf.Device(**BASE, buffer_stiffness=k, buffer_damping=c)
    _, ev = lf.run(dev, lf.Rigid(), OPTIONS, keep=("Fb",))
    return jnp.stack([ev["buffer_force_max_N"][0], ev["contact_duration_s"][0]])


def closed_form(k, c, m=10.0, v1=None):
    """Peak force and pulse length of m x'' + c x' + k x = m g, x(0) = 0, x'(0) = v1 (force k x + c x')."""
    v1 = math.sqrt(2 * GRAVITY * DROP_HEIGHT_M) if v1 is None else v1
    wn = math.sqrt(k / m)
    zeta = c / (2 * math.sqrt(k * m))
    wd = wn * math.sqrt(1 - zeta**2)
    xs = m * GRAVITY / k

    def x_v(t):
        e = math.exp(-zeta * wn * t)
        A, B = -xs, (v1 - zeta * wn * xs) / wd
        x = xs + e * (A * math.cos(wd * t) + B * math.sin(wd * t))
        v = e * ((-zeta * wn * A + wd * B) * math.cos(wd * t) + (-zeta * wn * B - wd * A) * math.sin(wd * t))
        return x, v

    force = lambda t: k * x_v(t)[0] + c * x_v(t)[1]  # noqa: E731
    from scipy.optimize import brentq, minimize_scalar

    T = brentq(force, 0.5 * math.pi / wd, 1.5 * math.pi / wd, xtol=1e-15)
    peak = -minimize_scalar(lambda t: -force(t), bounds=(0, T), method="bounded", options={"xatol": 1e-12}).fun
    return peak, T


def fit(target):
    x = jnp.log(jnp.array([3.5e5, 100.0]))
    f = jax.jit(simulated)
    J = jax.jit(jax.jacfwd(simulated))
    scale = jnp.asarray(target)
    for it in range(30):
        r = (f(x) - scale) / scale
        if float(jnp.max(jnp.abs(r))) < 1e-10:
            break
        Jr = J(x) / scale[:, None]
        x = x - jnp.linalg.solve(Jr, r)
    return np.exp(np.asarray(x)), np.asarray(f(x)), it


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="fit and report only; do not write the defaults file")
    ap.add_argument("--force", action="store_true", help="rewrite the defaults file even where it agrees with the fit")
    args = ap.parse_args()
    target = (float(np.mean(SERIES_PEAK_N)), float(np.mean(SERIES_PULSE_S)))
    (k, c), (peak, pulse), iters = fit(target)
    cf_peak, cf_pulse = closed_form(k, c)
    print(f"fitted buffer: k = {k:.6g} N/m, c = {c:.6g} N s/m  ({iters} Gauss-Newton iterations)")
    print(f"target (mean of 3 series): peak {target[0]:.1f} N, pulse {target[1] * 1e3:.3f} ms")
    print(f"simulated:                 peak {peak:.1f} N, pulse {pulse * 1e3:.3f} ms")
    print(f"closed-form SDOF check:    peak {cf_peak:.1f} N, pulse {cf_pulse * 1e3:.3f} ms")
    rows = []
    for i, (Fp, Tp) in enumerate(zip(SERIES_PEAK_N, SERIES_PULSE_S), 1):
        rows.append({"series": i, "peak_N": Fp, "pulse_ms": Tp * 1e3,
                     "peak_error_percent": 100 * (peak - Fp) / Fp, "pulse_error_percent": 100 * (pulse - Tp) / Tp})
        print(f"  series {i}: peak {Fp:.0f} N ({rows[-1]['peak_error_percent']:+.2f} %), "
              f"pulse {Tp * 1e3:.2f} ms ({rows[-1]['pulse_error_percent']:+.2f} %)")
    if args.check:
        return
    stored = json.loads(OUT.read_text())["device"] if OUT.exists() else {}
    change = max(abs(float(stored.get(key, math.inf)) / v - 1) for key, v in (("buffer_stiffness", k), ("buffer_damping", c)))
    if change <= REWRITE_TOL and not args.force:
        print(f"{OUT.relative_to(OUT.parents[2])} agrees with the fit (k and c within {change:.1e} relative, "
              f"<= {REWRITE_TOL:g}): not rewritten (--force rewrites it)")
        return
    data = {
        "device": {**BASE, "buffer_stiffness": float(k), "buffer_damping": float(c)},
        "calibration": {
            "source": "published calibration record of a commercial 10 kg LFWD (2019), the project's model notes (reference figures)",
            "command": "python calibration/fit_buffer.py",
            "date": datetime.date.today().isoformat(),
            "target_peak_N": target[0],
            "target_pulse_s": target[1],
            "simulated_peak_N": float(peak),
            "simulated_pulse_s": float(pulse),
            "closed_form_peak_N": cf_peak,
            "closed_form_pulse_s": cf_pulse,
            "series": rows,
        },
    }
    tmp = OUT.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(OUT)
    print(f"wrote {OUT.relative_to(OUT.parents[2])}")


if __name__ == "__main__":
    main()
