"""``lfwd demo``: the whole story on embedded defaults, with no input files.

1. Simulate the standard test (3 pre-load + 3 measuring drops) on a default soil and print what the device
   shows: s_max per drop, Evd and s/v.
2. Make a realistic record of the first drop: 10 kHz, 1 % noise, an offset and an unknown impact time.
3. Back-calculate E_dyn,l, E_dyn,u and K_p from it, with 95 % intervals.
4. Run a small Monte Carlo study of Evd for an uncertain soil.
5. Save the figures, the record and the results into one folder, and say where.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from .device import Device
from .soil import SawToothNearField

#: The demo's soil: a well-compacted base course (E_dyn,u / E_dyn,l = 2, a near-field spring).
DEMO_SOIL = SawToothNearField(E_dyn_l=8.0e7, E_dyn_u=1.6e8, K_p=1.0e8)

#: What the fit starts from (as a scenario would give it): off by 25-40 %.
DEMO_START = SawToothNearField(E_dyn_l=1.1e8, E_dyn_u=2.2e8, K_p=6.0e7)


def run_demo(out_dir="lfwd_demo", quiet: bool = False, samples: int = 2000) -> dict:
    """Run the demo, write into ``out_dir`` and return a dict of what was written and found."""
    from . import api, inverse
    from ._io import commit_outputs
    from .plotting import figure_writer, plot_result
    from .solver import Options
    from .synthetic import synthetic_record

    say = (lambda *a: None) if quiet else print
    out = Path(out_dir)
    t0 = time.perf_counter()
    device = Device()

    say("1. The standard test on the demo soil (3 pre-load + 3 measuring drops): saw-tooth + near field, "
        f"E_dyn_l = {float(DEMO_SOIL.E_dyn_l) / 1e6:g} MPa, E_dyn_u = {float(DEMO_SOIL.E_dyn_u) / 1e6:g} MPa, "
        f"K_p = {float(DEMO_SOIL.K_p) / 1e6:g} MN/m; dt = 50 µs (its figures agree with a 10 µs run to 1e-6 or better)")
    sim = api.simulate(DEMO_SOIL, device, Options(dt=5e-5, duration=0.04, drops=6))
    say(sim.summary())

    say("\n2. A realistic record of drop 1: 10 kHz, 1 % noise, an offset of 0.4 m/s², impact 3.2 ms after the trigger")
    rec = synthetic_record(DEMO_SOIL, device, fs=10_000.0, duration=0.07, impact_time=3.2e-3, noise=0.01,
                           offset=0.4, seed=2026, name="demo_record.csv")

    say("\n3. Back-calculation of E_dyn_l, E_dyn_u and K_p from the record (starting 25-40 % off)")
    fit = inverse.fit(rec, soil=DEMO_START, device=device)
    say(fit.summary())
    truth = {k: float(getattr(DEMO_SOIL, k)) for k in fit.parameters}
    say("  truth: " + ", ".join(f"{k} = {v * inverse.display_unit(k)[1]:.4g} {inverse.display_unit(k)[0]}"
                                for k, v in truth.items()))

    writers = [
        (out / "demo_record.csv", lambda tmp: rec.write(tmp, atomic=False)),
        (out / "simulation.png", figure_writer(plot_result(sim), out / "simulation.png")),
        (out / "simulation.json", sim.write_json_to),
        (out / "fit.png", figure_writer(fit.plot(), out / "fit.png")),
        (out / "fit.json", fit.write_json_to),
    ]
    summary = {"simulation": sim.summary_dict(), "fit": fit.summary_dict(), "truth": truth}

    mc = _monte_carlo(device, samples, say)
    writers += [(out / name, fn) for name, fn in mc["writers"]]
    summary["montecarlo"] = mc["summary"]

    def write_summary(tmp):
        with open(tmp, "w") as fh:
            json.dump(summary, fh, indent=2, default=str)
            fh.write("\n")

    writers.append((out / "demo.json", write_summary))
    commit_outputs(writers)
    print(f"{'' if quiet else chr(10)}Wrote {', '.join(str(p.name) for p, _ in writers)} into {out.resolve()}/ "
          f"({time.perf_counter() - t0:.0f} s)")  # also with --quiet: where the results went
    return {"out_dir": str(out.resolve()), "files": [str(p) for p, _ in writers], "fit": fit, "simulation": sim}


def _monte_carlo(device, samples, say):
    """Evd of the demo soil when E_dyn_l (lognormal, 25 %) and K_p (uniform) are uncertain."""
    from .montecarlo import montecarlo
    from .plotting import figure_writer
    from .scenario import from_dict

    say(f"\n4. Monte Carlo: {samples} drops; E_dyn_l and E_dyn_u lognormal (medians 80 / 160 MPa, cov 25 %, "
        "correlation 0.8), K_p uniform on 50-200 MN/m")
    scen = from_dict({"soil": {"model": DEMO_SOIL.name, "E_dyn_l": float(DEMO_SOIL.E_dyn_l),
                               "E_dyn_u": float(DEMO_SOIL.E_dyn_u), "K_p": float(DEMO_SOIL.K_p)},
                      "device": {k: float(getattr(device, k)) for k in type(device)._data_fields}})
    vary = {"soil": {"E_dyn_l": {"dist": "lognormal", "median": 8e7, "cov": 0.25},
                     "E_dyn_u": {"dist": "lognormal", "median": 1.6e8, "cov": 0.25},
                     "K_p": {"dist": "uniform", "low": 5e7, "high": 2e8}}}
    corr = {"names": ["soil.E_dyn_l", "soil.E_dyn_u"], "matrix": [[1.0, 0.8], [0.8, 1.0]]}
    mc = montecarlo(scen, samples=samples, seed=7, vary=vary, correlation=corr)
    say(mc.summary())
    fig = mc.plot()
    return {"writers": [("montecarlo.png", figure_writer(fig, "montecarlo.png")), ("montecarlo.csv", mc.write_csv_to)],
            "summary": mc.summary_dict()}
