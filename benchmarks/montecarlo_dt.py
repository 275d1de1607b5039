"""What a coarser time step costs the Monte Carlo figures: every figure of ``lf.montecarlo``'s chunk program
at dt = 1e-4 ... 1e-3 s against the same samples at dt = 1e-5 s (the propagators are exact between switches,
so the fine run is the reference to about 1e-10).

    python benchmarks/montecarlo_dt.py               # the benchmark's box (benchmarks/montecarlo.py), 512 samples
    python benchmarks/montecarlo_dt.py --wide 256    # every soil and device field varied, binned by period / dt

The chunk program is run directly (``montecarlo.run_chunks``), without the dt check of ``lf.montecarlo``
(1/20 of the stiffest mode's period at the corners of the box), to show what the steps beyond it cost. With
``--wide`` each sample's errors are binned by its own period / dt (from ``solver.mode_rates``); samples whose
decay or near-field node is too fast for the step (the other two checks) are left out.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import lfwd_jax as lf
import lfwd_jax.montecarlo as mcm
from lfwd_jax.solver import mode_rates
from lfwd_jax.system import assemble

sys.path.insert(0, str(Path(__file__).resolve().parent))
from montecarlo import DURATION, SCENARIO  # noqa: E402

LN = lambda median, cov: {"dist": "lognormal", "median": median, "cov": cov}  # noqa: E731
U = lambda low, high: {"dist": "uniform", "low": low, "high": high}  # noqa: E731
WIDE = {"soil": {"E_dyn_l": LN(8e7, 0.8), "E_dyn_u": LN(1.6e8, 0.8), "K_p": LN(1e8, 1.0), "poisson": U(0.15, 0.48),
                 "density": U(1600, 2300)},
        "device": {"drop_mass": U(8, 15), "plate_mass": U(12, 25), "plate_radius": U(0.1, 0.2), "drop_height": U(0.3, 1.0),
                   "buffer_stiffness": LN(3.6e5, 0.5), "buffer_damping": LN(400, 0.5), "buffer_precompression": U(0, 2e-3)}}
REF_DT = 1e-5
DTS = (1e-4, 2e-4, 5e-4, 1e-3)
BINS = (0, 4, 6, 8, 10, 12, 15, 20, np.inf)


def errors(out, ref, keys):
    """Per sample and figure: relative error; the permanent set relative to s_max; n_uplifts absolute."""
    e = {}
    for j, k in enumerate(keys):
        if k == "n_uplifts":
            e[k] = np.abs(out[:, j] - ref[:, j])
        elif k == "permanent_set_mm":
            e[k] = np.abs(out[:, j] - ref[:, j]) / np.abs(ref[:, keys.index("s_max_mm")])
        else:
            e[k] = np.abs(out[:, j] / ref[:, j] - 1)
    return e


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=512)
    ap.add_argument("--wide", type=int, metavar="N", help="N samples of the wide box instead, binned by period / dt")
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    keys = list(mcm.OUTPUT_KEYS)
    if args.wide:
        scen = lf.from_dict({"soil": SCENARIO["soil"]})
        make = lambda dt: mcm.study(scen, samples=args.wide, seed=args.seed, vary=WIDE, dt=dt, duration=0.06)  # noqa: E731
    else:
        scen = lf.from_dict(SCENARIO)
        make = lambda dt: mcm.study(scen, samples=args.samples, dt=dt, duration=DURATION)  # noqa: E731
    tables = {dt: mcm.run_chunks(make(dt))[0] for dt in (REF_DT,) + DTS}
    st = make(REF_DT)
    d = len(st.names)
    ref = tables[REF_DT][:, d:]
    print(f"{'dt':>8} " + " ".join(f"{k:>12.12}" for k in keys))
    if not args.wide:
        for dt in DTS:
            e = errors(tables[dt][:, d:], ref, keys)
            print(f"{dt:>8g} " + " ".join(f"{np.max(e[k]):>12.1e}" for k in keys))
        return
    rates = []
    for theta in tables[REF_DT][:, :d]:
        device, soil = mcm._models(st, [float(x) for x in theta])
        rates.append(mode_rates(assemble(device, soil.coefficients(device.plate_radius))))
    omega, real, fastest = np.array(rates).T
    period = 2 * np.pi / omega
    print(f"periods {period.min() * 1e3:.3g}-{period.max() * 1e3:.3g} ms (median {np.median(period) * 1e3:.3g})")
    worst = {}
    for dt in DTS:
        e = errors(tables[dt][:, d:], ref, keys)
        ok = (real * dt <= 1.0) & (fastest * dt / 2.0**st.options.squarings <= 0.5)
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            m = ok & (period / dt >= lo) & (period / dt < hi)
            if m.any():
                n, w = worst.get((lo, hi), (0, {k: 0.0 for k in keys}))
                worst[(lo, hi)] = (n + int(m.sum()), {k: max(w[k], float(np.max(e[k][m]))) for k in keys})
    print("worst over the dts, by the sample's period / dt (n: samples x dts in the bin)")
    for (lo, hi), (n, w) in sorted(worst.items()):
        print(f"[{lo:g},{hi:g}) n={n:<4d}" + " ".join(f"{w[k]:>12.1e}" for k in keys))


if __name__ == "__main__":
    main()
