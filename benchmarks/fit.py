"""Back-calculation speed and accuracy: lfwd_jax's fit against scipy least_squares on a solve_ivp model.

Both fit the same synthetic records (standard device, saw-tooth + near field, 1 % noise, an offset and an
unknown impact time; made with lfwd_jax.synthetic_record at 10 µs substeps) for E_dyn_l, E_dyn_u, K_p, the
impact time and the offset, from the same starting values. The baseline is what a user would write
without lfwd_jax: scipy.optimize.least_squares (trust region, 2-point Jacobian, x_scale="jac") on
log-parameters, the model integrated by solve_ivp (LSODA, located events) at each evaluation.

Prints: our time per record (one record after compilation; per record in ``fit_many``, whose default on a
CPU runs the records one at a time in one thread per core, and in vmapped chunks, ``vmap=True``), scipy's
time per record, the ratio, and both methods' errors against the truth.

Run:  python benchmarks/fit.py [--records 1000] [--scipy 3] [--fs 10000] [--chunk 100]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import lfwd_jax as lf  # noqa: E402
from scipy_baseline import plate_acceleration_scipy  # noqa: E402

TRUTH = [lf.SawToothNearField(E_dyn_l=e, E_dyn_u=e * r, K_p=kp)
         for e, r, kp in [(5e7, 2.0, 8e7), (8e7, 1.8, 1.2e8), (1.2e8, 1.5, 2e8), (6e7, 2.5, 6e7)]]
START = lf.SawToothNearField(E_dyn_l=1e8, E_dyn_u=2e8, K_p=1e8)
NAMES = ("E_dyn_l", "E_dyn_u", "K_p")


def make_records(n, fs):
    base = [lf.synthetic_record(s, fs=fs, duration=0.07, impact_time=2.5e-3 + 0.3e-3 * i, noise=0.0, name=f"b{i}")
            for i, s in enumerate(TRUTH)]
    rng = np.random.default_rng(1)
    recs, truths = [], []
    for i in range(n):
        b = base[i % len(base)]
        x = b.channels["plate_acceleration_m_s2"]
        noisy = x + rng.normal(0.2, 0.05) + 0.01 * np.max(np.abs(x)) * rng.standard_normal(len(x))
        recs.append(lf.Record(b.time, {"plate_acceleration_m_s2": noisy}, name=f"r{i}"))
        truths.append(TRUTH[i % len(base)])
    return recs, truths


def scipy_fit(rec, device=lf.Device()):
    from scipy.optimize import least_squares

    t = rec.time
    y = rec.channels["plate_acceleration_m_s2"]
    sel = t <= 0.06
    t, y = t[sel], y[sel]
    k1 = int(np.argmax(np.abs(y - np.median(y[:20])) > 0.1 * np.max(np.abs(y))))
    x0 = np.array([np.log(START.E_dyn_l), np.log(START.E_dyn_u), np.log(START.K_p), t[k1] - 3e-4, np.median(y[:20])])

    def model(x):
        soil = lf.SawToothNearField(E_dyn_l=float(np.exp(x[0])), E_dyn_u=float(np.exp(x[1])), K_p=float(np.exp(x[2])))
        s = lf.assemble(device, soil.coefficients(device.plate_radius))
        p = {k: float(getattr(s, k)) for k in ("m", "M", "k", "c", "v1", "K_l", "K_u", "C_l", "C_u", "K_p")}
        a = np.zeros_like(t)
        post = t >= x[3]
        if post.any():
            try:
                a[post] = plate_acceleration_scipy(p, t[post] - x[3], rtol=1e-8, atol=1e-12)
            except ValueError:  # solve_ivp's event location can fail (f(a), f(b) of the same sign)
                return np.full_like(y, 1e3)
        return a + x[4] - y

    sol = least_squares(model, x0, x_scale="jac", method="trf")
    return dict(zip(NAMES, np.exp(sol.x[:3]))), sol.nfev


def errors(est, truth):
    return {k: est[k] / getattr(truth, k) - 1 for k in NAMES}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=1000)
    ap.add_argument("--scipy", type=int, default=3, help="records fitted with scipy")
    ap.add_argument("--fs", type=float, default=10_000.0)
    ap.add_argument("--chunk", type=int, default=100)
    args = ap.parse_args()
    recs, truths = make_records(max(args.records, args.scipy, 4), args.fs)

    t0 = time.perf_counter()
    lf.fit(recs[0], soil=START)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    singles = [lf.fit(r, soil=START) for r in recs[1:6]]
    t_single = (time.perf_counter() - t0) / 5
    err_single = [errors(r.parameters, tr) for r, tr in zip(singles, truths[1:6])]

    def timed_many(**how):
        t0 = time.perf_counter()
        batch = lf.fit_many(recs[: args.records], soil=START, chunk=args.chunk, progress=False, **how)
        t = time.perf_counter() - t0
        ok = [r for r in batch.results if r is not None and r.converged]
        err = np.array([[abs(e) for e in errors(r.parameters, tr).values()]
                        for r, tr in zip(batch.results, truths) if r is not None and r.converged])
        return t, len(ok), err

    # the default on a CPU: each record by the program of lf.fit (compiled above), in one thread per core
    t_batch, n_ok, err_batch = timed_many()
    # the vmapped chunks an accelerator gets by default (compiled first, on one chunk)
    lf.fit_many(recs[: args.chunk], soil=START, chunk=args.chunk, progress=False, vmap=True)
    t_vmap, n_ok_vmap, err_vmap = timed_many(vmap=True)

    print(f"ours: one record {t_single * 1e3:.0f} ms (first call {t_first:.1f} s), fit_many {t_batch:.1f} s for "
          f"{args.records} records ({n_ok} converged), vmapped chunks {t_vmap:.1f} s ({n_ok_vmap})", flush=True)
    t0 = time.perf_counter()
    sp = [scipy_fit(r) for r in recs[: args.scipy]]
    t_scipy = (time.perf_counter() - t0) / args.scipy
    err_scipy = np.array([[abs(e) for e in errors(est, tr).values()] for (est, _), tr in zip(sp, truths)])

    import jax

    print(f"load average: {os.getloadavg()[0]:.2f}; fs = {args.fs:g} Hz; devices: {jax.devices()}")
    print("| method | time per record | max rel. error E_dyn_l / E_dyn_u / K_p | note |")
    print("|---|---|---|---|")
    es = np.max(np.abs([[*e.values()] for e in err_single]), axis=0)
    print(f"| lfwd_jax fit, one record | {t_single * 1e3:.0f} ms | {es[0]:.2%} / {es[1]:.2%} / {es[2]:.2%} | first call {t_first:.1f} s incl. compile |")
    for label, t, n, err in ((f"fit_many, {args.records} records", t_batch, n_ok, err_batch),
                             (f"fit_many(vmap=True), chunks of {args.chunk}", t_vmap, n_ok_vmap, err_vmap)):
        eb = err.max(axis=0)
        print(f"| lfwd_jax {label} | {t / args.records * 1e3:.1f} ms | {eb[0]:.2%} / {eb[1]:.2%} / {eb[2]:.2%} | "
              f"{t:.1f} s total, {n}/{args.records} converged |")
    ec = err_scipy.max(axis=0)
    print(f"| scipy least_squares + solve_ivp | {t_scipy * 1e3:.0f} ms | {ec[0]:.2%} / {ec[1]:.2%} / {ec[2]:.2%} | "
          f"{np.mean([n for _, n in sp]):.0f} model evaluations per fit |")
    print(f"speed-up: one record {t_scipy / t_single:.1f}x, batch {t_scipy / (t_batch / args.records):.1f}x")


if __name__ == "__main__":
    main()
