"""Do the fit's intervals hold on band-limited records? Coverage and scatter over noise seeds.

Records of the event-located reference solver (tests/records_ref.py, not the scan that is fitted) of one of
tests/test_fit.py's soils, standard device, 70 ms, an off-grid impact time, through scipy's 8-100 Hz
Butterworth sections (the device's chain), with 1 % of the peak as noise:
  before  the noise enters before the chain (sensor noise: it comes out band-limited),
  after   independent noise added after the chain (the converter's),
  mix     1 % before and 1 % after.
The fitted channel (--channel):
  acceleration     the plate acceleration (the default);
  velocity         the plate velocity from a geophone: its own noise, through the chain;
  device-velocity  the velocity the device integrates from its band-limited accelerometer (the acceleration's
                   noise through the chain, then scipy's cumulative trapezoid; noise "after" is added to the
                   velocity).
Every record is fitted by lf.fit_many with the record's band limit. Prints, per parameter, the scatter of the
estimates over the seeds divided by the median reported sd, the mean and RMS of the z-scores
(estimate - truth) / sd, and the share of 95 % intervals that hold the truth; and the median of the noise
model's filtered share of the variance, of its degrees of freedom and of the intervals' widening.

Run:  python benchmarks/band_limited_coverage.py [--soil medium] [--fs 5000] [--seeds 24] [--noise before]
      [--channel acceleration]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import lfwd_jax as lf  # noqa: E402
from test_fit import SOILS, START  # noqa: E402
from test_fit_modes import CHAIN_CHANNELS, _chain_record  # noqa: E402 (scipy's 8-100 Hz sections)


def records(soil, fs: float, seeds: int, noise: str, channel: str = "acceleration") -> list:
    return [_chain_record(soil, fs, seed, noise=noise, channel=channel, name=f"{noise}{seed}") for seed in range(seeds)]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--soil", choices=sorted(SOILS), default="medium")
    ap.add_argument("--fs", type=float, default=5_000.0)
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--noise", choices=("before", "after", "mix"), default="before")
    ap.add_argument("--channel", choices=sorted(CHAIN_CHANNELS), default="acceleration")
    a = ap.parse_args(argv)
    truth = SOILS[a.soil]
    t0 = time.perf_counter()
    fits = lf.fit_many(records(truth, a.fs, a.seeds, a.noise, a.channel), soil=START, channel=CHAIN_CHANNELS[a.channel][0],
                       progress=False, chunk=a.seeds).results
    noise = [r.residual_noise for r in fits]
    where = {"before": "before the filter", "after": "after the filter", "mix": "before and after the filter"}[a.noise]
    print(f"{a.soil} soil, {a.channel}, {a.fs:g} Hz, noise {where}, {a.seeds} seeds: "
          f"{sum(r.converged for r in fits)} converged ({time.perf_counter() - t0:.1f} s)")
    print(f"  noise model: filtered share {np.median([x['chain_fraction'] or 0.0 for x in noise]):.3f}, "
          f"integrated after the filter in {sum(bool(x.get('chain_integrated')) for x in noise)} of {len(noise)}, "
          f"degrees of freedom {np.median([x['dof'] for x in noise]):.1f} (the smallest of a fit's parameters), "
          f"sd / independent-noise sd {np.median([x['interval_factor'] for x in noise]):.2f} (medians)")
    for k in ("E_dyn_l", "E_dyn_u", "K_p"):
        vals = np.array([r.parameters[k] for r in fits])
        sd = np.median([r.std[k] for r in fits])
        z = np.array([(r.parameters[k] - getattr(truth, k)) / r.std[k] for r in fits])
        inside = np.mean([r.ci95[k][0] <= getattr(truth, k) <= r.ci95[k][1] for r in fits])
        print(f"  {k:8s} scatter / sd {np.std(vals) / sd:5.2f}   z mean {z.mean():+.2f}  z RMS {np.sqrt(np.mean(z * z)):.2f}"
              f"   95 % intervals holding the truth {inside:.2f}")


if __name__ == "__main__":
    main()
