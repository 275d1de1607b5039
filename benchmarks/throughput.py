"""Throughput of the scan against the usual way (scipy solve_ivp with events), side by side in one run.

Full saw-tooth + near-field model, standard device, 40 ms records. Prints: compile time, one run after
compilation, vmapped sims/s over a batch (at the default dt and at a coarse dt), the cost of jacfwd
relative to the forward run, scipy's sims/s, and the ratios.

Run:  python benchmarks/throughput.py [--batch 1024] [--scipy 20]
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf
from scipy_baseline import simulate_scipy


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--scipy", type=int, default=20, help="number of scipy runs")
    args = ap.parse_args()
    dev = lf.Device()
    rng = np.random.default_rng(0)
    E = rng.uniform(5e7, 1.5e8, args.batch)

    def one(E, opt):
        soil = lf.SawToothNearField(E_dyn_l=E, E_dyn_u=2 * E, K_p=E)
        _, ev = lf.run(dev, soil, opt, keep=("zp",))
        return ev["s_max_mm"][0]

    rows = []
    for dt in (1e-5, 1e-4):
        opt = lf.Options(dt=dt, duration=0.04)
        f = jax.jit(lambda e: one(e, opt))
        t0 = time.perf_counter()
        f(8e7).block_until_ready()
        t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        for e in E[:10]:
            f(float(e)).block_until_ready()  # a Python float: np.float64 would retrace
        t_single = (time.perf_counter() - t0) / 10
        fv = jax.jit(jax.vmap(lambda e: one(e, opt)))
        fv(jnp.asarray(E)).block_until_ready()
        t0 = time.perf_counter()
        fv(jnp.asarray(E)).block_until_ready()
        rate = args.batch / (time.perf_counter() - t0)
        g = jax.jit(jax.jacfwd(lambda e: one(e, opt)))
        g(8e7).block_until_ready()
        t0 = time.perf_counter()
        for e in E[:10]:
            g(float(e)).block_until_ready()
        t_grad = (time.perf_counter() - t0) / 10
        rows.append((dt, t_compile, t_single, rate, t_grad / t_single))

    s = lf.assemble(dev, lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7).coefficients(0.15))
    t0 = time.perf_counter()
    for e in E[: args.scipy]:
        co = lf.SawToothNearField(E_dyn_l=e, E_dyn_u=2 * e, K_p=e).coefficients(0.15)
        p = dict(m=10.0, M=float(s.M), k=float(s.k), c=float(s.c), v1=float(s.v1), K_l=float(co.K_l),
                 K_u=float(co.K_u), C_l=float(co.C_l), C_u=float(co.C_u), K_p=float(co.K_p))
        simulate_scipy(p, duration=0.04)
    scipy_rate = args.scipy / (time.perf_counter() - t0)
    print(f"devices: {jax.devices()}")
    print("| dt [s] | compile [s] | one run [ms] | vmapped sims/s (batch %d) | jacfwd / forward | vs scipy |" % args.batch)
    print("|---|---|---|---|---|---|")
    for dt, tc, ts, rate, gr in rows:
        print(f"| {dt:g} | {tc:.2f} | {ts * 1e3:.2f} | {rate:,.0f} | {gr:.2f} | {rate / scipy_rate:.1f}x |")
    print(f"scipy solve_ivp (LSODA, rtol 1e-8, located events): {scipy_rate:.1f} sims/s")


if __name__ == "__main__":
    main()
