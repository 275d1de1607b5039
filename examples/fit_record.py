"""Back-calculate E_dyn,l, E_dyn,u and K_p from a plate-acceleration record, with 95 % intervals.

The record examples/records/site_a.csv is synthetic (made by ``--make``: lfwd_jax.synthetic_record at 10 µs
substeps, 10 kHz, 1 % noise, an offset of 0.35 m/s² and an impact 3.37 ms after the trigger that the fit is
not told). The fit starts from the values of examples/standard_test.toml.

Run:  python examples/fit_record.py            (writes examples/figures/site_a_fit.png and .json)
      python examples/fit_record.py --make     (re-creates the record first)
The same from the command line:
      lfwd fit examples/records/site_a.csv --scenario examples/standard_test.toml --fit E_dyn_l,E_dyn_u,K_p \\
           --json examples/figures/site_a_fit.json --plot examples/figures/site_a_fit.png
"""
from __future__ import annotations

import sys
from pathlib import Path

import lfwd_jax as lf

HERE = Path(__file__).resolve().parent
RECORD = HERE / "records" / "site_a.csv"
TRUTH = lf.SawToothNearField(E_dyn_l=6.5e7, E_dyn_u=1.45e8, K_p=1.1e8)


def make():
    rec = lf.synthetic_record(TRUTH, fs=10_000, duration=0.08, impact_time=3.37e-3, noise=0.01, offset=0.35, seed=7,
                              name="site_a.csv")
    rec.write(RECORD, {"note": "synthetic: E_dyn_l = 6.5e7 Pa, E_dyn_u = 1.45e8 Pa, K_p = 1.1e8 N/m (examples/fit_record.py --make)"})


def main():
    if "--make" in sys.argv or not RECORD.exists():
        make()
    scen = lf.load(HERE / "standard_test.toml")
    res = lf.fit(RECORD, scen, parameters=["E_dyn_l", "E_dyn_u", "K_p"])
    print(res.summary())
    print("truth:", ", ".join(f"{k} = {getattr(TRUTH, k):.4g}" for k in res.parameters))
    # the decision figure: the fitted model's Evd with its interval, against the true soil's (one drop from rest)
    true_evd = float(lf.run_reduced(scen.device, TRUTH, lf.Options(dt=2e-5, duration=0.06))["Evd_MN_m2"][0])
    lo, hi = res.evaluation["ci95"]["Evd_MN_m2"]
    print(f"Evd: fitted {res.evaluation['Evd_MN_m2']:.4g} MN/m² [{lo:.4g}, {hi:.4g}], truth {true_evd:.4g} MN/m²")
    out = HERE / "figures"
    out.mkdir(exist_ok=True)
    res.plot(out / "site_a_fit.png")
    res.to_json(out / "site_a_fit.json")
    print(f"wrote {out / 'site_a_fit.png'} and {out / 'site_a_fit.json'}")


if __name__ == "__main__":
    main()
