"""Does the fit find the minimum on band-limited records? A sweep over soils, sampling rates, bands and channels.

Records of the event-located reference solver (tests/records_ref.py, not the scan that is fitted), standard
device, 70 ms, 1 % of the peak as sensor noise, an impact time drawn in [2, 4.5] ms, through scipy's
Butterworth sections: 8-100 Hz of order 2 (the paper's device) and 4-150 Hz of order 4 (a steeper chain).
Soils: tests/test_fit.py's soft, medium and stiff, and two drawn at random (seeded). Channels: the plate
acceleration and a geophone's velocity. Three records per soil, fitted by lf.fit_many from test_fit.START
with the record's band limit. Each group prints how many converged, the median and least R^2, how many fall
below R^2 = 0.9999 (a flag, not a proof, of a chain stopped away from the minimum: most fits here reach
0.99995 or more, but noise through the chain at 2 kHz can leave the minimum itself lower), and the largest
|estimate - truth| / sd; the totals follow. Compare versions by running the script with PYTHONPATH set to
another commit's package (git archive COMMIT lfwd_jax | tar -x -C DIR).

Run:  python benchmarks/band_limited_sweep.py [--fs 2000,5000,10000] [--refine N] [--starts N] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import lfwd_jax as lf  # noqa: E402
from records_ref import reference_record  # noqa: E402
from test_fit import SOILS, START  # noqa: E402
from records_ref import device_chain as _device_chain  # noqa: E402 (scipy's Butterworth sections)

BANDS = ((8.0, 100.0, 2), (4.0, 150.0, 4))
CHANNELS = ("plate_acceleration_m_s2", "plate_velocity_m_s")
NAMES = ("E_dyn_l", "E_dyn_u", "K_p")


def soils(rng) -> dict:
    out = dict(SOILS)
    for j in range(2):
        e = float(np.exp(rng.uniform(np.log(3e7), np.log(2.5e8))))
        out[f"rand{j}"] = lf.SawToothNearField(E_dyn_l=e, E_dyn_u=e * rng.uniform(1.3, 2.5), K_p=e * rng.uniform(0.8, 2.5))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fs", default="2000,5000,10000", help="sampling rates [Hz], comma-separated")
    ap.add_argument("--json", help="write every fit's figures here")
    ap.add_argument("--refine", type=int, help="the fit's refine (chains per start; default lf.fit's)")
    ap.add_argument("--starts", type=int, help="the fit's starts (size of the design; default lf.fit's)")
    args = ap.parse_args(argv)
    extra = {k: v for k, v in (("refine", args.refine), ("starts", args.starts)) if v is not None}
    rng = np.random.default_rng(2026)
    truths = soils(rng)
    rows = []
    for fs in (float(f) for f in args.fs.split(",")):
        for lo, hi, order in BANDS:
            for col in CHANNELS:
                recs, meta = [], []
                for name, s in truths.items():
                    for seed in range(3):
                        imp = 2.0e-3 + 2.5e-3 * rng.random()
                        raw = reference_record(s, fs=fs, impact_time=imp, seed=900 + seed, offset=0.0, channels=(col,),
                                               name=f"{name}{seed}")
                        recs.append(lf.Record(raw.time, {col: _device_chain(raw.channels[col], fs, lo, hi, order)}, name=raw.name))
                        meta.append((name, imp))
                t0 = time.perf_counter()
                fits = lf.fit_many(recs, soil=START, channel=col, band_limit=lf.BandLimit(lo, hi, order), progress=False,
                                   chunk=len(recs), **extra).results
                took = time.perf_counter() - t0
                group = []
                for r, (name, imp) in zip(fits, meta):
                    s = truths[name]
                    z = max(abs(r.parameters[k] - getattr(s, k)) / r.std[k] if r.std[k] > 0 else np.inf for k in NAMES)
                    group.append(dict(fs=fs, band=[lo, hi, order], channel=col, soil=name, converged=r.converged,
                                      r_squared=r.r_squared, z_max=z, impact_error_s=r.impact_time_s[0] - imp,
                                      iterations=r.iterations,
                                      relative_error={k: r.parameters[k] / getattr(s, k) - 1 for k in NAMES}))
                rows += group
                r2 = [g["r_squared"] for g in group]
                print(f"{fs:6.0f} Hz  {lo:g}-{hi:g} Hz order {order}  {col:24s} {sum(g['converged'] for g in group):2d}/{len(group)} "
                      f"converged  R^2 median {np.median(r2):.5f} least {min(r2):.5f}  below 0.9999: "
                      f"{sum(x < 0.9999 for x in r2)}  max |z| {max(g['z_max'] for g in group):.1f}  ({took:.0f} s)", flush=True)
    print(f"all: {sum(g['converged'] for g in rows)}/{len(rows)} converged, {sum(g['r_squared'] < 0.9999 for g in rows)} "
          f"below R^2 = 0.9999, {sum(g['z_max'] > 4 for g in rows)} with |z| > 4")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
