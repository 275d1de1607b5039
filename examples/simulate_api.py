"""The Python API in a few lines: simulate the standard test, plot it, sweep a modulus with jax.vmap and
take a sensitivity by automatic differentiation.

Run from the repository root:  python examples/simulate_api.py
Writes examples/figures/standard_test.png and examples/figures/evd_vs_modulus.png.
"""
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import lfwd_jax as lf  # noqa: E402

FIGURES = Path(__file__).resolve().parent / "figures"
FIGURES.mkdir(exist_ok=True)

# 1. The standard test: 3 pre-load + 3 measuring drops on a saw-tooth soil with a near-field spring.
soil = lf.SawToothNearField(E_dyn_l=8e7, E_dyn_u=1.6e8, K_p=8e7)
res = lf.simulate(soil, lf.STANDARD_DEVICE, drops=6)
print(res.summary())
res.plot(FIGURES / "standard_test.png")

# 2. lf.run is pure: vmap it over the loading modulus (one drop, 30 ms records).
opts = lf.Options(duration=0.03)
dev = lf.STANDARD_DEVICE


def evd_of(E_dyn_l):
    s = lf.SawToothNearField(E_dyn_l=E_dyn_l, E_dyn_u=2.0 * E_dyn_l, K_p=8e7)
    _, ev = lf.run(dev, s, opts)
    return ev["Evd_MN_m2"][0]


E = jnp.linspace(3e7, 1.5e8, 9)
evds = jax.vmap(evd_of)(E)

# 3. ... and differentiate it: d Evd / d E_dyn_l at 8e7 Pa. jax.grad gives the same number; forward mode
#    (jax.jacfwd) is the better choice for a few parameters: it compiles several times faster here.
slope = jax.jacfwd(evd_of)(8e7)
print(f"d Evd / d E_dyn_l at 80 MN/m2: {float(slope) * 1e6:.4f} (MN/m2 per MN/m2)")

fig, ax = plt.subplots(figsize=(6, 4))
ax.plot(E / 1e6, evds, "o-", label="simulated (jax.vmap)")
e0 = float(evd_of(8e7))
ax.plot([60, 100], [e0 - 20e6 * float(slope), e0 + 20e6 * float(slope)], "r--", label="tangent (jax.jacfwd)")
ax.set(xlabel="E_dyn,l [MN/m²] (E_dyn,u = 2 E_dyn,l, K_p = 80 MN/m)", ylabel="Evd [MN/m²]",
       title="Test result Evd against the soil's loading modulus")
ax.grid(alpha=0.3)
ax.legend()
fig.savefig(FIGURES / "evd_vs_modulus.png", dpi=130, bbox_inches="tight")
print(f"figures written to {FIGURES}")
