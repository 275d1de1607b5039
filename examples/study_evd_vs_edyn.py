"""Parametric study: Evd against the soil's constrained modulus E_dyn, for both Poisson branches of the cone.

nu <= 1/3 ("non-cohesive"): eq (2), no trapped mass; 1/3 < nu < 1/2 ("cohesive"): eq (3) and the trapped
mass of eq (4a) (model notes item 1, restated in docs/departures.md). One drop on Wolf's cone, vmapped over E_dyn with lf.run_reduced.

Run from the repository root:  python examples/study_evd_vs_edyn.py   (writes examples/figures/evd_vs_edyn.png)
"""
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import lfwd_jax as lf
from lfwd_jax.plotting import plt, save

FIGURES = Path(__file__).resolve().parent / "figures"
FIGURES.mkdir(exist_ok=True)
OPT = lf.Options(dt=1e-4, duration=0.04)  # exact propagators: s_max to ~1e-9 relative against dt = 1e-5
DEV = lf.STANDARD_DEVICE
E = jnp.geomspace(2e7, 5e8, 60)

fig, ax = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
for nu, style in ((0.2, "-"), (0.3, "-"), (0.35, "--"), (0.45, "--")):
    evd = jax.jit(jax.vmap(lambda e, nu=nu: lf.run_reduced(DEV, lf.Cone(E_dyn=e, poisson=nu), OPT)["Evd_MN_m2"][0]))(E)
    branch = "eq (2)" if nu <= 1 / 3 else "eq (3) + dM"
    ax[0].loglog(np.asarray(E) / 1e6, np.asarray(evd), style, label=f"nu = {nu} ({branch})")
    # Evd against the static Young's modulus E = E_dyn (1 + nu)(1 - 2 nu)/(1 - nu) of the same soil
    young = np.asarray(E) * (1 + nu) * (1 - 2 * nu) / (1 - nu)
    ax[1].plot(young / 1e6, np.asarray(evd), style, label=f"nu = {nu}")
    print(f"nu = {nu}: Evd = {float(evd[0]):.1f} .. {float(evd[-1]):.1f} MN/m2 for E_dyn = 20 .. 500 MN/m2")
ax[0].set_xlabel("E_dyn [MN/m2]")
ax[0].set_ylabel("Evd [MN/m2]")
ax[0].set_title("Evd against the constrained modulus")
ax[1].set_xlabel("Young's modulus E [MN/m2]")
ax[1].set_ylabel("Evd [MN/m2]")
ax[1].set_title("against Young's modulus")
for a in ax:
    a.grid(True, which="both", alpha=0.3)
    a.legend()
save(fig, FIGURES / "evd_vs_edyn.png")
print("wrote", FIGURES / "evd_vs_edyn.png")
