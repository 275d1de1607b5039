"""Accuracy of the scan against the event-located reference (tests/reference.py), and how it falls with dt.

Prints, per soil model and dt: relative errors of s_max and of the peak buffer force, the RMS error of the
plate-acceleration waveform relative to its peak, and the error of the contact duration.

Run:  python benchmarks/accuracy.py [--dts 4e-5,2e-5,1e-5,5e-6] [--duration 0.06]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import lfwd_jax as lf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from params_ref import ref_params  # noqa: E402
from reference import reference_solution  # noqa: E402

SOILS = {
    "cone": lf.Cone(E_dyn=8e7),
    "sawtooth": lf.SawTooth(E_dyn_l=8e7, E_dyn_u=1.6e8),
    "nearfield": lf.NearField(E_dyn=8e7, K_p=8e7),
    "sawtooth+nearfield": lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7),
    "lumped": lf.Lumped(K=2e7, C=3e4, dM=1.0),
    "rigid": lf.Rigid(),
}


def errors(dev, soil, dt, duration):
    opt = lf.Options(dt=dt, duration=duration)
    series, ev = lf.run(dev, soil, opt, keep=("ap", "Fb"))
    t = np.arange(opt.n_steps + 1) * dt
    r = reference_solution(ref_params(dev, soil), t)
    ap = np.asarray(series["ap"][0])
    peak = max(np.abs(r["ap"]).max(), 1e-30)
    s_err = abs(float(ev["s_max_mm"][0]) * 1e-3 - r["s_max"]) / r["s_max"] if r["s_max"] > 0 else 0.0
    return dict(
        s_max=s_err,
        Fb_max=abs(float(ev["buffer_force_max_N"][0]) - r["Fb_max"]) / r["Fb_max"],
        ap_rms=float(np.sqrt(np.mean((ap - r["ap"]) ** 2)) / peak) if r["s_max"] > 0 else 0.0,
        contact=abs(float(ev["contact_duration_s"][0]) - r["t_first_uplift"]),
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dts", default="4e-5,2e-5,1e-5,5e-6")
    ap.add_argument("--duration", type=float, default=0.06)
    args = ap.parse_args()
    dev = lf.Device()
    dts = [float(x) for x in args.dts.split(",")]
    print(f"| model | dt [s] | s_max rel. err | Fb_max rel. err | a_p RMS / peak | contact duration err [s] |")
    print("|---|---|---|---|---|---|")
    for name, soil in SOILS.items():
        for dt in dts:
            e = errors(dev, soil, dt, args.duration)
            print(f"| {name} | {dt:g} | {e['s_max']:.1e} | {e['Fb_max']:.1e} | {e['ap_rms']:.1e} | {e['contact']:.1e} |")


if __name__ == "__main__":
    main()
