"""Accuracy and cost of the load-driven mode (lfwd_jax.simulate_driven) against its baselines.

1. A half-sine force pulse (7.07 kN, 16 ms, sampled at 5 kHz, 40 ms record) on the four cone-family soils:
   errors of zp and vp (max over the samples / max of the reference) against the independent solve_ivp
   reference (tests/reference_driven.py), for several substeps per sample; wall time of both.
2. The full drop simulation (lf.run, dt = 2 us, weight caught after the rebound) driven by its own buffer
   force sampled at 2 - 250 kHz, the samples joined by lines and by the cubic: errors of zp, vp and ap
   against the drop's plate motion.

Run:  python benchmarks/driven_accuracy.py
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import lfwd_jax as lf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from params_ref import ref_params  # noqa: E402
from reference_driven import reference_driven  # noqa: E402

DEVICE = lf.Device()
SOILS = {
    "cone": lf.Cone(E_dyn=8e7),
    "sawtooth": lf.SawTooth(E_dyn_l=8e7, E_dyn_u=1.6e8),
    "nearfield": lf.NearField(E_dyn=8e7, K_p=8e7),
    "sawtooth+nearfield": lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7),
}


def rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def pulse_table():
    fs, n = 5e3, 200
    t = np.arange(n) / fs
    F = np.where(t < 0.016, 7070.0 * np.sin(np.pi * t / 0.016), 0.0)
    print("## half-sine pulse, fs = 5 kHz, 40 ms: driven vs solve_ivp (DOP853, rtol 1e-12, located reversals)\n")
    print("| model | substeps | step [s] | zp err | vp err | reversals (ours / ref) | ours [ms] | solve_ivp [ms] |")
    print("|---|---|---|---|---|---|---|---|")
    for name, soil in SOILS.items():
        t0 = time.perf_counter()
        ref = reference_driven(ref_params(DEVICE, soil), F, fs)
        t_ref = time.perf_counter() - t0
        for sub in (1, 2, 4, 10, 20):
            out = lf.simulate_driven(soil, F, fs, DEVICE, sub, ("zp", "vp", "n_reversals"))  # compiles
            t0 = time.perf_counter()
            out = lf.simulate_driven(soil, F, fs, DEVICE, sub, ("zp", "vp", "n_reversals"))
            t_ours = time.perf_counter() - t0
            print(f"| {name} | {sub} | {1 / (fs * sub):.0e} | {rel(out['zp'], ref['zp']):.1e} | {rel(out['vp'], ref['vp']):.1e} "
                  f"| {int(out['n_reversals'][-1])} / {ref['n_reversals']} | {t_ours * 1e3:.1f} | {t_ref * 1e3:.0f} |")
    print()


def drop_table():
    soil = SOILS["sawtooth+nearfield"]
    opts = lf.Options(dt=2e-6, duration=0.04, catch=True)
    series, _ = lf.run(DEVICE, soil, opts, keep=("zp", "vp", "ap", "Fb"))
    full = {k: np.asarray(v[0]) for k, v in series.items()}
    print("## sawtooth+nearfield drop (lf.run, dt = 2 us) driven by its own buffer force, joined by lines / by "
          "the cubic (interpolation='cubic')\n")
    print("| sampling [kHz] | substeps | zp err | vp err | ap err | where ap err is largest [ms] |")
    print("|---|---|---|---|---|---|")
    for stride in (250, 100, 50, 25, 10, 5, 2):
        fs = 1.0 / (opts.dt * stride)
        e = {}
        for interp in lf.driven.INTERPOLATIONS:
            out = lf.simulate_driven(soil, full["Fb"][::stride], fs, DEVICE, None, ("zp", "vp", "ap"), interpolation=interp)
            e[interp] = {k: np.abs(out[k] - full[k][::stride]) / np.max(np.abs(full[k])) for k in ("zp", "vp", "ap")}
        sub = lf.driven.default_substeps(fs)
        cells = " | ".join(f"{e['linear'][k].max():.1e} / {e['cubic'][k].max():.1e}" for k in ("zp", "vp", "ap"))
        where = " / ".join(f"{np.argmax(e[i]['ap']) / fs * 1e3:.2f}" for i in lf.driven.INTERPOLATIONS)
        print(f"| {fs / 1e3:g} | {sub} | {cells} | {where} |")
    print()


if __name__ == "__main__":
    pulse_table()
    drop_table()
